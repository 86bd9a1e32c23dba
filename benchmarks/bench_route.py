"""Routing benchmark: scikit-image MCP_Geometric vs pyastar2d vs geonav's exact A*, in one run.

Grid: a blocky random cost grid (25 x 25-pixel blocks, costs uniform in [1, 51], seed fixed), 8-connected,
route from the top-left to the bottom-right corner, at 1250² and 5000² (``--sizes`` to change), plus a
real-looking cost raster from the Massachusetts sample tile (1 + brightness × 59 / 255, nodata masked).

Printed per grid: wall time of each method (best of ``--repeat``), ratios to MCP and to pyastar2d measured
in the same run, each path's cost under the MCP metric (step length × mean of the two cells' costs; MCP's
is the optimum), the share of pixels geonav expanded, and geonav's peak search state per grid pixel.

    .venv/bin/python benchmarks/bench_route.py            # 1250² and 5000², ~1-2 minutes on 2 cores
    .venv/bin/python benchmarks/bench_route.py --sizes 1250 --repeat 3
    .venv/bin/python benchmarks/bench_route.py --sizes "" --no-sample --cli 4000 --repeat 3
    .venv/bin/python benchmarks/bench_route.py --sizes "" --no-sample --grow 6000 --repeat 3
    .venv/bin/python benchmarks/bench_route.py --sizes "" --no-sample --bound 4000 --repeat 3

With ``--cli N``: the whole ``lrnav-geo route`` process (start-up, imports, numba cache load, reading
the cost GeoTIFF, coarse bound, search, writing the GeoJSON) on an N x N blocky cost GeoTIFF (1 m
pixels, EPSG:32633), against MCP_Geometric's in-process ``find_costs`` on the same array, interleaved
``--repeat`` times (median of the ratios), in wall seconds and in CPU seconds (the process's user +
system time against MCP's ``process_time``: the figure that holds on a shared machine). Also: the process with an empty numba cache (a fresh clone:
compile + write the cache) and a start-up-only process (``route --help`` after importing what the
command imports), and the leg's cost from the GeoJSON against MCP's.

With ``--bound N``: the coarse lower bound alone (``core.bound``: block minima, dilation, block
Dijkstra) on the N x N blocky grid, against the whole search (bound included) of the corner-to-corner
leg on the same grid, in the same process: its share of a search.

With ``--grow N``: ``plan_route`` on an N x N blocky grid read in windows, with a cheap road far outside
the first window so that the leg's window grows (twice or more). The search continues in each larger
window (the default) against the previous behaviour, a fresh search in every window (the same windows,
``resume`` dropped), interleaved ``--repeat`` times: seconds, expansions and the leg's cost.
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


def write_cost_tif(path: str, c: np.ndarray) -> None:
    import rasterio
    from affine import Affine
    prof = dict(driver="GTiff", height=c.shape[0], width=c.shape[1], count=1, dtype="float32", crs="EPSG:32633",
                transform=Affine(1.0, 0, 500000.0, 0, -1.0, 6000000.0), tiled=True, blockxsize=512, blockysize=512,
                compress="zstd", predictor=3, nodata=float("nan"))
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(c[None])


def cli_route(n: int, repeat: int) -> dict:
    """Whole ``lrnav-geo route`` processes vs MCP_Geometric in process, interleaved."""
    import json
    import os
    import resource
    import subprocess
    import tempfile
    from skimage.graph import MCP_Geometric
    exe = str(Path(sys.executable).with_name("lrnav-geo"))
    c = blocky_grid(n)
    s, t = (0, 0), (n - 1, n - 1)
    start = f"{500000.5},{6000000 - 0.5}"
    goal = f"{500000.5 + n - 1},{6000000 - 0.5 - (n - 1)}"
    out = {"n": n, "cli_s": [], "mcp_s": [], "ratio": [], "cli_cpu": [], "mcp_cpu": [], "cpu_ratio": []}
    with tempfile.TemporaryDirectory() as tmp:
        tif = os.path.join(tmp, "cost.tif")
        write_cost_tif(tif, c)
        cmd = [exe, "route", tif, "--crs", "EPSG:32633", "--start", start, "--goal", goal, "-o",
               os.path.join(tmp, "r.geojson")]

        def run_cli(env=None) -> float:
            if os.path.exists(os.path.join(tmp, "r.geojson")):
                os.remove(os.path.join(tmp, "r.geojson"))
            t0 = time.perf_counter()
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run(cmd, check=True, capture_output=True, env=env)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out["cli_cpu"].append((r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime))
            return time.perf_counter() - t0

        # start-up alone: the whole process on a 64 x 64 raster (imports, numba cache load, read, write)
        tiny = os.path.join(tmp, "tiny.tif")
        write_cost_tif(tiny, blocky_grid(64))
        tiny_cmd = [exe, "route", tiny, "--crs", "EPSG:32633", "--start", start,
                    "--goal", f"{500000.5 + 63},{6000000 - 0.5 - 63}", "-o", os.path.join(tmp, "t.geojson")]
        out["startup_s"] = []
        for _ in range(3):
            if os.path.exists(os.path.join(tmp, "t.geojson")):
                os.remove(os.path.join(tmp, "t.geojson"))
            t0 = time.perf_counter()
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run(tiny_cmd, check=True, capture_output=True)
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out["startup_s"].append((time.perf_counter() - t0, r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime))
        # a fresh clone: an empty numba cache folder (compile + write it), then the same folder again
        fresh = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, "numba-cache"))
        out["cold_s"] = run_cli(fresh)
        out["cold_again_s"] = run_cli(fresh)
        out["cli_cpu"].clear()
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import geonav_cli.route, geonav.pipeline.route"], check=True)
        out["imports_s"] = time.perf_counter() - t0
        arr = np.where(np.isfinite(c), c, np.inf).astype(np.float64)
        # the router measures steps in ground metres (UTM's scale factor: 1 grid m = 1/0.9996 ground m here);
        # MCP gets the same lengths (constant over this small tile to < 1e-7)
        from geonav.io.rasters import open_raster
        with open_raster(tif, bands=[1]) as src:
            dx, dy = src.grid.step_lengths_m()
        sampling = (float(np.mean(dy)), float(np.mean(dx)))
        out["sampling"] = sampling
        for _ in range(repeat):
            tc = run_cli()
            t0, c0 = time.perf_counter(), time.process_time()
            m = MCP_Geometric(arr, fully_connected=True, sampling=sampling)
            cum, _ = m.find_costs([s], [t])
            tm, cm = time.perf_counter() - t0, time.process_time() - c0
            out["cli_s"].append(tc)
            out["mcp_s"].append(tm)
            out["ratio"].append(tc / tm)
            out["mcp_cpu"].append(cm)
            out["cpu_ratio"].append(sum(out["cli_cpu"][-1]) / cm)
            out["mcp_cost"] = float(cum[t])
        with open(os.path.join(tmp, "r.geojson")) as f:
            feats = json.load(f)["features"]
        out["cli_cost"] = float(next(ft for ft in feats if ft["properties"].get("name") == "route")["properties"]["cost"])
        t0 = time.perf_counter()
        r = search(c, s, t)
        out["kernel_s"] = time.perf_counter() - t0
        out["queue_grown"] = r.queue_grown
    return out


def _med(v):
    v = sorted(v)
    return v[len(v) // 2]


def bound_share(n: int, repeat: int) -> dict:
    """The coarse bound's time against the whole search's, same grid, same process."""
    from geonav.core.bound import coarse_bound, prepare_grid
    c = blocky_grid(n)

    def bound():
        _, bmin, c_lo, _, _ = prepare_grid(c, 2, 2)
        return coarse_bound(bmin, (n - 1, n - 1), 2, 1.0, c_lo, ring=1, open_sides=(False,) * 4)

    out = {"n": n, "bound_s": [], "search_s": []}
    bound()
    for _ in range(repeat):
        t0 = time.perf_counter()
        bound()
        out["bound_s"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        search(c, (0, 0), (n - 1, n - 1))
        out["search_s"].append(time.perf_counter() - t0)
    return out


def grow_route(n: int, repeat: int) -> dict:
    """A leg whose window grows: the continued search against a fresh search per window, interleaved."""
    from affine import Affine
    import geonav.core.route as route_mod
    from geonav.core.route import CostPatch, plan_route
    from geonav.grid import RasterGrid

    c = blocky_grid(n, seed=3)
    m = n // 20
    c[m, m:n - m] = c[m:n // 2, m] = c[m:n // 2, n - m] = 1.0  # a road near the top, two spurs down to mid-height
    grid = RasterGrid(n, n, Affine(1.0, 0, 500000.0, 0, -1.0, 6000000.0), "EPSG:32633")
    pts = [(n // 2, m), (n // 2, n - m)]

    def load(win):
        raw = c[win.slices]
        blocked = ~np.isfinite(raw)
        return CostPatch(raw, blocked, np.zeros_like(blocked), np.zeros_like(blocked), raw)

    real = route_mod.search

    def restart(*a, **kw):  # the previous behaviour: every window searched from scratch
        kw["resume"] = None
        return real(*a, **kw)

    out = {"n": n, "continued_s": [], "restart_s": []}
    for k in range(repeat + 1):  # round 0 loads (or compiles) the continuation's kernels: not timed
        for mode in ("continued", "restart"):
            route_mod.search = real if mode == "continued" else restart
            try:
                t0 = time.perf_counter()
                r = plan_route(grid, pts, load, max_full_px=n * n - 1, c_floor=1.0, margin_px=n // 16)
                if k:
                    out[f"{mode}_s"].append(time.perf_counter() - t0)
            finally:
                route_mod.search = real
            leg = r.legs[0]
            out[f"{mode}_cost"], out[f"{mode}_expanded"], out["grown"] = leg.cost, leg.expanded, leg.windows_grown
            out["window"] = (leg.window.height, leg.window.width)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1250,5000")
    ap.add_argument("--cli", type=int, default=0, help="also time the whole route CLI on an N x N GeoTIFF")
    ap.add_argument("--bound", type=int, default=0, help="also time the coarse bound alone on an N x N grid")
    ap.add_argument("--grow", type=int, default=0, help="also time a leg whose window grows on an N x N grid")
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
    if args.cli:
        o = cli_route(args.cli, args.repeat)
        print()
        print(f"route CLI, whole process, {o['n']}² blocky GeoTIFF, {args.repeat} interleaved runs:")
        print(f"  lrnav-geo route: median {_med(o['cli_s']):.2f} s (runs {', '.join(f'{v:.2f}' for v in o['cli_s'])})")
        print(f"  MCP_Geometric find_costs in process: median {_med(o['mcp_s']):.2f} s "
              f"(runs {', '.join(f'{v:.2f}' for v in o['mcp_s'])})")
        print(f"  ratio CLI / MCP: median {_med(o['ratio']):.3f} (runs {', '.join(f'{v:.3f}' for v in o['ratio'])}); "
              f"target <= 0.3")
        print(f"  CLI CPU, user / system s per run: {', '.join(f'{u:.2f}/{k:.2f}' for u, k in o['cli_cpu'])} "
              f"(system time is mostly first touches of fresh memory: it swings with the VM's memory state)")
        print(f"  MCP CPU (process_time) per run: {', '.join(f'{v:.2f}' for v in o['mcp_cpu'])} s")
        print(f"  CPU ratio, CLI (user + system) / MCP: median {_med(o['cpu_ratio']):.3f} "
              f"(runs {', '.join(f'{v:.3f}' for v in o['cpu_ratio'])}); target <= 0.3 "
              f"(the figure to trust on a shared machine)")
        print(f"  fresh numba cache: first process {o['cold_s']:.2f} s (compiles, writes the cache), "
              f"second {o['cold_again_s']:.2f} s; imports alone {o['imports_s']:.2f} s; "
              f"search() in process {o['kernel_s']:.2f} s (queue grown in place {o['queue_grown']}x)")
        su = sorted(o["startup_s"])
        print(f"  start-up alone (whole process on a 64² raster): median {su[1][0]:.2f} s wall, "
              f"{su[1][1]:.2f} s CPU (runs {', '.join(f'{w:.2f}/{c:.2f}' for w, c in o['startup_s'])})")
        print(f"  cost: CLI {o['cli_cost']:.3f}, MCP {o['mcp_cost']:.3f} with the same ground step lengths "
              f"(dy, dx = {o['sampling'][0]:.7f}, {o['sampling'][1]:.7f} m) "
              f"(rel. diff {abs(o['cli_cost'] - o['mcp_cost']) / o['mcp_cost']:.1e})")
        if abs(o["cli_cost"] - o["mcp_cost"]) > 1e-6 * o["mcp_cost"] + 1e-3:
            bad.append({"grid": f"CLI {o['n']}²"})
    if args.bound:
        o = bound_share(args.bound, args.repeat)
        print()
        print(f"coarse bound alone on a {o['n']}² blocky grid: median {_med(o['bound_s']):.3f} s "
              f"(runs {', '.join(f'{v:.3f}' for v in o['bound_s'])}); whole search, bound included: median "
              f"{_med(o['search_s']):.2f} s; bound / search {_med(o['bound_s']) / _med(o['search_s']):.3f}")
    if args.grow:
        o = grow_route(args.grow, args.repeat)
        ratio = _med([a / b for a, b in zip(o["continued_s"], o["restart_s"])])
        print()
        print(f"a leg whose window grows {o['grown']}x on a {o['n']}² blocky grid (final window "
              f"{o['window'][0]}x{o['window'][1]}), {args.repeat} interleaved runs:")
        print(f"  continued search: median {_med(o['continued_s']):.2f} s, {o['continued_expanded']} expansions, "
              f"cost {o['continued_cost']:.3f}")
        print(f"  a fresh search per window (before): median {_med(o['restart_s']):.2f} s, "
              f"{o['restart_expanded']} expansions in the last window, cost {o['restart_cost']:.3f}")
        print(f"  continued / fresh per window: median {ratio:.3f}")
        if abs(o["continued_cost"] - o["restart_cost"]) > 1e-9 * o["restart_cost"]:
            bad.append({"grid": f"grow {o['n']}²"})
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
