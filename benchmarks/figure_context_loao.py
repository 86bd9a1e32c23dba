"""A picture of one leave-one-area-out result: the image, and the context network's decisions against the labels.

Usage::

    .venv/bin/python benchmarks/figure_context_loao.py MODEL AREA [--gsd 0.6] [-o docs/img/loao-AREA.jpg]

``MODEL`` is a model trained without ``AREA`` (``cross_area_context.py --loao --work DIR`` keeps them as
``DIR/context-AREA-SEED.lrnav``). The right half colours each labelled pixel: green = building in the labels and
called building, red = called building where the labels say other, blue = a labelled building called other.
Decisions are the argmax of the raw outputs, as in the table.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("area")
    ap.add_argument("--gsd", type=float, default=0.6)
    ap.add_argument("--crop", type=int, default=1024, help="side of the square shown (px), from the image's centre")
    ap.add_argument("-o", "--out", default=None)
    args = ap.parse_args()
    from PIL import Image

    from cross_area_context import AREAS, truth
    from geonav import classify_array, load_model
    bundle = load_model(args.model)
    img, lab, field, classes = AREAS[args.area][0]
    px, valid, y = truth(img, lab, field, classes, args.gsd)
    p = classify_array(dataclasses.replace(bundle, calibration=None), px, valid, device="cpu").values
    pred = np.argmax(np.nan_to_num(p), 0)
    rgb = np.moveaxis(px[:3], 0, -1).astype(np.float32)
    over = rgb.copy()
    for mask, colour in (((pred == 0) & (y == 0), (0, 255, 0)), ((pred == 0) & (y == 1), (255, 0, 0)),
                         ((pred == 1) & (y == 0), (0, 0, 255))):
        over[mask] = over[mask] * 0.4 + np.array(colour, np.float32) * 0.6
    h, w = y.shape
    s = min(args.crop, h, w)
    r0, c0 = (h - s) // 2, (w - s) // 2
    both = np.concatenate([rgb[r0:r0 + s, c0:c0 + s], over[r0:r0 + s, c0:c0 + s]], 1)
    out = Path(args.out or ROOT / "docs" / "img" / f"loao-{args.area}.jpg")
    Image.fromarray(both.clip(0, 255).astype(np.uint8)).save(out, quality=85)
    print(f"wrote {out} ({both.shape[1]}x{both.shape[0]} px)")


if __name__ == "__main__":
    main()
