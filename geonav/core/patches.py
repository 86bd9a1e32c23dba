"""What the patches hold: cutting ``P x P`` pixel patches at given centres, and their statistics.

:mod:`geonav.core.sampling` decides *where*; this module delivers *what*. Both functions are
vectorised (a strided view of the image and one fancy-index gather), never a loop over patches.
"""
from __future__ import annotations

import numpy as np

from geonav.errors import InputError

__all__ = ["cut_patches", "band_stats"]


def cut_patches(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, patch_px: int) -> np.ndarray:
    """Cut square patches centred on given pixels.

    Parameters
    ----------
    image : ndarray, shape (C, H, W)
        Pixels, band-first.
    rows, cols : array-like of int, shape (N,)
        Centre pixel of each patch.
    patch_px : int
        Patch edge ``P`` (odd): patch ``n`` covers rows ``rows[n] - P//2 .. rows[n] + P//2``.

    Returns
    -------
    ndarray, shape (N, C, P, P), the image's dtype
        A new contiguous array (not a view of ``image``).

    Raises
    ------
    InputError
        ``P`` even, ``image`` not 3-D, or a patch reaching outside the image.
    """
    if image.ndim != 3:
        raise InputError(f"image must be (C, H, W), got shape {image.shape}")
    p = int(patch_px)
    if p % 2 == 0 or p < 1:
        raise InputError(f"patch edge {patch_px} must be an odd number of pixels")
    half = p // 2
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    cols = np.asarray(cols, dtype=np.int64).reshape(-1)
    if rows.shape != cols.shape:
        raise InputError(f"rows ({rows.size}) and cols ({cols.size}) differ in length")
    c, h, w = image.shape
    if rows.size == 0:
        return np.empty((0, c, p, p), dtype=image.dtype)
    if rows.min() < half or cols.min() < half or rows.max() >= h - half or cols.max() >= w - half:
        raise InputError(f"a patch centre lies closer than {half} px to the edge of the {w}x{h} image")
    view = np.lib.stride_tricks.sliding_window_view(image, (p, p), axis=(1, 2))  # (C, H-P+1, W-P+1, P, P)
    out = view[:, rows - half, cols - half]  # (C, N, P, P), a copy
    return np.ascontiguousarray(out.transpose(1, 0, 2, 3))


def band_stats(patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and standard deviation over all pixels of all patches.

    Parameters
    ----------
    patches : ndarray, shape (N, C, P, P)

    Returns
    -------
    mean, std : ndarray of float64, shape (C,)
        In raw pixel units. ``std`` is floored at 1e-6 so it can divide. Zeros and ones when
        ``N == 0``.
    """
    n, c = patches.shape[:2]
    if n == 0:
        return np.zeros(c), np.ones(c)
    total = np.zeros(c)
    total_sq = np.zeros(c)
    step = max(1, 2_000_000 // max(1, patches[0].size))  # bounded float64 temporaries
    for i in range(0, n, step):
        chunk = patches[i:i + step].astype(np.float64)
        total += chunk.sum(axis=(0, 2, 3))
        total_sq += np.square(chunk).sum(axis=(0, 2, 3))
    count = n * patches.shape[2] * patches.shape[3]
    mean = total / count
    var = np.maximum(total_sq / count - mean * mean, 0.0)
    return mean, np.maximum(np.sqrt(var), 1e-6)
