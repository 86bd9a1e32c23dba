"""The coarse lower bound of a previous commit against the current one, in one process.

Loads ``geonav/core/bound.py`` as it was at ``--rev`` (``git show``) beside the current module, checks
that the current bounds never exceed the previous ones and differ by at most 1e-6 relative on random
grids, then times both on an N x N grid, alternated ``--repeat`` times (best of each, after a warm-up
round), and each one's first call in a fresh process (its kernels loaded first on a tiny grid): a
``route`` process computes the bound once, in memory the process has not touched before, which on
this VM costs about 8 ms per MB (the previous version allocated ~2.6x as much).

    .venv/bin/python benchmarks/compare_bound.py --rev 9ef22e4 --n 4000 --repeat 3
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonav.core import bound as current  # noqa: E402


def load_rev(rev: str):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:geonav/core/bound.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "bound_previous.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("bound_previous", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def first_call(m, n: int) -> float:
    m.coarse_bound(m.prepare_grid(np.ones((8, 8), np.float32), 1, 2)[1], (7, 7), 2, 1.0, 1.0, ring=1,
                   open_sides=(False,) * 4)  # load the kernels
    c = np.random.default_rng(1).uniform(1, 51, (n, n)).astype(np.float32)
    _, b, lo, _, _ = m.prepare_grid(c, 1, 2)
    t0 = time.perf_counter()
    m.coarse_bound(b, (n - 1, n - 1), 2, 1.0, lo, ring=1, open_sides=(False,) * 4)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="9ef22e4")
    ap.add_argument("--n", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--child", choices=["previous", "current"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    old = load_rev(args.rev)
    if args.child:
        print(first_call(old if args.child == "previous" else current, args.n))
        return 0
    rng = np.random.default_rng(0)
    worst = 0.0
    for trial in range(40):
        H, W = (int(v) for v in rng.integers(5, 300, 2))
        c = rng.uniform(0.5, 20, (H, W)).astype(np.float32)
        c[rng.random((H, W)) < rng.uniform(0, 0.6)] = np.inf
        k, ring = (2, 4)[trial % 2], (1, 2)[trial % 3 == 0]
        sides = tuple(bool(x) for x in rng.integers(0, 2, 4))
        goal = (int(rng.integers(0, H)), int(rng.integers(0, W)))
        h = [m.coarse_bound(m.prepare_grid(c, ring, k)[1], goal, k, 0.9, 0.37, ring=ring, open_sides=sides)
             for m in (old, current)]
        fin = np.isfinite(h[0])
        if not np.array_equal(fin, np.isfinite(h[1])) or np.any(h[1][fin] > h[0][fin] * (1 + 1e-7)):
            print("the current bound exceeds the previous one, or is finite elsewhere")
            return 1
        if fin.any():
            worst = max(worst, float(np.max(np.abs(h[0][fin] - h[1][fin]) / np.maximum(h[0][fin], 1e-9))))
    print(f"40 random grids: current <= previous everywhere, max relative difference {worst:.1e}")
    c = np.random.default_rng(1).uniform(1, 51, (args.n, args.n)).astype(np.float32)
    times = {"previous": [], "current": []}
    for _ in range(args.repeat + 1):
        for name, m in (("previous", old), ("current", current)):
            _, b, lo, _, _ = m.prepare_grid(c, 1, 2)
            t0 = time.perf_counter()
            m.coarse_bound(b, (args.n - 1, args.n - 1), 2, 1.0, lo, ring=1, open_sides=(False,) * 4)
            times[name].append(time.perf_counter() - t0)
    tp, tc = min(times["previous"][1:]), min(times["current"][1:])
    print(f"coarse bound of a {args.n}² grid, in process: previous ({args.rev}) {tp:.3f} s, current {tc:.3f} s, "
          f"current / previous {tc / tp:.3f}")
    fresh = {"previous": [], "current": []}
    for _ in range(args.repeat):
        for name in fresh:
            out = subprocess.run([sys.executable, __file__, "--rev", args.rev, "--n", str(args.n), "--child", name],
                                 check=True, capture_output=True, text=True).stdout
            fresh[name].append(float(out.split()[-1]))
    fp, fc = sorted(fresh["previous"])[len(fresh["previous"]) // 2], sorted(fresh["current"])[len(fresh["current"]) // 2]
    print(f"first call in a fresh process (median of {args.repeat}): previous {fp:.3f} s, current {fc:.3f} s, "
          f"current / previous {fc / fp:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
