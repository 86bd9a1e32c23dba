#!/usr/bin/env bash
# Record the sha256 of every output of every command on the sample tiles (byte-identity check for refactors).
#   tools/output_hashes.sh OUT_DIR > hashes.txt      (then: diff before.txt after.txt)
# Runs from the repository root with .venv/bin/lrnav-geo; stdout of each command goes to OUT_DIR/<step>.stdout.
# Prints "<sha256>  <relative path>" for every file written, sorted. Timings in stdout are masked.
set -euo pipefail
OUT=${1:?usage: tools/output_hashes.sh OUT_DIR}
G=${LRNAV:-.venv/bin/lrnav-geo}
S=sample_tiles
MA=$S/massachusetts-buildings/22978945_15.tif
mkdir -p "$OUT"
run() { local name=$1; shift; "$G" "$@" > "$OUT/$name.stdout" 2> "$OUT/$name.stderr"; }
run demo demo --out "$OUT/demo" --device cpu
run rasterize_nb rasterize $S/nb-aerial/23322E759967N_clipped_1m_1of2.tif $S/nb-aerial/BakerLake_2017_clipped.gpkg \
    --class-field Cinqclasses --classes 1=forest,2=water,3=road,4=building -o "$OUT/masks.tif" --quicklook "$OUT/masks.png"
run rasterize_ma rasterize $MA --label building=$S/massachusetts-buildings/buildings_22978945_15.gpkg -o "$OUT/buildings.tif"
run dataset dataset $MA $S/massachusetts-buildings/buildings_22978945_15.gpkg --class-field class --classes 1=building \
    --method B --background other --count 3000 --split halves --seed 0 -o "$OUT/ma_b.npz"
run train train "$OUT/ma_b.npz" -o "$OUT/ma_b.lrnav" --epochs 2 --batch 64 --seed 0 --device cpu
run evaluate evaluate "$OUT/demo/model.lrnav" "$OUT/ma_b.npz" --split test --json "$OUT/eval.json" --device cpu
M=$OUT/demo/model.lrnav
run classify_dense classify $M $MA -o "$OUT/probs.tif" --cost "$OUT/cost.tif" --profile $S/demo/mission.toml --device cpu
run classify_fast classify $M $MA -o "$OUT/probs_fast.tif" --mode fast --cost "$OUT/cost_fast.tif" --profile $S/demo/mission.toml --device cpu
run classify_u8 classify $M $MA -o "$OUT/probs_u8.tif" --dtype uint8 --block 256 --device cpu
run costmap costmap "$OUT/probs.tif" --profile $S/demo/mission.toml -o "$OUT/cost2.tif"
run costmap_u8 costmap "$OUT/probs_u8.tif" --profile $S/demo/mission.toml -o "$OUT/cost_u8.tif"
run route route "$OUT/cost.tif" --start -71.146279,42.296395 --via -71.13887,42.29952 --goal -71.134145,42.299505 \
    --exclude $S/demo/exclusion.geojson --profile $S/demo/mission.toml -o "$OUT/route.geojson" --gpkg "$OUT/route.gpkg" \
    --margin-m 20 --connectivity 16
run estimate estimate "$OUT/route.geojson" "$OUT/cost.tif" --profile $S/demo/mission.toml
# mask wall-clock figures in the captured stdout so it can be compared too
for f in "$OUT"/*.stdout; do sed -E 's/[0-9]+\.[0-9]+ s\b/T s/g; s/\([0-9.e+-]+ km²\/s\)/(R)/g; s/^(\s*\S+\s+)[0-9.]+$/\1T/' "$f" > "$f.masked"; done
cd "$OUT" && find . -type f ! -name '*.stdout' ! -name '*.stderr' -print0 | sort -z | xargs -0 sha256sum
