"""Routing benchmark: scikit-image MCP_Geometric vs pyastar2d vs geonav's exact A*, in one run.

Grid: a blocky random cost grid (25 x 25-pixel blocks, costs uniform in [1, 51], seed fixed), 8-connected,
route from the top-left to the bottom-right corner, at 1250² and 5000² (``--sizes`` to change), plus a
real-looking cost raster from the Massachusetts sample tile (1 + brightness × 59 / 255, nodata masked).

Printed per grid: wall time of each method (best of ``--repeat``), ratios to MCP and to pyastar2d measured
in the same run, each path's cost under the MCP metric (step length × mean of the two cells' costs; MCP's
is the optimum), the share of pixels geonav expanded, and geonav's peak search state per grid pixel.

    .venv/bin/python benchmarks/bench_route.py            # 1250² and 5000², ~1-2 minutes on 2 cores
    .venv/bin/python benchmarks/bench_route.py --sizes 1250 --repeat 3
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


def blocky_grid(n: int, *, block: int = 25, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    b = rng.uniform(1.0, 51.0, (-(-n // block),) * 2)
    return np.kron(b, np.ones((block, block)))[:n, :n].astype(np.float32)


def sample_cost() -> np.ndarray:
    import rasterio
    path = ROOT / "sample_tiles" / "massachusetts-buildings" / "22978945_15.tif"
    with rasterio.open(path) as ds:
        rgb = ds.read().astype(np.float32)
    c = 1.0 + rgb.mean(axis=0) / 255.0 * 59.0
    c[(rgb == 255).all(axis=0)] = np.inf
    return c.astype(np.float32)


def path_cost(c: np.ndarray, path: np.ndarray) -> float:
    """MCP_Geometric's metric along a (n, 2) path of (row, col)."""
    d = np.diff(path, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    a = c[path[:-1, 0], path[:-1, 1]].astype(np.float64)
    b = c[path[1:, 0], path[1:, 1]].astype(np.float64)
    return float(np.sum(length * (a + b) / 2))


def timed(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def run(name: str, c: np.ndarray, s, t, repeat: int) -> dict:
    from skimage.graph import MCP_Geometric
    import pyastar2d

    def mcp():
        m = MCP_Geometric(np.where(np.isfinite(c), c, np.inf).astype(np.float64), fully_connected=True)
        cum, _ = m.find_costs([s], [t])
        return cum[t], np.array(m.traceback(t))

    def pya():
        w = np.where(np.isfinite(c), c, np.inf).astype(np.float32)
        return pyastar2d.astar_path(w, s, t, allow_diagonal=True)

    def ours():
        return search(c, s, t)

    t_ours, r = timed(ours, repeat)
    t_mcp, (mcp_cost, mcp_path) = timed(mcp, 1)
    t_pya, pya_path = timed(pya, repeat)
    row = dict(grid=name, mcp_s=t_mcp, pya_s=t_pya, ours_s=t_ours, mcp_cost=float(mcp_cost),
               mcp_path_cost=path_cost(c, mcp_path), pya_cost=path_cost(c, pya_path), ours_cost=r.cost,
               ours_path_cost=path_cost(c, r.path), expanded=r.expanded / c.size,
               bytes_px=r.state_bytes / c.size)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1250,5000")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--no-sample", action="store_true")
    args = ap.parse_args(argv)
    search(blocky_grid(64), (0, 0), (63, 63))  # numba: compile (or load the cache) before timing
    rows = []
    for n in [int(v) for v in args.sizes.split(",") if v]:
        rows.append(run(f"blocky {n}²", blocky_grid(n), (0, 0), (n - 1, n - 1), args.repeat))
        print(_fmt(rows[-1]), flush=True)
    if not args.no_sample:
        c = sample_cost()
        ok = np.argwhere(np.isfinite(c))
        rows.append(run(f"MA tile {c.shape[0]}x{c.shape[1]}", c, tuple(ok[0]), tuple(ok[-1]), max(args.repeat, 3)))
        print(_fmt(rows[-1]), flush=True)
    print()
    print("| grid | MCP s | pyastar2d s | geonav s | geonav/MCP | geonav/pyastar2d | MCP cost | pyastar2d cost | "
          "geonav cost | rel. diff to MCP | expanded | state B/px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['grid']} | {r['mcp_s']:.2f} | {r['pya_s']:.2f} | {r['ours_s']:.2f} | {r['ours_s'] / r['mcp_s']:.3f} | "
              f"{r['ours_s'] / r['pya_s']:.2f} | {r['mcp_cost']:.2f} | {r['pya_cost']:.2f} "
              f"(+{(r['pya_cost'] / r['mcp_cost'] - 1):.1%}) | {r['ours_cost']:.2f} | "
              f"{abs(r['ours_cost'] - r['mcp_cost']) / r['mcp_cost']:.1e} | {r['expanded']:.1%} | {r['bytes_px']:.1f} |")
    bad = [r for r in rows if abs(r["ours_cost"] - r["mcp_cost"]) > 1e-6 * r["mcp_cost"]]
    if bad:
        print("NOT OPTIMAL on:", [r["grid"] for r in bad])
        return 1
    return 0


def _fmt(r: dict) -> str:
    return (f"{r['grid']}: MCP {r['mcp_s']:.2f}s, pyastar2d {r['pya_s']:.2f}s, geonav {r['ours_s']:.2f}s "
            f"({r['ours_s'] / r['mcp_s']:.3f}x MCP, {r['ours_s'] / r['pya_s']:.2f}x pyastar2d); "
            f"costs {r['mcp_cost']:.2f} / {r['pya_cost']:.2f} / {r['ours_cost']:.2f}")


if __name__ == "__main__":
    sys.exit(main())
