"""The context network's dense classification against the reference network's, end to end, same scene and GSD.

Usage::

    .venv/bin/python benchmarks/bench_context.py [--side 2500] [--repeat 3] [--memory]

Each run is a fresh process classifying a ``--side``² scene (the Massachusetts tile mirror-tiled, as in
``bench_classify.py``) end to end with ``classify_image`` (probabilities + cost COGs, no quicklook), dense
mode, fp32 and (where the CPU has it) bf16, the reference network and the context network (default
widths) alternated ``--repeat`` times after a warm-up pair. Printed: the median wall time and s per km² at
0.8 m of each, and the median of the pairwise ratios context ÷ reference (target: <= 1). With
``--memory``: the context network's peak RSS on 1, 16 and 64 km² scenes (``--memory-sides``), each in a
fresh process (flat in scene size?).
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
import os, sys
sys.path.insert(0, {tests!r})
import numpy as np
from classify_helpers import make_bundle
from geonav.config import CostProfile
from geonav.pipeline.classify import classify_image
arch, prec, img, out = sys.argv[1:5]
if arch == "reference":
    b = make_bundle(0, classes=("building", "other"))
else:
    import torch
    from geonav.ml.bundle import ModelBundle
    from geonav.ml.context import ContextArchitecture, ContextNet
    torch.manual_seed(0)
    b = ModelBundle(net=ContextNet(ContextArchitecture(n_classes=2)).eval(), class_names=("building", "other"),
                    method="B", bands=(1, 2, 3), mean=np.full(3, 110.0), std=np.full(3, 45.0))
classify_image(b, img, os.path.join(out, "p.tif"), mode="dense", device="cpu", precision=prec, quicklook=False,
               cost_path=os.path.join(out, "c.tif"), cost_profile=CostProfile({{"building": 30, "other": -25}}))
"""


def run(args: list[str]) -> tuple[float, float]:
    """(wall s, peak RSS MB) of one fresh process."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-c", CHILD.format(tests=str(ROOT / "tests")), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read()
    if status:
        raise SystemExit(f"child failed: {err.strip().splitlines()[-1] if err.strip() else status}")
    return wall, ru.ru_maxrss / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=2500)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--memory", action="store_true")
    ap.add_argument("--memory-sides", default="1250,5000,10000")
    a = ap.parse_args()
    from bench_classify import write_scene
    from geonav.io.cpuinfo import cpu_flags
    from geonav.ml.context import ContextArchitecture
    from geonav.ml.precision import bf16_support
    tmp = Path(tempfile.mkdtemp(prefix="bench_context-"))
    flags = sorted(cpu_flags() & {"amx_bf16", "avx512_bf16", "avx512f"})
    print(f"CPU flags {', '.join(flags) or '(none of amx_bf16/avx512_bf16/avx512f)'}; context network "
          f"{ContextArchitecture(n_classes=2).flop_per_px / 1e3:.1f} kFLOP/px (halo excluded), reference 266.7")
    scene = tmp / "scene.tif"
    write_scene(str(scene), a.side)
    km2 = (a.side * 0.8) ** 2 / 1e6
    precs = ["fp32"] + (["bf16"] if bf16_support("cpu")[0] else [])
    print(f"{'precision':9s} {'reference s (s/km2)':>22s} {'context s (s/km2)':>22s} {'context/reference':>18s}")
    for prec in precs:
        ref, ctx, ratios = [], [], []
        for i in range(a.repeat + 1):
            r = run(["reference", prec, str(scene), tempfile.mkdtemp(dir=tmp)])[0]
            c = run(["context", prec, str(scene), tempfile.mkdtemp(dir=tmp)])[0]
            if i:
                ref.append(r)
                ctx.append(c)
                ratios.append(c / r)
        mr, mc = statistics.median(ref), statistics.median(ctx)
        print(f"{prec:9s} {mr:10.2f} ({mr / km2:6.2f}) {mc:14.2f} ({mc / km2:6.2f}) {statistics.median(ratios):18.3f}")
    if a.memory:
        for side in (int(v) for v in a.memory_sides.split(",")):
            img = tmp / f"m{side}.tif"
            write_scene(str(img), side)
            wall, peak = run(["context", precs[-1], str(img), tempfile.mkdtemp(dir=tmp)])
            print(f"context {precs[-1]} {side}² ({(side * 0.8) ** 2 / 1e6:.0f} km²): peak RSS {peak:.0f} MB, {wall:.1f} s")
            img.unlink()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
