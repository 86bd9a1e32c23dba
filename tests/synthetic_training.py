"""Small synthetic training sets built in code: coloured squares on noise (helpers for the training tests).

Method A (presence): classes ``red`` and ``blue``, each present in a patch with probability 1/2 as an
axis-aligned square (red somewhere in the left half, blue in the right half, so they never overlap). Method B (centre pixel, exclusive): classes ``red``,
``blue``, ``ground``: the patch centre lies on a red square, a blue square or on plain noise.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from geonav.io.datasetfile import FORMAT, VERSION, TrainingSet, write_dataset

COLOURS = {"red": (200, 40, 40), "blue": (40, 60, 200)}


def make_patches(n: int, method: str, rng: np.random.Generator, *, patch_px: int = 29, side_px: int = 9,
                 noise: float = 30.0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Return ``patches (n, 3, P, P) uint8``, ``targets (n, K) float32 +-1`` and the class names."""
    p = patch_px
    img = rng.normal(128.0, noise, size=(n, 3, p, p))
    if method == "A":
        names = ["red", "blue"]
        present = rng.random((n, 2)) < 0.5
        for k, name in enumerate(names):
            col = np.array(COLOURS[name], dtype=np.float64)[:, None, None]
            lo = 0 if k == 0 else (p + 1) // 2          # red in the left half, blue in the right: no overlap
            hi = p // 2 - side_px + 1 if k == 0 else p - side_px + 1
            for i in np.flatnonzero(present[:, k]):
                r, c = rng.integers(0, p - side_px + 1), rng.integers(lo, hi)
                img[i, :, r:r + side_px, c:c + side_px] = col + rng.normal(0, noise / 2, (3, side_px, side_px))
        targets = np.where(present, 1.0, -1.0)
    else:
        names = ["red", "blue", "ground"]
        cls = rng.integers(0, 3, size=n)
        centre = p // 2
        for k, name in enumerate(names[:2]):
            col = np.array(COLOURS[name], dtype=np.float64)[:, None, None]
            for i in np.flatnonzero(cls == k):
                r, c = centre - rng.integers(0, side_px, size=2)
                img[i, :, r:r + side_px, c:c + side_px] = col + rng.normal(0, noise / 2, (3, side_px, side_px))
        targets = -np.ones((n, 3))
        targets[np.arange(n), cls] = 1.0
    return np.clip(img, 0, 255).astype(np.uint8), targets.astype(np.float32), names


def make_dataset(n: int, method: str, seed: int = 0, *, split_share=(0.6, 0.2, 0.2), **kw) -> TrainingSet:
    """A :class:`TrainingSet` (issue 3's file layout) of ``n`` synthetic patterns."""
    rng = np.random.default_rng(seed)
    patches, targets, names = make_patches(n, method, rng, **kw)
    split = rng.choice(3, size=n, p=list(split_share)).astype(np.int8)
    tr = patches[split == 0].astype(np.float64)
    meta = {"format": FORMAT, "version": VERSION, "method": method, "class_names": names,
            "patch_px": int(patches.shape[-1]), "bands": [1, 2, 3], "band_names": ["red", "green", "blue"],
            "mean": tr.mean(axis=(0, 2, 3)).tolist(), "std": tr.std(axis=(0, 2, 3)).tolist(),
            "images": [{"image": "synthetic", "labels": None}], "seed": seed}
    zeros = np.zeros(n, dtype=np.int32)
    return TrainingSet(patches=patches, targets=targets, rows=zeros, cols=zeros, x=zeros.astype(np.float64),
                       y=zeros.astype(np.float64), image_id=zeros, split=split, meta=meta)


def write_synthetic(path: Path, n: int, method: str, seed: int = 0, **kw) -> Path:
    """Write a synthetic training set with issue 3's writer; returns ``path``."""
    write_dataset(path, make_dataset(n, method, seed, **kw))
    return path
