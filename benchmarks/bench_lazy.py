"""Lazy routing (``route --model``) against classify-everything-then-route, in one run.

Usage: ``.venv/bin/python benchmarks/bench_lazy.py [--side 5000] [--mode dense] [--precision auto] [--epochs 6]
[--cases short,diagonal,weak,featureless] [--restarted] [--blocks 64,128,256] [--json out.json]
[--figure docs/img/lazy_coverage.png]``

Set-up (in a temporary folder): the Massachusetts tile's buildings are rasterised, a Method B dataset
(buildings vs. ``other``, top/bottom halves) is built and two models are trained: a normal one
(``--epochs``) and a weak one (1 epoch). The scene is the real tile mirror-tiled
into a ``--side`` x ``--side`` px tiled GeoTIFF (0.8 m pixels). The demo mission profile prices the cost.

Measured, each in the same process, with a fresh engine per case and no block cache:

1. baseline: ``classify_image`` of the whole scene with a cost raster (``--mode``) + ``route_on_raster``;
2. lazy: ``route_from_image`` (same mode, same precision), exact: its cost and path are compared with the
   baseline's; with ``--restarted`` also the previous method (every round a whole new search) on the
   same engine, for the measure-and-pick of issue 27;

for (a) a route of about 2.5 km inside the scene, (b) the scene's full diagonal, (c) the weak model on
route (a), (d) a featureless scene (uniform grey with sensor noise) on route (a). Reported: classified
share, blocks, rounds, wall time of each and the ratio lazy / baseline, the per-round blocks, classify
and search seconds, and the seconds per classified block in both runs (the halo share of the lazy
blocks against the baseline's compute tiles). ``--blocks`` repeats case (a) with other processing
block sizes (the block-size default). The CPU is printed (model name and bf16/AMX flags).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))

MA = ROOT / "sample_tiles" / "massachusetts-buildings"
PROFILE = ROOT / "sample_tiles" / "demo" / "mission.toml"


def train_models(tmp: str, epochs: int) -> tuple[str, str]:
    """Train the normal and the weak model into ``tmp`` (kept there: a rerun with the same folder reuses them)."""
    from geonav.core.splits import SplitSpec
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, make_dataset
    from geonav.pipeline.rasterize import rasterize_labels
    from geonav.pipeline.train import train_model

    os.makedirs(tmp, exist_ok=True)
    img = MA / "22978945_15.tif"
    masks, ds = os.path.join(tmp, "masks.tif"), os.path.join(tmp, "train.npz")
    rasterize_labels(img, masks, labels_path=MA / "buildings_22978945_15.gpkg", class_field="class",
                     classes="1=building")
    make_dataset([ImagePair(str(img), masks)], ClassOptions(),
                 DatasetConfig(method="B", background="other", count=10000, split=SplitSpec("halves"), seed=0), ds)
    good, weak = os.path.join(tmp, f"good{epochs}.lrnav"), os.path.join(tmp, "weak.lrnav")
    if os.path.exists(good) and os.path.exists(weak):
        return good, weak
    t0 = time.perf_counter()
    train_model(ds, good, config=TrainConfig(epochs=epochs, seed=0, device="cpu"))
    t1 = time.perf_counter()
    train_model(ds, weak, config=TrainConfig(epochs=1, seed=0, device="cpu"))
    print(f"trained: {epochs} epochs in {t1 - t0:.0f} s; weak model (1 epoch) in "
          f"{time.perf_counter() - t1:.0f} s", flush=True)
    return good, weak


def featureless(path: str, side: int) -> None:
    import rasterio
    from affine import Affine
    rng = np.random.default_rng(0)
    prof = dict(driver="GTiff", height=side, width=side, count=3, dtype="uint8", crs="EPSG:32633",
                transform=Affine(0.8, 0, 500000.0, 0, -0.8, 6000000.0), tiled=True, blockxsize=256,
                blockysize=256, compress="deflate")
    with rasterio.open(path, "w", **prof) as dst:
        for r in range(0, side, 1024):
            h = min(1024, side - r)
            base = np.array([118, 124, 96], np.float32)[:, None, None]  # a uniform field
            t = np.clip(base + rng.normal(0, 3, (3, h, side)), 0, 254).astype(np.uint8)
            dst.write(t, window=rasterio.windows.Window(0, r, side, h))


def lonlat(img: str, r: int, c: int):
    import rasterio
    from pyproj import Transformer
    with rasterio.open(img) as ds:
        x, y = ds.xy(r, c)
        return Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(x, y)


def snap_passable(cost_path: str, lon: float, lat: float, radius: int = 64):
    """The centre of the passable cost pixel nearest to (lon, lat): a corner of the scene may be a
    building the profile makes impassable (a hazard limit), which no router can start on."""
    import rasterio
    from pyproj import Transformer
    with rasterio.open(cost_path) as ds:
        x, y = Transformer.from_crs("EPSG:4326", ds.crs, always_xy=True).transform(lon, lat)
        r, c = ds.index(x, y)
        r0, c0 = max(r - radius, 0), max(c - radius, 0)
        win = rasterio.windows.Window(c0, r0, min(2 * radius + 1, ds.width - c0), min(2 * radius + 1, ds.height - r0))
        a = ds.read(1, window=win, masked=True)
        ok = ~np.ma.getmaskarray(a) & np.isfinite(a.filled(np.nan))
        if ok[r - r0, c - c0]:
            return lon, lat
        rr, cc = np.nonzero(ok)
        if rr.size == 0:
            raise SystemExit(f"no passable pixel within {radius} px of ({lon}, {lat}) in {cost_path}")
        i = int(np.argmin((rr - (r - r0)) ** 2 + (cc - (c - c0)) ** 2))
        x2, y2 = ds.xy(int(rr[i]) + r0, int(cc[i]) + c0)
        return Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True).transform(x2, y2)


def cpu_name() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown CPU"
    name = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("model name")), "unknown CPU")
    flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
    have = [f for f in ("avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{name} ({os.cpu_count()} cores; {', '.join(have) or 'no avx512'})"


def run_case(name, model, img, tmp, start_rc, goal_rc, mode, block_px, figure=None, precision="auto",
             restarted=False) -> dict:
    from geonav.io.profiles import load_profile
    from geonav.ml.bundle import load_model
    from geonav.pipeline.classify import BlockEngine, classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster

    prof = load_profile(PROFILE)
    bundle = load_model(model)
    s, g = lonlat(img, *start_rc), lonlat(img, *goal_rc)
    probs, cost = os.path.join(tmp, f"{name}_p.tif"), os.path.join(tmp, f"{name}_c.tif")
    t0 = time.perf_counter()
    eng = BlockEngine(bundle, mode=mode, device="cpu", precision=precision)
    res = classify_image(bundle, img, probs, mode=mode, cost_path=cost, cost_profile=prof.cost, engine=eng,
                         quicklook=False)
    t_cls = time.perf_counter() - t0
    s, g = snap_passable(cost, *s), snap_passable(cost, *g)
    ref = route_on_raster(cost, start=s, goal=g, profile=prof)
    t_base = time.perf_counter() - t0
    t0 = time.perf_counter()
    eng2 = BlockEngine(bundle, mode=mode, device="cpu", precision=precision)
    cov = figure and os.path.join(tmp, f"{name}_cov.tif")
    lazy = route_from_image(bundle, img, start=s, goal=g, profile=prof, mode=mode, block_px=block_px, engine=eng2,
                            coverage=cov, precision=precision)
    t_lazy = time.perf_counter() - t0
    old = None
    if restarted:  # the previous method, same engine (its blocks computed again: no cache)
        t1 = time.perf_counter()
        eng3 = BlockEngine(bundle, mode=mode, device="cpu", precision=precision)
        o = route_from_image(bundle, img, start=s, goal=g, profile=prof, mode=mode, block_px=block_px, engine=eng3,
                             precision=precision, repair=False)
        old = {"lazy_s": round(time.perf_counter() - t1, 2), "search_s": round(o.stats.search_s, 2),
               "classify_s": round(o.stats.classify_s, 2), "rounds": o.stats.rounds,
               "expanded": sum(r["expanded"] for r in o.stats.per_round),
               "same_path": bool(np.array_equal(o.route.rows, ref.route.rows) and np.array_equal(o.route.cols, ref.route.cols))}
    for p in (probs, cost):
        os.remove(p)
    R, L = ref.route, lazy.route
    rep = lazy.report()
    rel = abs(L.total("cost") - R.total("cost")) / R.total("cost")
    same = bool(np.array_equal(R.rows, L.rows) and np.array_equal(R.cols, L.cols))
    if figure:
        import shutil
        shutil.copyfile(lazy.quicklook_path, figure)
    out = {"case": name, "mode": mode, "block_px": lazy.block_px, "route_m": round(R.total("length_m"), 1),
           "baseline_s": round(t_base, 2), "baseline_classify_s": round(t_cls, 2), "lazy_s": round(t_lazy, 2),
           "time_ratio": round(t_lazy / t_base, 3), "classified_share": round(lazy.classified_share, 4),
           "blocks": f"{lazy.blocks_classified}/{lazy.stats.blocks_total}", "rounds": lazy.stats.rounds,
           "lazy_classify_s": round(lazy.stats.classify_s, 2), "lazy_search_s": round(lazy.stats.search_s, 2),
           "floor": round(lazy.floor, 3), "cost_rel_diff": rel, "same_path": same,
           "precision": lazy.precision, "baseline_s_per_block": round(t_cls / max(res.n_blocks, 1), 4),
           "baseline_blocks": res.n_blocks, "lazy_s_per_block": rep["classify_s_per_block"],
           "expanded": sum(r["expanded"] for r in lazy.stats.per_round), "per_round": rep["per_round"],
           "restarted": old}
    print(json.dumps(out), flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=5000)
    ap.add_argument("--mode", choices=["dense", "fast"], default="dense")
    ap.add_argument("--precision", choices=["fp32", "bf16", "auto"], default="auto",
                    help="CNN precision of both runs (default auto, the CLI's default)")
    ap.add_argument("--restarted", action="store_true", help="also time the previous method (no search repair)")
    ap.add_argument("--blocks", default="", help="also run case 'short' with these block sizes, e.g. 64,128,256")
    ap.add_argument("--block", type=int, default=None, help="processing block (default 128 dense, 64 fast)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cases", default="short,diagonal,weak,featureless")
    ap.add_argument("--json", default=None)
    ap.add_argument("--models", default=None, help="folder to keep the trained models in and reuse them from")
    ap.add_argument("--figure", default=None, help="copy the short route's coverage quicklook here")
    ap.add_argument("--route-px", type=int, default=None,
                    help="the short route's extent in image px each way (default 0.44 x --side; fix it, e.g. 2200, "
                         "and raise --side to see how the ratio falls as the image grows around the same route)")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    from bench_classify import write_scene

    block = args.block or (128 if args.mode == "dense" else 64)
    side = args.side
    # ~2.5 km route at 0.8 m (3125 px) inside the scene, scaled with --side (5000 px -> 2200 px each way)
    d = args.route_px or int(round(side * 0.44))
    r0 = int(side * 0.2)
    short = ((r0, r0 + int(side * 0.04)), (r0 + d, r0 + d))
    diag = ((20, 20), (side - 21, side - 21))
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_lazy_") as tmp:
        good, weak = train_models(args.models or tmp, args.epochs)
        scene = os.path.join(tmp, "scene.tif")
        write_scene(scene, side)
        cases = args.cases.split(",")
        kw = dict(precision=args.precision, restarted=args.restarted)
        print(f"CPU: {cpu_name()}", flush=True)
        if "short" in cases:
            results.append(run_case("short", good, scene, tmp, *short, args.mode, block, figure=args.figure, **kw))
        if "diagonal" in cases:
            results.append(run_case("diagonal", good, scene, tmp, *diag, args.mode, block, **kw))
        if "weak" in cases:
            results.append(run_case("weak", weak, scene, tmp, *short, args.mode, block, **kw))
        if "featureless" in cases:
            flat = os.path.join(tmp, "flat.tif")
            featureless(flat, side)
            results.append(run_case("featureless", good, flat, tmp, *short, args.mode, block, **kw))
        for b in [int(v) for v in args.blocks.split(",") if v]:
            results.append(run_case(f"short@{b}", good, scene, tmp, *short, args.mode, b, precision=args.precision))
    print(f"\nscene {side}x{side} px (0.8 m), mode {args.mode}, precision {args.precision}, blocks {block} px, "
          f"{args.threads} threads, CPU {cpu_name()}")
    print(f"{'case':12s} {'route_m':>8s} {'share':>7s} {'blocks':>10s} {'rounds':>6s} {'base_s':>7s} {'lazy_s':>7s} "
          f"{'(cls + search)':>15s} {'ratio':>6s} {'same':>5s} {'s/blk base':>10s} {'s/blk lazy':>10s} {'restarted_s':>11s}")
    for r in results:
        old = r.get("restarted")
        print(f"{r['case']:12s} {r['route_m']:8.0f} {r['classified_share']:7.1%} {r['blocks']:>10s} {r['rounds']:6d} "
              f"{r['baseline_s']:7.1f} {r['lazy_s']:7.1f} {r['lazy_classify_s']:7.1f}+{r['lazy_search_s']:<7.1f} "
              f"{r['time_ratio']:6.2f} {str(r['same_path']):>5s} {r['baseline_s_per_block']:10.4f} "
              f"{(r['lazy_s_per_block'] or 0):10.4f} {(old['lazy_s'] if old else float('nan')):11.1f}")
    for r in results:
        print(f"\n{r['case']}: per round (blocks classified after it, classify s, search s, expansions)")
        print("  " + "  ".join(f"{p['round']}:{p['blocks']}/{p['classify_s']:.2f}/{p['search_s']:.2f}/{p['expanded']}"
                               for p in r["per_round"]))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
