"""bf16 against fp32 on the real sample tiles: probability differences, decision agreement, ECE, speed.

Usage: ``.venv/bin/python benchmarks/bench_precision.py [--threads 2]``

The model is the classification tests' random-weight network (weights x2 so outputs spread over the
tanh range) with two classes, building / other, whose Bayes calibration is fitted on its own fp32 dense
outputs over the Massachusetts tile against the tile's real building polygons. Both precisions then
classify (dense, whole process path :func:`geonav.pipeline.classify.classify_image`) the Massachusetts
tile and both New Brunswick tiles; printed per tile: max and mean |p_bf16 - p_fp32|, the share of
pixels whose argmax decision agrees, ECE against the building labels (Massachusetts), and the wall
time of each precision in the same run. ``tests/test_precision.py`` asserts the same bounds.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import geopandas as gpd
    import rasterio
    import rasterio.features
    from classify_helpers import make_bundle
    from geonav.core.calibration import OUTPUT_RANGE, expected_calibration_error, fit_calibration
    from geonav.ml.precision import bf16_support
    from geonav.pipeline.classify import classify_image

    ok, why = bf16_support("cpu")
    if not ok:
        print(f"bf16 not supported here ({why}); nothing to compare")
        return 0
    s = ROOT / "sample_tiles"
    tiles = {"massachusetts": s / "massachusetts-buildings" / "22978945_15.tif",
             "nb 1of2": s / "nb-aerial" / "23322E759967N_clipped_1m_1of2.tif",
             "nb 2of2": s / "nb-aerial" / "23322E759967N_clipped_1m_2of2.tif"}
    b = make_bundle(0, classes=("building", "other"))
    b.calibration = None
    lo, hi = OUTPUT_RANGE
    raw, secs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, img in tiles.items():
            for prec in ("fp32", "bf16"):
                p = Path(tmp) / f"{name.replace(' ', '_')}_{prec}.tif"
                t0 = time.perf_counter()
                classify_image(b, img, p, mode="dense", precision=prec, device="cpu")
                secs[name, prec] = time.perf_counter() - t0
                with rasterio.open(p) as ds:
                    raw[name, prec] = ds.read() * (hi - lo) + lo
    with rasterio.open(tiles["massachusetts"]) as ds:
        gdf = gpd.read_file(s / "massachusetts-buildings" / "buildings_22978945_15.gpkg").to_crs(ds.crs)
        labels = rasterio.features.rasterize(((g, 1) for g in gdf.geometry), out_shape=ds.shape,
                                             transform=ds.transform, fill=0, dtype="uint8").astype(bool)
    okm = ~np.isnan(raw["massachusetts", "fp32"][0])
    y = labels[okm]
    targets = np.stack([np.where(y, 1.0, -1.0), np.where(y, -1.0, 1.0)], axis=1)
    cal = fit_calibration(raw["massachusetts", "fp32"][:, okm].T, targets, method="bayes")
    print("| tile | pixels | max abs dp | mean abs dp | decisions agree | ECE fp32 | ECE bf16 | fp32 s | bf16 s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in tiles:
        v = ~np.isnan(raw[name, "fp32"][0])
        p32 = cal.apply(raw[name, "fp32"][:, v].T, axis=1)
        p16 = cal.apply(raw[name, "bf16"][:, v].T, axis=1)
        d = np.abs(p16 - p32)
        agree = np.mean(np.argmax(p32, axis=1) == np.argmax(p16, axis=1))
        e32 = e16 = "-"
        if name == "massachusetts":
            e32 = f"{expected_calibration_error(p32, targets)[0]:.4f}"
            e16 = f"{expected_calibration_error(p16, targets)[0]:.4f}"
        print(f"| {name} | {int(v.sum())} | {d.max():.4f} | {d.mean():.5f} | {agree:.4%} | {e32} | {e16} | "
              f"{secs[name, 'fp32']:.2f} | {secs[name, 'bf16']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
