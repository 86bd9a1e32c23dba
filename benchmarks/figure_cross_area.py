"""Figure for guide-training section 8: a Massachusetts model on Atlanta, old defaults vs new defaults.

Usage: ``.venv/bin/python benchmarks/figure_cross_area.py [--out docs/img/cross-area-atlanta.png]``

Trains two Method B building models on the Massachusetts tile (1 m, 60 000 patterns, as in
``bench_cross_area.py``, seed 0): the previous defaults (dihedral, no photometric) and the current ones
(dihedral + ``--photometric 0.3``). Classifies the SpaceNet Atlanta clip (0.5 m, resampled by GDAL to the
models' 1 m) with each, source calibration, and writes one PNG: the image, then each model's building
probability (black 0 .. white 1) with the true building outlines in yellow. The models never saw Atlanta.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "cross-area-atlanta.png"))
    ap.add_argument("--count", type=int, default=60000)
    ap.add_argument("--epochs", type=int, default=30)
    args = ap.parse_args()
    import rasterio
    import torch
    torch.set_num_threads(1)
    from PIL import Image, ImageDraw
    from scipy.ndimage import binary_erosion

    import bench_cross_area as bx
    from geonav.core.masks import burn_labels
    from geonav.io.quicklook import stretch_to_uint8
    from geonav.io.rasters import open_raster
    from geonav.io.vectors import read_labels
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.train import train_model

    spec = bx.PAIRS["ma->atlanta"]
    panels, titles = [], []
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        bx.build(*spec["source"], background="other", gsd=1.0, count=args.count, seed=0,
                 calibration_share=0.15, out=work / "ma.npz", split="halves")
        image, labels, field, classes = spec["target"]
        models = {}
        for name, photometric in (("previous defaults (no photometric)", 0.0), ("current defaults (photometric 0.3)", 0.3)):
            cfg = TrainConfig(epochs=args.epochs, patience=6, seed=0, device="cpu", threads=1, photometric=photometric)
            models[name] = train_model(work / "ma.npz", work / f"m{photometric}.lrnav", config=cfg).bundle
        first = next(iter(models.values()))
        with open_raster(image, bands=(1, 2, 3), gsd_m=first.gsd_m) as src:
            rgb, ok = src.read(src.grid.full_window())
            grid = src.grid
        lm = burn_labels(read_labels(grid, path=labels, class_field=field, classes=classes), grid)
        building = lm.masks[list(lm.class_names).index("building")]
        outline = building & ~binary_erosion(building)
        panels.append(stretch_to_uint8(rgb, ok))
        titles.append("SpaceNet Atlanta at 1 m (never seen in training)")
        for name, bundle in models.items():
            res = classify_image(bundle, image, work / "p.tif", device="cpu", quicklook=False, precision="fp32")
            with rasterio.open(res.probs_path) as ds:
                p = ds.read(list(bundle.class_names).index("building") + 1)
                out_grid = res.grid
            full = np.full(grid.shape, np.nan, np.float32)  # dense output is on the image grid
            full[:out_grid.height, :out_grid.width] = p[:grid.height, :grid.width]
            g = np.where(np.isfinite(full), np.clip(full, 0, 1) * 255, 60).astype(np.uint8)
            panels.append(np.repeat(g[None], 3, axis=0))
            titles.append(f"P(building), {name}")
    for pnl in panels[1:]:
        pnl[0][outline], pnl[1][outline], pnl[2][outline] = 255, 220, 0
    h, w = panels[0].shape[1:]
    sheet = Image.new("RGB", (3 * w + 20, h + 22), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, (pnl, title) in enumerate(zip(panels, titles)):
        sheet.paste(Image.fromarray(np.ascontiguousarray(pnl.transpose(1, 2, 0))), (i * (w + 10), 22))
        draw.text((i * (w + 10) + 2, 5), title, fill=(0, 0, 0))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    sheet.save(args.out, format="PNG", compress_level=6)
    print(f"wrote {args.out} ({sheet.size[0]}x{sheet.size[1]} px)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
