"""Benchmark: candidate patches per second for the Method A / B rules, against plain baselines.

Run: ``.venv/bin/python benchmarks/bench_sampling.py`` (about half a minute). Prints a table.

A 4-class synthetic mask (blobs of various sizes, some overlap, 1 % nodata, a halves split) is
ruled by :func:`geonav.core.sampling.candidates_method_a` / ``_b`` (box sums), and the
same counts are taken by two baselines in the same run: a Python loop over patches (one numpy sum
per patch and class) and a vectorised sliding-window sum (``sliding_window_view(...).sum``, O(P^2)
per candidate). Patch cutting (:func:`geonav.core.patches.cut_patches`) is timed against a loop of
slices.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from geonav.core.patches import cut_patches  # noqa: E402
from geonav.core.sampling import candidates_method_a, candidates_method_b  # noqa: E402
from geonav.core.splits import SplitSpec, split_regions, window_sums, window_sums_numpy  # noqa: E402

P = 29
MIN_PIXELS = 100


def synthetic_masks(h: int, w: int, k: int = 4, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    masks = np.zeros((k, h, w), dtype=bool)
    for j in range(k):
        n = 40 * (j + 1)
        rs, cs = rng.integers(0, h, n), rng.integers(0, w, n)
        hs, ws = rng.integers(5, 120 // (j + 1) + 6, n), rng.integers(5, 120 // (j + 1) + 6, n)
        for r, c, a, b in zip(rs, cs, hs, ws):  # a few hundred rectangles: set-up only, not timed
            masks[j, r:r + a, c:c + b] = True
    valid = rng.random((h, w)) > 0.0001
    return masks, valid


def best_of(fn, repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def loop_baseline(masks: np.ndarray, n: int) -> float:
    """Seconds per candidate for a Python loop: one window sum per class per patch."""
    k, h, w = masks.shape
    rows = np.arange(n) % (h - P + 1)
    cols = (np.arange(n) * 7) % (w - P + 1)
    m8 = masks.astype(np.uint8)
    t0 = time.perf_counter()
    out = np.empty((n, k), dtype=np.int64)
    for i in range(n):
        out[i] = m8[:, rows[i]:rows[i] + P, cols[i]:cols[i] + P].sum(axis=(1, 2))
    return (time.perf_counter() - t0) / n


def window_view_baseline(masks: np.ndarray) -> float:
    """Seconds per candidate for vectorised sliding-window sums (no summed-area table)."""
    m8 = masks.astype(np.uint8)
    t0 = time.perf_counter()
    for j in range(masks.shape[0]):
        np.lib.stride_tricks.sliding_window_view(m8[j], (P, P)).sum(axis=(2, 3), dtype=np.int32)
    n = (masks.shape[1] - P + 1) * (masks.shape[2] - P + 1)
    return (time.perf_counter() - t0) / n


def main() -> None:
    h, w = 2000, 2000
    masks, valid = synthetic_masks(h, w)
    region = split_regions((h, w), SplitSpec("halves"), rng=np.random.default_rng(0))
    n_cand = (h - P + 1) * (w - P + 1)

    window_sums(masks[0, :100, :100], P)  # compile (cached on disk after the first run)
    t_ws = best_of(lambda: [window_sums(m, P) for m in masks])
    t_sat = best_of(lambda: [window_sums_numpy(m, P) for m in masks])
    t_a = best_of(lambda: candidates_method_a(masks, valid, region, patch_px=P, min_pixels=MIN_PIXELS))
    t_b = best_of(lambda: candidates_method_b(masks, valid, region, patch_px=P))
    small = masks[:, :400, :400]
    t_view = window_view_baseline(small)
    t_loop = loop_baseline(masks, 20000)
    a = candidates_method_a(masks, valid, region, patch_px=P, min_pixels=MIN_PIXELS)

    image = np.random.default_rng(1).integers(0, 256, size=(3, h, w), dtype=np.uint8)
    pick = np.random.default_rng(2).choice(a.n_eligible, size=30000, replace=False)
    rows, cols = a.rows[pick], a.cols[pick]
    t_cut = best_of(lambda: cut_patches(image, rows, cols, P))

    def cut_loop():
        out = np.empty((len(rows), 3, P, P), np.uint8)
        for i, (r, c) in enumerate(zip(rows, cols)):
            out[i] = image[:, r - P // 2:r + P // 2 + 1, c - P // 2:c + P // 2 + 1]
    t_cut_loop = best_of(cut_loop, repeat=1)

    print(f"4-class mask {h}x{w}, P={P}, {n_cand:,} candidate patches; numpy {np.__version__}; "
          f"{os.cpu_count()} CPU(s)")
    print(f"eligible after Method A rules: {a.n_eligible:,}; discarded {a.discarded}")
    rows_out = [
        ("Method A rules (all of them, 4 classes)", n_cand / t_a, 1.0),
        ("Method B rules (all of them, 4 classes)", n_cand / t_b, t_a / t_b),
        ("  4-class window counts only: numba running box sum", n_cand / t_ws, t_a / t_ws),
        ("  4-class window counts only: numpy summed-area table", n_cand / t_sat, t_a / t_sat),
        ("baseline: sliding-window sums (vectorised, 400x400)", 1 / t_view, t_a / n_cand / t_view),
        ("baseline: Python loop, numpy sum per patch", 1 / t_loop, t_a / n_cand / t_loop),
    ]
    print(f"{'what':54s} {'candidates/s':>14s} {'vs Method A':>12s}")
    print("-" * 82)
    for name, rate, ratio in rows_out:
        print(f"{name:54s} {rate:14,.0f} {ratio:12.3g}")
    print()
    print(f"{'patch cutting, 30 000 patches 3x29x29':54s} {'patches/s':>14s} {'ratio':>12s}")
    print("-" * 82)
    print(f"{'cut_patches (strided view + one gather)':54s} {len(rows) / t_cut:14,.0f} {1.0:12.3g}")
    print(f"{'baseline: Python loop of slices':54s} {len(rows) / t_cut_loop:14,.0f} {t_cut / t_cut_loop:12.3g}")


if __name__ == "__main__":
    main()
