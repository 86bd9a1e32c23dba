"""Navigation cost per metre from class probabilities (pure numpy).

The thesis's cost model: for class probabilities ``B_k(o_k)`` and per-class weights ``w_k`` from the
mission profile,

    cost = max(sum_k B_k(o_k) * w_k + c_unknown, c_min)        [cost per metre]

so ground the classifier knows nothing about costs ``c_unknown``, classes with negative weights make
ground cheaper (roads, tracks), positive weights dearer (buildings, water), and ``c_min > 0`` keeps
every step positive for A*. A pixel with any NaN probability (nodata) has NaN cost.

Also the uint8 quantisation of probabilities used by ``--dtype uint8`` probability rasters, so that
cost recomputed from a stored file equals the cost computed while classifying.
"""
from __future__ import annotations

import math

import numpy as np

from geonav.errors import InputError

__all__ = ["cost_from_probability", "quantize_probability", "dequantize_probability", "UINT8_NODATA",
           "UINT8_SCALE"]

#: nodata value of uint8 probability rasters; valid values are 0..254.
UINT8_NODATA = 255
#: probability of one uint8 step (0 -> 0.0, 254 -> 1.0).
UINT8_SCALE = 1.0 / 254.0


def cost_from_probability(probs: np.ndarray, weights: np.ndarray, c_unknown: float, c_min: float) -> np.ndarray:
    """Cost per metre ``max(sum_k p_k w_k + c_unknown, c_min)``.

    Parameters
    ----------
    probs : ndarray, shape (K, H, W)
        Class probabilities in [0, 1]; NaN marks nodata.
    weights : ndarray, shape (K,)
        Weight per class, in the order of ``probs``' first axis (cost per metre).
    c_unknown : float
        Cost of ground no class claims (cost per metre).
    c_min : float
        Cost floor, > 0.

    Returns
    -------
    ndarray, float32, shape (H, W)
        Cost per metre; NaN wherever any class probability is NaN.

    Raises
    ------
    InputError
        Mismatched shapes or a non-positive or non-finite ``c_min``.
    """
    probs = np.asarray(probs)
    weights = np.asarray(weights, dtype=np.float32)
    if probs.ndim != 3 or weights.shape != (probs.shape[0],):
        raise InputError(f"cost needs probabilities (K, H, W) and K weights, got {probs.shape} and {weights.shape}")
    if not (math.isfinite(c_min) and c_min > 0) or not math.isfinite(c_unknown):
        raise InputError(f"c_min = {c_min!r} must be finite and > 0 and c_unknown = {c_unknown!r} finite")
    # a fixed summation order in float32: the same bytes whether computed while classifying or later
    acc = np.full(probs.shape[1:], np.float32(c_unknown), dtype=np.float32)
    for k in range(probs.shape[0]):
        acc += probs[k].astype(np.float32, copy=False) * weights[k]
    return np.maximum(acc, np.float32(c_min), out=acc, where=~np.isnan(acc))


def quantize_probability(probs: np.ndarray) -> np.ndarray:
    """Probabilities ``(K, H, W)`` in [0, 1] (NaN = nodata) -> uint8 0..254, nodata 255."""
    probs = np.asarray(probs, dtype=np.float32)
    nan = np.isnan(probs)
    q = np.rint(np.clip(np.where(nan, 0, probs), 0, 1) * 254.0).astype(np.uint8)
    q[nan] = UINT8_NODATA
    return q


def dequantize_probability(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantize_probability`: uint8 -> float32 probabilities, 255 -> NaN."""
    q = np.asarray(q)
    out = q.astype(np.float32) * np.float32(UINT8_SCALE)
    out[q == UINT8_NODATA] = np.nan
    return out
