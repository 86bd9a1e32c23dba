"""Classification engine speed against the machine's matmul ceiling and a plain torch pass, same run.

Usage: ``.venv/bin/python benchmarks/bench_classify.py [--threads 2] [--side 2500] [--repeat 3] [--memory]``

Measured, interleaved ``--repeat`` times (the machine is shared; the best of each is kept), on scenes
built by mirror-tiling the real Massachusetts sample tile (dense: ``--side`` px square; fast: 4x the
side, so both modes produce the same number of output pixels):

1. the ceiling: sustained fp32 matmul 2048x2048 @ 2048x2048 with torch, re-measured next to every
   timing; each "x ceiling" ratio uses the ceiling measured next to it;
2. a plain torch dense pass (conv1 stride 1, conv2 dilation 2, the 100-unit layer as a 5x5 conv with
   dilation 4, the output layer 1x1) and a plain fast pass (the network at stride 4), on a 540x540 input;
3. ours, compute only: one compute tile (:class:`geonav.ml.dense.TileNet`, best of 5 short runs: the
   kernels' own speed), and :class:`geonav.pipeline.classify.BlockEngine` over the scene's 512-px blocks
   (pixels already in memory; normalise, tiles, calibrate, mask), dense and fast;
4. ours, end to end: ``classify_image`` with a cost raster (read, classify, calibrate, cost, write both
   COGs with overviews, .qml, quicklook), dense and fast; reported against compute alone and against
   the compute time measured inside the same run;
5. with ``--memory``: peak resident memory (VmHWM) of a fast end-to-end run on 1, 16 and 64 km^2
   scenes (``--memory-sides``), each in a fresh subprocess.

Exact work: 133 350 multiply-adds per dense output pixel (266.7 kFLOP), 134 750 per fast output
pixel (one per 16 input pixels). s/km^2 is quoted at 0.8 m pixels (1 562 500 pixels per km^2).
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

DENSE_FLOP = 2 * 133_350
FAST_FLOP = 2 * 134_750
PX_PER_KM2 = 1e6 / 0.8 ** 2
MA = ROOT / "sample_tiles" / "massachusetts-buildings" / "22978945_15.tif"


def best(f, repeat):
    f()
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def scene(side: int) -> np.ndarray:
    """(3, side, side) uint8 by mirror-tiling the real tile (its nodata 255 replaced by mirrored data)."""
    import rasterio
    with rasterio.open(MA) as ds:
        a = ds.read()[:, :880, :880]
    reps = -(-side // a.shape[1])
    row = np.concatenate([a if i % 2 == 0 else a[:, :, ::-1] for i in range(reps)], axis=2)
    full = np.concatenate([row if i % 2 == 0 else row[:, ::-1] for i in range(reps)], axis=1)
    return np.ascontiguousarray(np.minimum(full[:, :side, :side], 254))


def write_scene(path: str, side: int) -> None:
    """Write a ``side`` x ``side`` scene tile by tile (memory bounded by one 880-px tile)."""
    import rasterio
    from affine import Affine
    with rasterio.open(MA) as ds:
        a = np.minimum(ds.read()[:, :880, :880], 254)
    prof = dict(driver="GTiff", height=side, width=side, count=3, dtype="uint8", crs="EPSG:32633",
                transform=Affine(0.8, 0, 500000.0, 0, -0.8, 6000000.0), tiled=True, blockxsize=256,
                blockysize=256, compress="deflate")
    with rasterio.open(path, "w", **prof) as dst:
        for i, r in enumerate(range(0, side, 880)):
            for j, c in enumerate(range(0, side, 880)):
                t = a[:, ::(-1 if i % 2 else 1), ::(-1 if j % 2 else 1)][:, :side - r, :side - c]
                dst.write(np.ascontiguousarray(t), window=rasterio.windows.Window(c, r, t.shape[2], t.shape[1]))


def bundle():
    from classify_helpers import make_bundle
    return make_bundle(0)


def plain_passes(net, repeat):
    w1, b1 = net.conv1.weight, net.conv1.bias
    w2, b2 = net.conv2.weight, net.conv2.bias
    w3, b3 = net.fc1.weight.reshape(100, 50, 5, 5), net.fc1.bias
    w4, b4 = net.fc2.weight.reshape(-1, 100, 1, 1), net.fc2.bias
    act = lambda x: 1.7159 * torch.tanh(x * (2 / 3))  # noqa: E731
    x = torch.randn(1, 3, 540, 540)

    def dense():
        with torch.inference_mode():
            h = act(F.conv2d(x, w1, b1))
            h = act(F.conv2d(h, w2, b2, dilation=2))
            h = act(F.conv2d(h, w3, b3, dilation=4))
            return act(F.conv2d(h, w4, b4))

    def fast():
        with torch.inference_mode():
            h = act(F.conv2d(x, w1, b1, stride=2))
            h = act(F.conv2d(h, w2, b2, stride=2))
            h = act(F.conv2d(h, w3, b3))
            return act(F.conv2d(h, w4, b4))

    td = best(dense, repeat)
    tf = best(fast, repeat)
    n_dense = 512 * 512
    n_fast = ((540 - 29) // 4 + 1) ** 2
    return td, n_dense, tf, n_fast


def ours_compute(b, pixels, mode, repeat, precision="fp32"):
    from geonav.grid import RasterGrid
    from geonav.pipeline.classify import BlockEngine, plan_tasks
    from geonav.io.rasters import open_raster
    from affine import Affine
    from pyproj import CRS
    eng = BlockEngine(b, mode=mode, device="cpu", precision=precision)
    side = pixels.shape[1]
    grid = RasterGrid(side, side, Affine(0.8, 0, 0, 0, -0.8, 0), CRS.from_epsg(32633))
    out, tasks = plan_tasks(grid, eng.geometry, block_px=512, image_path="mem", bands=(1, 2, 3))

    with tempfile.TemporaryDirectory() as tmp:
        img = os.path.join(tmp, "in.tif")
        from classify_helpers import write_image
        write_image(img, pixels)
        with open_raster(img) as src:
            ins = [t.read(src.dataset) for t in tasks]
    n_out = out.height * out.width
    t = best(lambda: [eng.compute(task, p, v) for task, (p, v) in zip(tasks, ins)], repeat)
    return t, n_out, eng


def ours_end_to_end(b, img, mode, repeat, engine, tmp):
    from geonav.config import CostProfile
    from geonav.pipeline.classify import classify_image
    prof = CostProfile(weights={"building": 30, "road": -30, "grass": -20, "debris": 20})
    res = {}

    def run():
        res["r"] = classify_image(b, img, os.path.join(tmp, f"p_{mode}.tif"), mode=mode, block_px=512,
                                  cost_path=os.path.join(tmp, f"c_{mode}.tif"), cost_profile=prof, engine=engine)
    return best(run, repeat), res["r"]


def memory_child(img: str, tmp: str) -> None:
    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    from geonav.config import CostProfile
    from geonav.pipeline.classify import classify_image
    base = _hwm_mb()
    t0 = time.perf_counter()
    res = classify_image(bundle(), img, os.path.join(tmp, "mp.tif"), mode="fast", block_px=128,
                         cost_path=os.path.join(tmp, "mc.tif"),
                         cost_profile=CostProfile(weights={"building": 30, "road": -30, "grass": -20, "debris": 20}))
    dt = time.perf_counter() - t0
    peak = _hwm_mb()
    print(f"MEM {res.area_km2:.3f} {base:.0f} {peak:.0f} {dt:.2f} {res.timings['compute_s']:.2f}")


def _hwm_mb() -> float:
    """Peak resident memory of this process (VmHWM), MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Ceiling:
    """The matmul ceiling, re-measured next to every timing (the machine is shared)."""

    def __init__(self):
        self.a, self.b = torch.randn(2048, 2048), torch.randn(2048, 2048)
        self.all = []

    def __call__(self) -> float:
        g = 2 * 2048 ** 3 / best(lambda: self.a @ self.b, 2) / 1e9
        self.all.append(g)
        return g


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--side", type=int, default=2500, help="dense scene side in px (2500 px = 4 km2 at 0.8 m, the issue-14 scene; "
                    "the fast scene has 4x the side)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--memory", action="store_true", help="also peak memory of fast runs on 1, 16 and 64 km2")
    ap.add_argument("--memory-sides", default="1250,5000,10000", help="scene sides (px) of the --memory runs")
    ap.add_argument("--precisions", default="fp32,bf16", help="CNN precisions to measure (bf16 only where supported)")
    ap.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tmp", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        memory_child(args.memory_child, args.tmp)
        return 0
    torch.set_num_threads(args.threads)
    from geonav.ml.precision import bf16_support
    ok16, why16 = bf16_support("cpu")
    precisions = [p for p in args.precisions.split(",") if p and (p != "bf16" or ok16)]
    if "bf16" in args.precisions and not ok16:
        print(f"bf16 skipped: {why16}")
    ceiling = Ceiling()
    b = bundle()
    # the same number of output pixels in both modes: the fast scene has 4x the side
    sides = {"dense": args.side, "fast": 4 * args.side}
    pixels = {m: scene(sd) for m, sd in sides.items()}
    rows = {}

    def record(name, seconds, ceil, n_out, flop_per_out, px_per_out):
        gflops = n_out * flop_per_out / seconds / 1e9
        entry = (seconds, gflops, gflops / ceil, seconds / (n_out * px_per_out) * PX_PER_KM2)
        if name not in rows or entry[2] > rows[name][2]:
            rows[name] = entry

    with tempfile.TemporaryDirectory() as tmp:
        imgs = {m: os.path.join(tmp, f"scene_{m}.tif") for m in sides}
        for m, sd in sides.items():
            write_scene(imgs[m], sd)
        engines = {}
        internal = {}
        e2e = {}
        e2e_x = {}
        for rep in range(args.repeat):
            td, nd, tf, nf = plain_passes(b.net, 1)
            record("plain torch dense pass", td, ceiling(), nd, DENSE_FLOP, 1)
            record("plain torch fast pass", tf, ceiling(), nf, FAST_FLOP, 16)
            for prec in precisions:
                for mode, flop, px in (("dense", DENSE_FLOP, 1), ("fast", FAST_FLOP, 16)):
                    key = (mode, prec)
                    tc, n_out, engines[key] = ours_compute(b, pixels[mode], mode, 1, prec)
                    net = engines[key].net  # one compute tile alone, best of 5 short runs: the kernel's own speed
                    tile = pixels[mode][:, :net.tile_input_px, :net.tile_input_px]
                    tt = best(lambda: net(tile, mean=engines[key].mean, inv_std=engines[key].inv_std), 5)
                    record(f"ours {mode} {prec}, one compute tile", tt, ceiling(), net.tile_px ** 2, flop, px)
                    c = ceiling()
                    record(f"ours {mode} {prec}, compute", tc, c, n_out, flop, px)
                    te, res = ours_end_to_end(b, imgs[mode], mode, 1, engines[key], tmp)
                    record(f"ours {mode} {prec}, end to end (+cost, 2 COGs)", te, c, n_out, flop, px)
                    e2e_x.setdefault(key, []).append(n_out * flop / te / 1e9 / c)
                    e2e.setdefault(key, []).append(te / tc)
                    internal.setdefault(key, []).append(res.seconds / res.timings["compute_s"])
        print(f"torch {torch.__version__}, {args.threads} threads; scenes tiled from the Massachusetts sample: "
              f"dense {args.side} px square ({args.side ** 2 / PX_PER_KM2:.3f} km2 at 0.8 m), fast {4 * args.side} px "
              f"square ({(4 * args.side) ** 2 / PX_PER_KM2:.2f} km2); best of {args.repeat} interleaved runs")
        cs = sorted(ceiling.all)
        print(f"matmul ceiling: median {cs[len(cs) // 2]:.1f} GFLOP/s (range {cs[0]:.0f}..{cs[-1]:.0f}; "
              f"each ratio below uses the ceiling measured next to it)")
        print(f"{'what':42s} {'seconds':>8s} {'GFLOP/s':>8s} {'x ceiling':>9s} {'s/km2@0.8m':>10s}")
        for name, (s_, g, r, k) in rows.items():
            print(f"{name:42s} {s_:8.3f} {g:8.1f} {r:9.2f} {k:10.3f}")
        bf_a, bf_b = torch.randn(2048, 2048, dtype=torch.bfloat16), torch.randn(2048, 2048, dtype=torch.bfloat16)
        if "bf16" in precisions:
            print(f"(bf16 matmul 2048^2 for reference: {2 * 2048 ** 3 / best(lambda: bf_a @ bf_b, 2) / 1e9:.0f} GFLOP/s)")
        targets = {"fp32": 0.6, "bf16": 1.5}
        for (mode, prec) in e2e:
            med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
            x, r = med(e2e_x[(mode, prec)]), med(e2e[(mode, prec)])
            print(f"{mode} {prec}: end to end x ceiling median {x:.2f} (target >= {targets[prec]}: "
                  f"{'met' if x >= targets[prec] else 'MISSED'}); end to end / compute alone median {r:.3f}, best "
                  f"{min(e2e[(mode, prec)]):.3f} (target <= 1.15: {'met' if r <= 1.15 else 'MISSED'}); "
                  f"end to end / its own compute time: best {min(internal[(mode, prec)]):.3f}")
        if args.memory:
            env = dict(os.environ, BENCH_THREADS=str(args.threads))
            for side in (int(v) for v in args.memory_sides.split(",")):
                path = os.path.join(tmp, f"mem{side}.tif")
                write_scene(path, side)
                out = subprocess.run([sys.executable, __file__, "--memory-child", path, "--tmp", tmp],
                                     capture_output=True, text=True, env=env, check=True).stdout
                _, km2, base, peak, dt, comp = next(line for line in out.splitlines() if line.startswith("MEM")).split()
                print(f"fast end to end, {side}x{side} px ({side ** 2 / PX_PER_KM2:4.1f} km2 at 0.8 m): peak RSS "
                      f"{peak} MB (at start {base} MB), {dt} s of which compute {comp} s")
                os.remove(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
