"""The bad-input corpus: every command, every kind of user mistake, through the real CLI (in-process).

Each case asserts the whole contract of a refusal (README, "Exit status"): exit code 1, exactly one line
on stderr starting with ``error:``, no traceback, no file left in the output folder (no temporaries
either), and every input file byte-for-byte unchanged (hashed before and after). Inputs are built once
per module in code (:mod:`corpus_inputs`).
"""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
import rasterio

from classify_helpers import smooth_image
from corpus_inputs import N, build_inputs, hashes as _hashes, lonlat as _lonlat, run as _run, tif as _tif


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_inputs(tmp_path_factory.mktemp("inputs"))


M, IMG, OUT = "{model}", "{img}", "{out}"
NB = ["--class-field", "cls", "--classes", "1=building,2=road"]

#: (id, argv with {input} / {out} placeholders, regex the one-line message must match)
CASES = [
    # --- usage errors (click): one line, exit 1, like every other mistake ---
    ("usage-unknown-command", ["no-such-command"], r"no-such-command"),
    ("usage-rasterize-missing-output", ["rasterize", IMG, "{labels}", *NB], r"-o|--output"),
    ("usage-route-unknown-option", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                    "--no-such"], r"--no-such"),
    ("usage-route-bad-connectivity", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                      "--connectivity", "4"], r"connectivity"),
    ("usage-route-margin-not-number", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                       "--margin-m", "ten"], r"margin"),
    ("usage-dataset-bad-method", ["dataset", IMG, "{labels}", *NB, "--method", "C", "-o", "{out}/t.npz"], r"method"),
    ("usage-train-epochs-not-int", ["train", "{train}", "-o", "{out}/m.lrnav", "--epochs", "x"], r"epochs"),
    ("usage-classify-missing-image", ["classify", M], r"IMAGE|image"),
    ("usage-estimate-missing-cost", ["estimate", "{route}"], r"COST|cost"),
    ("usage-costmap-bad-compress", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{out}/c.tif",
                                    "--compress", "jpeg"], r"compress"),
    # --- an output that would replace an input (by path, by samefile, by side file) ---
    ("overwrite-classify-o-image", ["classify", M, IMG, "-o", IMG], r"overwrite"),
    ("overwrite-classify-o-model", ["classify", M, IMG, "-o", M], r"overwrite"),
    ("overwrite-classify-cost-quicklook-over-png", ["classify", M, "{png}", "--crs", "EPSG:32633", "-o", "{out}/p.tif",
                                                    "--cost", "{inputs}/scene.tif", "--profile", "{profile}"],
     r"scene\.png"),
    ("overwrite-classify-cost-symlink", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{img_link}",
                                         "--profile", "{profile}"], r"overwrite"),
    ("overwrite-classify-two-outputs", ["classify", M, IMG, "-o", "{out}/a.tif", "--cost", "{out}/a.tif",
                                        "--profile", "{profile}"], r"both name"),
    ("overwrite-rasterize-o-labels", ["rasterize", IMG, "{labels}", *NB, "-o", "{labels}"], r"overwrite"),
    ("overwrite-rasterize-quicklook-image", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}/m.tif",
                                             "--quicklook", IMG], r"overwrite"),
    ("overwrite-rasterize-relative-dotdot", ["rasterize", IMG, "{labels}", *NB, "-o", "{inputs}/../{inputs_name}/img.tif"],
     r"overwrite"),
    ("overwrite-dataset-o-labels", ["dataset", IMG, "{labels}", *NB, "-o", "{labels}"], r"overwrite"),
    ("overwrite-dataset-quicklook-image", ["dataset", IMG, "{labels}", *NB, "-o", "{out}/t.npz",
                                           "--quicklook", IMG], r"overwrite"),
    ("overwrite-train-o-dataset", ["train", "{train}", "-o", "{train}"], r"overwrite"),
    ("overwrite-train-json-dataset", ["train", "{train}", "-o", "{out}/m.lrnav", "--json", "{train}"], r"overwrite"),
    ("overwrite-evaluate-json-model", ["evaluate", M, "{train}", "--json", M], r"overwrite"),
    ("overwrite-calibrate-o-dataset", ["calibrate", M, "{train}", "-o", "{train}"], r"overwrite"),
    ("overwrite-costmap-o-probs", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{probs}"], r"overwrite"),
    ("overwrite-costmap-o-profile", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{profile}"],
     r"overwrite"),
    ("overwrite-route-o-cost", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                "-o", "{cost}"], r"overwrite"),
    ("overwrite-route-gpkg-zone", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--exclude", "{lake}", "-o", "{out}/r.geojson", "--gpkg", "{lake}"], r"overwrite"),
    ("overwrite-route-o-points", ["route", "{cost}", "--points", "{points}", "--order-field", "order",
                                  "-o", "{points}"], r"overwrite"),
    ("overwrite-estimate-o-cost", ["estimate", "{route}", "{cost}", "-o", "{cost}"], r"overwrite"),
    ("overwrite-estimate-o-route", ["estimate", "{route}", "{cost}", "-o", "{route}"], r"overwrite"),
    ("overwrite-estimate-o-profile", ["estimate", "{route}", "{cost}", "--profile", "{profile}", "-o", "{profile}"],
     r"overwrite"),
    # --- output folders ---
    ("folder-missing-rasterize", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}/no/such/m.tif"], r"does not exist"),
    ("folder-missing-classify-cost", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{out}/nope/c.tif",
                                      "--profile", "{profile}"], r"does not exist"),
    ("folder-missing-route-gpkg", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "-o", "{out}/r.geojson", "--gpkg", "{out}/nope/r.gpkg"], r"does not exist"),
    ("folder-missing-estimate", ["estimate", "{route}", "{cost}", "-o", "{out}/nope/r.geojson"], r"does not exist"),
    ("folder-missing-train-json", ["train", "{train}", "-o", "{out}/m.lrnav", "--json", "{out}/nope/r.json"],
     r"does not exist"),
    ("output-is-a-folder", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}"], r"folder|directory"),
    # --- bad values ---
    ("route-margin-nan", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                          "{out}/r.geojson", "--margin-m", "nan"], r"margin"),
    ("route-margin-inf", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                          "{out}/r.geojson", "--margin-m", "inf"], r"margin"),
    ("route-margin-negative", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                               "{out}/r.geojson", "--margin-m", "-5"], r"margin"),
    ("route-start-nan", ["route", "{cost}", "--start", "nan,nan", "--goal", _lonlat(90, 90), "-o", "{out}/r.geojson"],
     r"start"),
    ("route-start-text", ["route", "{cost}", "--start", "abc", "--goal", _lonlat(90, 90), "-o", "{out}/r.geojson"],
     r"start"),
    ("route-start-outside", ["route", "{cost}", "--start", "-20,10", "--goal", _lonlat(90, 90), "-o",
                             "{out}/r.geojson"], r"outside"),
    ("route-raster-coords-without-crs", ["route", "{cost}", "--start", "500002,5999998", "--goal", "500070,5999930",
                                         "-o", "{out}/r.geojson"], r"not a longitude,latitude.*EPSG:32633"),
    ("route-bad-crs", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "--waypoints-crs", "EPSG:nonsense", "-o",
                       "{out}/r.geojson"], r"crs"),
    ("route-cost-looks-like-probabilities", ["route", "{probs01}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                             "-o", "{out}/r.geojson"], r"probabilit"),
    ("route-on-probability-geotiff", ["route", "{probs}", "--start", _lonlat(20, 20), "--goal", _lonlat(70, 70), "-o",
                                      "{out}/r.geojson"], r"probability"),
    ("route-profile-nan", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                           "{nan_toml}", "-o", "{out}/r.geojson"], r"speed_m_s"),
    ("route-profile-inf", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                           "{inf_toml}", "-o", "{out}/r.geojson"], r"energy_kj_per_m"),
    ("route-profile-binary", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                              "{binary_toml}", "-o", "{out}/r.geojson"], r"binary|TOML"),
    ("route-profile-wrong-shape", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--profile", "{shape_toml}", "-o", "{out}/r.geojson"], r"table"),
    ("route-profile-unknown-key", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--profile", "{unknown_toml}", "-o", "{out}/r.geojson"], r"battery"),
    ("route-profile-missing", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                               "{inputs}/none.toml", "-o", "{out}/r.geojson"], r"no such profile"),
    ("route-points-without-order", ["route", "{cost}", "--points", "{points}", "-o", "{out}/r.geojson"],
     r"order-field|order_field"),
    ("estimate-not-a-route", ["estimate", "{notroute}", "{cost}"], r"route"),
    ("estimate-profile-nan", ["estimate", "{route}", "{cost}", "--profile", "{nan_toml}"], r"speed_m_s"),
    ("costmap-profile-binary", ["costmap", "{probs}", "--profile", "{binary_toml}", "-o", "{out}/c.tif"],
     r"binary|TOML"),
    ("costmap-not-probabilities", ["costmap", "{cost}", "--profile", "{profile}", "-o", "{out}/c.tif"],
     r"probabilit"),
    ("classify-block-zero", ["classify", M, IMG, "-o", "{out}/p.tif", "--block", "0"], r"block"),
    ("classify-threads-zero", ["classify", M, IMG, "-o", "{out}/p.tif", "--threads", "0"], r"threads"),
    ("classify-profile-nan", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{out}/c.tif", "--profile",
                              "{nan_toml}"], r"speed_m_s"),
    ("dataset-count-zero", ["dataset", IMG, "{labels}", *NB, "--count", "0", "-o", "{out}/t.npz"], r"count"),
    ("dataset-patch-even", ["dataset", IMG, "{labels}", *NB, "--patch-px", "4", "-o", "{out}/t.npz"], r"patch"),
    ("dataset-max-nodata-nan", ["dataset", IMG, "{labels}", *NB, "--max-nodata", "nan", "-o", "{out}/t.npz"],
     r"nodata"),
    ("dataset-test-share-nan", ["dataset", IMG, "{labels}", *NB, "--test-share", "nan", "-o", "{out}/t.npz"],
     r"test"),
    ("rasterize-buffer-nan", ["rasterize", IMG, "--label", "building={nodbf}", "--buffer-m", "nan", "-o",
                              "{out}/m.tif"], r"buffer"),
    ("train-epochs-zero", ["train", "{train}", "-o", "{out}/m.lrnav", "--epochs", "0"], r"epochs"),
    ("train-lr-nan", ["train", "{train}", "-o", "{out}/m.lrnav", "--lr", "nan"], r"learning rate|lr"),
    ("train-jitter-inf", ["train", "{train}", "-o", "{out}/m.lrnav", "--jitter", "inf"], r"jitter"),
    # --- bad files ---
    ("rasterize-image-not-raster", ["rasterize", "{text_tif}", "{labels}", *NB, "-o", "{out}/m.tif"], r"notes\.tif"),
    ("rasterize-image-truncated", ["rasterize", "{truncated}", "{labels}", *NB, "-o", "{out}/m.tif"],
     r"truncated\.tif"),
    ("rasterize-image-missing", ["rasterize", "{inputs}/none.tif", "{labels}", *NB, "-o", "{out}/m.tif"],
     r"no such file"),
    ("rasterize-image-no-crs", ["rasterize", "{nocrs}", "{labels}", *NB, "-o", "{out}/m.tif"], r"no CRS|--crs"),
    ("rasterize-labels-not-vector", ["rasterize", IMG, "{text_tif}", *NB, "-o", "{out}/m.tif"], r"notes\.tif"),
    ("rasterize-shapefile-without-dbf", ["rasterize", IMG, "{nodbf}", *NB, "-o", "{out}/m.tif"], r"\.dbf"),
    ("rasterize-all-nodata-image", ["rasterize", "{allnodata}", "{labels}", *NB, "-o", "{out}/m.tif"], r"nodata"),
    ("rasterize-nan-image", ["rasterize", "{nanimg}", "{labels}", *NB, "-o", "{out}/m.tif"], r"nodata|valid"),
    ("dataset-all-nodata-image", ["dataset", "{allnodata}", "{labels}", *NB, "-o", "{out}/t.npz"],
     r"every pixel is nodata"),
    ("classify-model-nan-weights", ["classify", "{nan_model}", IMG, "-o", "{out}/p.tif"], r"NaN.*diverged"),
    ("evaluate-model-nan-weights", ["evaluate", "{nan_model}", "{train}"], r"NaN.*diverged"),
    ("dataset-nan-image", ["dataset", "{nanimg}", "{labels}", *NB, "-o", "{out}/t.npz"], r"every pixel is nodata"),
    ("classify-model-garbage", ["classify", "{garbage_model}", IMG, "-o", "{out}/p.tif"], r"garbage\.lrnav"),
    ("classify-image-not-raster", ["classify", M, "{text_tif}", "-o", "{out}/p.tif"], r"notes\.tif"),
    ("classify-all-nodata-image", ["classify", M, "{allnodata}", "-o", "{out}/p.tif"], r"nodata|valid"),
    ("train-dataset-garbage", ["train", "{garbage_npz}", "-o", "{out}/m.lrnav"], r"garbage\.npz"),
    ("train-dataset-missing", ["train", "{inputs}/none.npz", "-o", "{out}/m.lrnav"], r"none\.npz"),
    ("evaluate-model-garbage", ["evaluate", "{garbage_model}", "{train}"], r"garbage\.lrnav"),
    ("evaluate-model-dataset-mismatch", ["evaluate", M, "{train}"], r"class|band"),
    ("costmap-probs-not-raster", ["costmap", "{text_tif}", "--profile", "{profile}", "-o", "{out}/c.tif"],
     r"notes\.tif"),
    ("route-cost-not-raster", ["route", "{text_tif}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson"],
     r"notes\.tif"),
    ("route-cost-multiband", ["route", IMG, "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                              "{out}/r.geojson"], r"band"),
    ("route-zone-not-vector", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--exclude",
                               "{text_tif}", "-o", "{out}/r.geojson"], r"notes\.tif"),
    ("estimate-route-missing", ["estimate", "{inputs}/none.geojson", "{cost}"], r"none\.geojson"),
    # --- value range and GSD (issue 11): classify and batch refuse alike, naming the fix ---
    ("classify-uint16-without-rescale", ["classify", M, "{img16}", "-o", "{out}/p.tif"],
     r"img16\.tif: band 1 holds values .*--rescale"),
    ("batch-uint16-without-rescale", ["batch", M, "{img16}", "-o", "{out}/b"],
     r"img16\.tif: band 1 holds values .*--rescale"),
    ("batch-rescale-not-understood", ["batch", M, "{img16}", "-o", "{out}/b", "--rescale", "twice"],
     r"--rescale 'twice' is not understood"),
    ("batch-gsd-no-resample", ["batch", "{gsd_model}", IMG, "-o", "{out}/b", "--no-resample"],
     r"img\.tif: a GSD of 0\.8 m, but the model was trained at 2 m and resampling is switched off \(--no-resample\)"
     r".*gdalwarp -r average -tr 1\.999\d* 1\.999\d* -tap"),  # 2 ground m at UTM scale 0.9996
    ("classify-gsd-no-resample", ["classify", "{gsd_model}", IMG, "-o", "{out}/p.tif", "--no-resample"],
     r"img\.tif has a GSD of 0\.8 m but the model was trained at 2 m and resampling is switched off \(--no-resample\)"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_refusal(case, world, tmp_path):
    from geonav_cli.main import cli

    name, argv, pattern = case
    out = tmp_path / "out"
    out.mkdir()
    before = _hashes(world["inputs"])
    args = [a.format(out=out, **world) for a in argv]
    code, stdout, err = _run(cli, args)
    lines = err.strip().splitlines()
    assert code == 1, (name, code, err)
    assert "Traceback" not in err and "internal error" not in err, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert sorted(os.listdir(out)) == [], os.listdir(out)   # nothing written, no temporary left
    assert _hashes(world["inputs"]) == before                # inputs untouched, nothing added beside them


# --- odd inputs that are accepted, sensibly ----------------------------------------------------------
def test_float_image_with_nan_and_no_nodata_tag_is_masked(world, tmp_path, caplog):
    from geonav_cli.main import cli

    img = smooth_image(N, N, seed=2).astype(np.float32)
    img[:, :20, :] = np.nan  # the top 20 rows are holes, with no nodata tag to say so
    src = _tif(tmp_path / "holes.tif", img)
    out = tmp_path / "m.tif"
    with caplog.at_level("WARNING"):
        code, _, err = _run(cli, ["rasterize", src, world["labels"], *NB, "-o", out])
    assert code == 0, err
    with rasterio.open(out) as ds:
        m = ds.read()
    assert np.all(m[:, :20, :] == 255) and np.all(m[:, 20:, :] != 255)  # NaN = nodata, the rest burned
    notes = [r for r in caplog.records if "NaN" in r.getMessage()]
    assert len(notes) == 1 and "treated as nodata" in notes[0].getMessage()  # said once


def test_margin_larger_than_the_raster_is_computed_in_bounded_memory(world, tmp_path):
    import tracemalloc

    from geonav_cli.main import cli

    out = tmp_path / "r.geojson"
    tracemalloc.start()
    try:
        code, _, err = _run(cli, ["route", world["cost"], "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                  "--exclude", world["lake"], "--margin-m", "100000", "-o", out])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 0, err
    assert peak < 600 * 2 ** 20  # a square mask of the margin's size would be 250000² pixels (58 GiB)
    fc = json.loads(out.read_text())
    assert fc["lrnav"]["margin_m"] == 100000.0


def test_dataset_on_a_huge_sparse_image_reads_only_the_labelled_area(tmp_path):
    import tracemalloc

    import geopandas as gpd
    import shapely
    from affine import Affine

    from geonav_cli.main import cli

    side, res, x0, y0 = 100_000, 0.5, 500000.0, 6000000.0
    img = tmp_path / "huge.tif"
    block = smooth_image(160, 160, seed=5)
    with rasterio.open(img, "w", driver="GTiff", height=side, width=side, count=3, dtype="uint8", crs="EPSG:32633",
                       transform=Affine(res, 0, x0, 0, -res, y0), tiled=True, blockxsize=512, blockysize=512,
                       compress="deflate", sparse_ok=True, BIGTIFF="YES") as dst:
        dst.write(block, window=rasterio.windows.Window(60_000, 45_000, 160, 160))
    assert os.path.getsize(img) < 8 * 2 ** 20  # 30 GB of pixels, nearly all of them never written
    ox, oy = x0 + 60_000 * res, y0 - 45_000 * res
    polys = [shapely.box(ox + 5, oy - 75, ox + 35, oy - 5), shapely.box(ox + 45, oy - 75, ox + 75, oy - 5)]
    gpd.GeoDataFrame({"cls": [1, 2]}, geometry=polys, crs="EPSG:32633").to_file(tmp_path / "l.gpkg")
    out = tmp_path / "t.npz"
    tracemalloc.start()
    try:
        code, _, err = _run(cli, ["dataset", img, tmp_path / "l.gpkg", *NB, "--method", "B", "--count", "60",
                                  "--patch-px", "9", "--split", "halves", "-o", out, "--no-quicklook"])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 0, err
    assert peak < 400 * 2 ** 20  # the whole image would be 30 GB
    with np.load(out) as z:
        assert z["patches"].shape[0] == 60 and z["patches"].shape[1:] == (3, 9, 9)
        assert np.all((z["x"] > ox) & (z["x"] < ox + 80) & (z["y"] < oy) & (z["y"] > oy - 80))
