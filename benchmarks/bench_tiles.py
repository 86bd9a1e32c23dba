"""Compute tile sizes: whole-block compute time per tile side, mode and precision (what chose the defaults).

``BlockEngine.compute`` over every 512-px block of a scene mirror-tiled from the Massachusetts sample
(pixels already in memory), for each ``--tiles`` side, alternated ``--repeat`` times (best of each).

    .venv/bin/python benchmarks/bench_tiles.py --mode fast --tiles 64,128,256 --repeat 2
    .venv/bin/python benchmarks/bench_tiles.py --mode dense --tiles 64,128,256 --repeat 2
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=["dense", "fast"], default="fast")
    ap.add_argument("--tiles", default="64,128,256")
    ap.add_argument("--precisions", default="bf16,fp32")
    ap.add_argument("--side", type=int, default=0, help="scene side (default 2000 dense, 6000 fast)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    import bench_classify as bc
    from affine import Affine
    from pyproj import CRS
    from geonav.core.blocks import read_array_window
    from geonav.grid import RasterGrid
    from geonav.ml.dense import default_tile_px
    from geonav.ml.precision import resolve_precision
    from geonav.pipeline.classify import BlockEngine, plan_tasks
    side = args.side or (2000 if args.mode == "dense" else 6000)
    b, px = bc.bundle(), bc.scene(side)
    valid = np.ones(px.shape[1:], bool)
    grid = RasterGrid(side, side, Affine(0.8, 0, 0, 0, -0.8, 0), CRS.from_epsg(32633))
    precisions = [p for p in args.precisions.split(",") if resolve_precision(p, torch.device("cpu")).name == p]
    times: dict = {}
    for _ in range(args.repeat):
        for prec in precisions:
            for tile in (int(t) for t in args.tiles.split(",")):
                eng = BlockEngine(b, mode=args.mode, device="cpu", precision=prec, tile_px=tile)
                eng.normalise_as(np.array([100.0] * 3), np.array([50.0] * 3))
                _, tasks = plan_tasks(grid, eng.geometry, block_px=512, image_path="mem", bands=(1, 2, 3))
                ins = [read_array_window(px, valid, t.in_window) for t in tasks]
                eng.compute(tasks[0], *ins[0])
                t0 = time.perf_counter()
                for t, (p, v) in zip(tasks, ins):
                    eng.compute(t, p, v)
                times.setdefault((prec, tile), []).append(time.perf_counter() - t0)
    print(f"{args.mode} mode, {side}² scene, {args.threads} threads, best of {args.repeat}:")
    for prec in precisions:
        row = {tile: min(v) for (p, tile), v in times.items() if p == prec}
        best = min(row, key=row.get)
        print(f"  {prec}: " + ", ".join(f"{t} px {s:.2f} s" for t, s in row.items())
              + f"; fastest {best} px; default {default_tile_px(args.mode, prec)} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
