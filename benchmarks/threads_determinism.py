"""Which of the CNN's layers give other bits with another torch thread count, on this CPU.

Usage: ``.venv/bin/python benchmarks/threads_determinism.py``

Runs each convolution of the reference network's dense and fast passes, at the shapes one compute
tile gives them (fp32 and bf16), once with 1 and once with 2 torch intra-op threads in the calling
thread (what oneDNN sees when the process's thread count is left to it), and prints whether the
outputs are bit for bit the same and the largest difference. Then the same comparison through the
classification engine, whose tiles run on single-threaded kernels
(:func:`geonav.ml.device.tile_pool`) whatever the process's thread count: always identical.

On the 2-core AMD EPYC (AVX-512, AVX512-BF16, no AMX) of 2026-12-19 the fast pass's output layer (a
1 x 1 convolution, 100 -> K maps, batch 1, fp32) differed; everything else was identical. The answer
depends on the CPU (oneDNN's kernels), which is why the engine does not rely on it.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def layers(tile_dense: int = 128, tile_fast: int = 64, k: int = 2):
    """(name, cin, cout, kernel, stride, dilation, side, batch) of every convolution of one tile."""
    td, tf = tile_dense, tile_fast
    fin = 4 * (tf - 1) + 29
    return [
        ("dense conv1 3->6", 3, 6, 5, 1, 1, td + 28, 1),
        ("dense conv2 6->50 (dilation 2)", 6, 50, 5, 1, 2, td + 24, 1),
        ("dense 100-unit layer (16 phases)", 50, 100, 5, 1, 1, td // 4 + 4, 16),
        ("dense output layer 1x1 (16 phases)", 100, k, 1, 1, 1, td // 4, 16),
        ("fast conv1 3->6 (stride 2)", 3, 6, 5, 2, 1, fin, 1),
        ("fast conv2 6->50 (stride 2)", 6, 50, 5, 2, 1, (fin - 5) // 2 + 1, 1),
        ("fast 100-unit layer", 50, 100, 5, 1, 1, tf + 4, 1),
        ("fast output layer 1x1", 100, k, 1, 1, 1, tf, 1),
    ]


def main() -> int:
    from geonav.io.cpuinfo import cpu_flags
    flags = sorted(cpu_flags() & {"amx_bf16", "avx512_bf16", "avx512f", "avx2"})
    print(f"CPU flags: {', '.join(flags) or 'none of amx_bf16/avx512_bf16/avx512f/avx2'}; torch {torch.__version__}")
    torch.manual_seed(0)
    cl = torch.channels_last
    print(f"{'layer':38s} {'dtype':9s} {'1 vs 2 threads':16s} max |diff|")
    for name, cin, cout, kk, stride, dil, side, nb in layers():
        for dt in (torch.float32, torch.bfloat16):
            x = torch.randn(nb, cin, side, side).to(dt).contiguous(memory_format=cl)
            w = (torch.randn(cout, cin, kk, kk) / (cin * kk * kk) ** 0.5).to(dt).contiguous(memory_format=cl)
            b = torch.randn(cout).to(dt)
            out = {}
            with torch.inference_mode():
                for th in (1, 2):
                    torch.set_num_threads(th)
                    out[th] = F.conv2d(x, w, b, stride=stride, dilation=dil).float()
            same = torch.equal(out[1], out[2])
            diff = (out[1] - out[2]).abs().max().item()
            print(f"{name:38s} {str(dt).split('.')[-1]:9s} {'identical' if same else 'DIFFERENT':16s} {diff:.3g}")
    torch.set_num_threads(2)

    from classify_helpers import make_bundle, smooth_image
    from geonav import classify_array
    from geonav.ml.device import set_cpu_threads
    image = smooth_image(640, 640, seed=1)
    for mode in ("dense", "fast"):
        res = []
        for th in (1, 2):
            set_cpu_threads(th)
            res.append(classify_array(make_bundle(0), image, mode=mode, device="cpu").values)
        print(f"engine, {mode}, fp32, process threads 1 vs 2: "
              f"{'identical' if res[0].tobytes() == res[1].tobytes() else 'DIFFERENT'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
