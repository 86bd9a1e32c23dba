"""Adaptation with a few labels of the new area: ``lrnav-geo update`` on part of it, tested on the rest.

Usage::

    .venv/bin/python benchmarks/adapt_update.py MODEL AREA [--gsd 1.0] [--share 0.25] [--work DIR]

``MODEL`` was trained without ``AREA`` (e.g. ``cross_area_context.py --areas massachusetts,atlanta --held
atlanta --work DIR`` keeps ``DIR/context-atlanta-0.lrnav``). The area's first image is cut: its top ``--share`` (default half)
of rows (a new GeoTIFF, native resolution) goes to ``lrnav-geo update`` with the area's labels (the command
keeps only the labels on that image, splits them into its own training, test and calibration parts and keeps
no memory); the rows below it are never seen and are scored pixel by pixel at ``--gsd``, before and after, with the
decisions of ``cross_area_context.py`` (argmax of the raw outputs) and the BA of the calibrated model with its
probabilities divided by the calibration's class shares.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def score(bundle, px, valid, y) -> float:
    from geonav import classify_array
    from geonav.ml.train_chips import balanced_accuracy, confusion
    p = classify_array(dataclasses.replace(bundle, calibration=None), px, valid, device="cpu").values
    ok = (y >= 0) & np.isfinite(p[0])
    return balanced_accuracy(confusion(np.argmax(np.nan_to_num(p), 0)[ok], y[ok], 2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("area")
    ap.add_argument("--gsd", type=float, default=1.0)
    ap.add_argument("--share", type=float, default=0.5, help="top share of the image's rows given to update")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--work", default=None)
    args = ap.parse_args()
    import rasterio
    from rasterio.windows import Window

    from cross_area_context import AREAS, truth
    from geonav import load_model
    img, lab, field, classes = AREAS[args.area][0]
    work = Path(args.work or tempfile.mkdtemp(prefix="adapt-"))
    work.mkdir(parents=True, exist_ok=True)
    top = work / f"{args.area}-top.tif"
    with rasterio.open(img) as src:
        rows = int(src.height * args.share)
        prof = src.profile | {"height": rows, "transform": src.window_transform(Window(0, 0, src.width, rows))}
        with rasterio.open(top, "w", **prof) as dst:
            dst.write(src.read(window=Window(0, 0, src.width, rows)))
    out = work / f"updated-{args.area}.lrnav"
    cmd = [str(ROOT / ".venv" / "bin" / "lrnav-geo"), "update", args.model, str(lab), "--image", str(top),
           "--background", "other", "-o", str(out), "--device", "cpu", "--json", str(work / "update.json")]
    cmd += ["--class-field", field, "--classes", classes] if field else []
    cmd += ["--epochs", str(args.epochs)] if args.epochs else []
    subprocess.run(cmd, check=True)
    px, valid, y = truth(img, lab, field, classes, args.gsd)
    first = int(np.ceil(args.share * px.shape[1])) + 1  # the rows below the part given to update
    bottom = px[:, first:], valid[first:], y[first:]
    before, after = score(load_model(args.model), *bottom), score(load_model(out), *bottom)
    res = {"area": args.area, "share": args.share, "rows_for_update": rows, "before": before, "after": after}
    print(json.dumps(res))
    (work / "adapt.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
