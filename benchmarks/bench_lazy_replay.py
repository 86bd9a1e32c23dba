"""The search side of lazy routing, replayed on a classified cost raster: continued rounds vs restarted rounds.

Usage::

    .venv/bin/python benchmarks/bench_lazy_replay.py COST.tif MODEL.lrnav [--case short|diagonal] [--block 128]
        [--methods repaired,restarted] [--json out.json]

``COST.tif`` is ``classify --cost`` of a scene (e.g. the ``--side`` x ``--side`` scene of
``benchmarks/bench_lazy.py``) with ``MODEL`` and the demo profile. The lazy router
(:func:`geonav.core.lazy.route_lazily`) runs on a :class:`~geonav.core.lazy.LazyCost` whose "classifier"
copies blocks out of that raster, so the rounds, the classified share and the route are exactly those of
``route --model`` with that model (same floor, same blocks), without the CNN's time: what is measured is
the search, the part issue 27 changes. The waypoints are those of ``bench_lazy.py`` (``short``: about
2.5 km at 0.8 m on 5000 px; ``diagonal``: corner to corner). Each method's route is compared with one
exact search of the fully classified raster (same pixels, relative cost difference).

Printed per method: search wall seconds, process CPU seconds (less sensitive to a shared machine),
rounds, classified share, expansions, and the per-round blocks / search seconds / expansions.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cost")
    ap.add_argument("model")
    ap.add_argument("--profile", default=str(ROOT / "sample_tiles" / "demo" / "mission.toml"))
    ap.add_argument("--case", choices=["short", "diagonal"], default="short")
    ap.add_argument("--block", type=int, default=128)
    ap.add_argument("--methods", default="repaired,restarted")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    import rasterio

    from geonav.core.astar import warm_up
    from geonav.core.lazy import LazyCost, LazyStats, route_lazily
    from geonav.core.route import CostPatch, plan_route
    from geonav.grid import RasterGrid
    from geonav.io.profiles import load_profile
    from geonav.ml.bundle import load_model
    from geonav.pipeline.lazy_route import model_cost_floor

    prof = load_profile(args.profile)
    bundle = load_model(args.model)
    floor = model_cost_floor(bundle, prof.cost.weights_for(bundle.class_names), prof.cost.c_unknown, prof.cost.c_min)
    with rasterio.open(args.cost) as ds:
        cost = ds.read(1).astype(np.float32)
        grid = RasterGrid(ds.height, ds.width, ds.transform, ds.crs)
    cost = np.where(np.isfinite(cost), cost, np.inf).astype(np.float32)
    side = grid.height
    d, r0 = int(round(side * 0.44)), int(side * 0.2)
    wp = [(r0, r0 + int(side * 0.04)), (r0 + d, r0 + d)] if args.case == "short" else \
        [(20, 20), (side - 21, side - 21)]
    ok = cost[np.isfinite(cost)]
    print(f"{args.cost}: {grid.height}x{grid.width} px, floor {floor:.4f} per m, cheapest pixel {ok.min():.4f}, "
          f"median {np.median(ok):.3f}; waypoints {wp}", flush=True)
    warm_up()

    def load(win):
        c = cost[win.slices]
        blocked = ~np.isfinite(c)
        none = np.zeros_like(blocked)
        return CostPatch(c, blocked, none, none, None)

    t0 = time.perf_counter()
    ref = plan_route(grid, wp, load, c_floor=floor)
    full_s = time.perf_counter() - t0
    print(f"one search of the fully classified raster: {full_s:.1f} s, cost {ref.total('cost'):.3f}", flush=True)
    results = []
    for method in [m for m in args.methods.split(",") if m]:
        lazy = LazyCost(grid.shape, block_px=args.block, floor=floor, classify=lambda wins: [cost[w.slices] for w in wins])
        stats = LazyStats()
        c0, t0 = time.process_time(), time.perf_counter()
        r = route_lazily(grid, wp, lazy, stats=stats, repair=(method == "repaired"))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rel = abs(r.total("cost") - ref.total("cost")) / ref.total("cost")
        same = bool(np.array_equal(r.rows, ref.rows) and np.array_equal(r.cols, ref.cols))
        out = {"method": method, "search_s": round(stats.search_s, 2), "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
               "rounds": stats.rounds, "share": round(lazy.coverage(), 4),
               "blocks": f"{int(lazy.known.sum())}/{lazy.known.size}",
               "expanded": int(sum(p["expanded"] for p in stats.per_round)), "same_path": same, "cost_rel_diff": rel,
               "per_round": [(p["round"], p["new_blocks"], round(p["search_s"], 2), int(p["expanded"]))
                             for p in stats.per_round]}
        results.append(out)
        print(json.dumps(out), flush=True)
    print(f"\n{'method':10s} {'search_s':>9s} {'cpu_s':>7s} {'rounds':>6s} {'share':>7s} {'blocks':>10s} "
          f"{'expanded':>11s} {'same':>5s}")
    for o in results:
        print(f"{o['method']:10s} {o['search_s']:9.1f} {o['cpu_s']:7.1f} {o['rounds']:6d} {o['share']:7.1%} "
              f"{o['blocks']:>10s} {o['expanded']:11d} {str(o['same_path']):>5s}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
