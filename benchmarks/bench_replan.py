"""Incremental replanning benchmark: D* Lite repair vs geonav's A* from scratch, in one run.

Grid: the routing benchmark's blocky random cost grid (25 x 25-pixel blocks, costs uniform in [1, 51]),
``--size`` pixels square (default 2500), 8-connected; the robot starts near the top-left corner and the
goal is near the bottom-right one. Per cycle the robot drives ``--drive-px`` pixels along its current
route, then the cells within ``r`` of it (a square: (2r+1)² cells; ``--radii``: 1 %, 0.5 %, 0.1 % of 2500²)
get new costs as a sensor would report them (each perceived cell re-drawn in [1, 51], 10 % of them walls),
and both planners replan from where it stands:

* incremental: :meth:`IncrementalPlanner.update_costs` + :meth:`IncrementalPlanner.plan`;
* from scratch: :func:`geonav.core.astar.search` on the updated grid (what a planner without memory does).

Printed: per cycle both times, their ratio and both path costs (they must agree: both are exact), then
the median ratio, the initial D* Lite search time against one A* search, and the planner's state per pixel.

    .venv/bin/python benchmarks/bench_replan.py                 # 2500², 6 cycles, ~1-2 minutes on 2 cores
    .venv/bin/python benchmarks/bench_replan.py --size 1000 --radii 50 --cycles 3
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonav.core.astar import search  # noqa: E402
from geonav.core.dstar import IncrementalPlanner  # noqa: E402


def blocky_grid(n: int, *, block: int = 25, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    b = rng.uniform(1.0, 51.0, (-(-n // block),) * 2)
    return np.kron(b, np.ones((block, block)))[:n, :n].astype(np.float32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2500)
    ap.add_argument("--cycles", type=int, default=2, help="cycles per change size")
    ap.add_argument("--radii", default="124,88,39",
                    help="half-widths in px of the changed square, one size after the other (2500²: 1 %%, 0.5 %%, 0.1 %%)")
    ap.add_argument("--drive-px", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    args, _ = ap.parse_known_args(argv)
    n = args.size
    c = blocky_grid(n)
    rng = np.random.default_rng(args.seed)
    start, goal = (50, 50), (n - 50, n - 50)
    search(c[:64, :64], (0, 0), (63, 63))  # compile outside the timings
    IncrementalPlanner(c[:64, :64], (0, 0), (63, 63), c_floor=1.0).plan()

    t0 = time.perf_counter()
    ref = search(c, start, goal)
    t_astar0 = time.perf_counter() - t0
    t0 = time.perf_counter()
    planner = IncrementalPlanner(c, start, goal, c_floor=1.0)
    res = planner.plan()
    t_d0 = time.perf_counter() - t0
    print(f"grid {n}x{n}: first search A* {t_astar0:.2f} s (cost {ref.cost:.1f}), D* Lite {t_d0:.2f} s "
          f"(cost {res.cost:.1f}); D* Lite state {planner.state_bytes / c.size:.1f} bytes/pixel")
    radii = [int(v) for v in args.radii.split(",")]
    print(f"per cycle: the robot drives {args.drive_px} px, then the (2r+1)² cells around it change")
    print(f"{'cycle':>5} {'changed':>8} {'D* Lite s':>10} {'A* s':>8} {'speed-up':>9} {'D* cost':>12} {'A* cost':>12} "
          f"{'pops':>9}")
    ratios: dict[int, list[float]] = {r: [] for r in radii}
    pos = start
    for k, r in enumerate([r for r in radii for _ in range(args.cycles)]):
        path = res.path
        pos = tuple(int(v) for v in path[min(args.drive_px, len(path) - 1)])
        planner.move_to(pos)
        r0, r1 = max(pos[0] - r, 0), min(pos[0] + r + 1, n)
        c0, c1 = max(pos[1] - r, 0), min(pos[1] + r + 1, n)
        rr, cc = np.mgrid[r0:r1, c0:c1]
        rr, cc = rr.ravel(), cc.ravel()
        new = rng.uniform(1.0, 51.0, rr.size).astype(np.float32)
        new[rng.random(rr.size) < 0.10] = np.inf
        keep = ~((rr == pos[0]) & (cc == pos[1]))
        rr, cc, new = rr[keep], cc[keep], new[keep]
        c[rr, cc] = new
        t0 = time.perf_counter()
        planner.update_costs(rr, cc, new)
        res = planner.plan()
        t_inc = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref = search(c, pos, goal)
        t_full = time.perf_counter() - t0
        ratios[r].append(t_full / t_inc)
        print(f"{k + 1:>5} {rr.size / c.size:>8.2%} {t_inc:>10.3f} {t_full:>8.3f} {t_full / t_inc:>8.1f}x {res.cost:>12.2f} {ref.cost:>12.2f} "
              f"{res.expanded:>9}")
        if abs(res.cost - ref.cost) > 1e-9 * ref.cost:
            print("MISMATCH: the incremental cost differs from A*'s", file=sys.stderr)
            return 1
    for r, v in ratios.items():
        print(f"{(2 * r + 1) ** 2 / c.size:.2%} of the cells changed: incremental replanning {np.median(v):.1f}x faster "
              f"than A* from scratch (median of {len(v)}, min {min(v):.1f}x)")
    print(f"D* Lite state {planner.state_bytes / c.size:.1f} bytes/pixel after the run "
          f"(A*'s own search state: {ref.state_bytes / c.size:.1f} bytes/pixel)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
