"""What single-threaded kernels per compute tile cost: ``classify_image`` now against a previous revision.

Usage::

    .venv/bin/python benchmarks/bench_threads.py --rev 10acfa2 [--repeat 3] [--side 2500]

Each configuration (dense on a ``--side``² scene, fast on a 2×``--side``² scene; fp32 and, where the CPU
has it, bf16) is classified end to end (probabilities + cost COGs, no quicklook) in a fresh process,
alternating the current checkout and ``--rev`` (checked out with ``git worktree`` into a temporary
folder and put first on ``PYTHONPATH``), ``--repeat`` times each after one warm-up pair. Printed: the
median whole-process wall time, system CPU time and peak RSS of each, and the median of the pairwise
ratios current ÷ previous. Then it checks that the current code gives identical bytes with 1 and 2
threads (the promise of docs/architecture.md) and reports whether ``--rev`` did.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))

CHILD = r"""
import os, sys, hashlib
sys.path.insert(0, {tests!r})
from classify_helpers import make_bundle
from geonav.config import CostProfile
from geonav.pipeline.classify import classify_image, set_cpu_threads
mode, prec, img, out, threads, digest = sys.argv[1:7]
set_cpu_threads(int(threads))
classify_image(make_bundle(0), img, os.path.join(out, "p.tif"), mode=mode, device="cpu", precision=prec,
               quicklook=False, cost_path=os.path.join(out, "c.tif"),
               cost_profile=CostProfile({{"building": 30, "road": 2, "grass": 5, "debris": 10}}))
if digest == "1":  # not in the timed runs: reading the whole raster back costs time and memory
    import rasterio
    with rasterio.open(os.path.join(out, "p.tif")) as src:
        print(hashlib.sha256(src.read().tobytes()).hexdigest())
"""


def run(pythonpath: str, args: list[str]) -> tuple[float, float, float, str]:
    """(wall s, system s, peak RSS MB, output hash) of one fresh process."""
    env = dict(os.environ, PYTHONPATH=pythonpath)
    t0 = time.perf_counter()
    # cwd: a folder without a geonav/ package, so PYTHONPATH decides which code is imported
    p = subprocess.Popen([sys.executable, "-c", CHILD.format(tests=str(ROOT / "tests")), *args], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    out, err = p.stdout.read(), p.stderr.read()
    if status != 0:
        raise SystemExit(f"child failed: {err.strip().splitlines()[-1] if err.strip() else status}")
    return wall, ru.ru_stime, ru.ru_maxrss / 1024, out.strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", required=True, help="previous revision to compare against (e.g. a commit hash)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--side", type=int, default=2500)
    a = ap.parse_args()
    from bench_classify import write_scene
    from geonav.ml.precision import bf16_support
    tmp = Path(tempfile.mkdtemp(prefix="bench_threads-"))
    old = tmp / "rev"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(old), a.rev], check=True)
    try:
        scenes = {"dense": tmp / "dense.tif", "fast": tmp / "fast.tif"}
        write_scene(str(scenes["dense"]), a.side)
        write_scene(str(scenes["fast"]), 2 * a.side)
        precs = ["fp32"] + (["bf16"] if bf16_support("cpu")[0] else [])
        print(f"{'config':12s} {'wall now / rev (s)':>20s} {'sys now / rev (s)':>19s} {'peak now / rev (MB)':>21s} "
              f"{'wall ratio':>10s}")
        for mode in ("dense", "fast"):
            for prec in precs:
                cur, prev, ratios = [], [], []
                for i in range(a.repeat + 1):
                    out = tempfile.mkdtemp(dir=tmp)
                    c = run(str(ROOT), [mode, prec, str(scenes[mode]), out, "2", "0"])
                    p = run(str(old), [mode, prec, str(scenes[mode]), out, "2", "0"])
                    if i:  # the first pair warms the page cache
                        cur.append(c)
                        prev.append(p)
                        ratios.append(c[0] / p[0])
                med = lambda rows, k: statistics.median(r[k] for r in rows)  # noqa: E731
                print(f"{mode + ' ' + prec:12s} {med(cur, 0):9.2f} / {med(prev, 0):<8.2f} {med(cur, 1):8.2f} / "
                      f"{med(prev, 1):<8.2f} {med(cur, 2):9.0f} / {med(prev, 2):<9.0f} {statistics.median(ratios):10.3f}")
                same = {}
                for name, path in (("now", str(ROOT)), ("rev", str(old))):
                    hashes = {run(path, [mode, prec, str(scenes[mode]), tempfile.mkdtemp(dir=tmp), t, "1"])[3]
                              for t in ("1", "2")}
                    same[name] = "identical" if len(hashes) == 1 else "DIFFERENT"
                print(f"{'':12s} threads 1 vs 2: now {same['now']}, rev {same['rev']}")
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)], check=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
