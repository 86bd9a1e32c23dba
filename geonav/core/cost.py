"""Navigation cost per metre from class probabilities (pure numpy).

The thesis's cost model: for class probabilities ``B_k(o_k)`` and per-class weights ``w_k`` from the
mission profile,

    cost = max(sum_k B_k(o_k) * w_k + c_unknown, c_min)        [cost per metre]

so ground the classifier knows nothing about costs ``c_unknown``, classes with negative weights make
ground cheaper (roads, tracks), positive weights dearer (buildings, water), and ``c_min > 0`` keeps
every step positive for A*. A pixel with any NaN probability (nodata) has NaN cost.

Also the uint8 quantisation of probabilities used by ``dtype uint8`` probability rasters, so that
cost recomputed from a stored file equals the cost computed while classifying.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from geonav.config import CostProfile, MissionProfile
from geonav.errors import InputError

__all__ = ["Probabilities", "cost_from_probabilities", "cost_from_probability", "quantize_probability",
           "dequantize_probability", "UINT8_NODATA", "UINT8_SCALE"]

#: nodata value of uint8 probability rasters; valid values are 0..254.
UINT8_NODATA = 255
#: probability of one uint8 step (0 -> 0.0, 254 -> 1.0).
UINT8_SCALE = 1.0 / 254.0


@dataclass(frozen=True, eq=False)
class Probabilities:
    """Calibrated class probabilities of an image, with the class names of their first axis.

    Attributes
    ----------
    values : ndarray, float32, shape (K, H, W)
        Probabilities in [0, 1]; NaN where the network's window touches invalid input (nodata).
    class_names : tuple of str
        Class of each band, in order.

    ``np.asarray(probs)`` gives ``values``.

    Examples
    --------
    >>> p = Probabilities(np.full((2, 1, 3), 0.5, np.float32), ("building", "other"))
    >>> p.shape, p["other"].tolist()
    ((2, 1, 3), [[0.5, 0.5, 0.5]])
    """

    values: np.ndarray
    class_names: tuple[str, ...]

    def __post_init__(self) -> None:
        v = np.asarray(self.values)
        if v.ndim != 3 or v.shape[0] != len(self.class_names):
            raise InputError(f"probabilities of shape {v.shape} do not match {len(self.class_names)} class "
                             f"name(s) {list(self.class_names)}; give (K, H, W) values and K names")
        object.__setattr__(self, "class_names", tuple(str(c) for c in self.class_names))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)  # type: ignore[return-value]

    def __getitem__(self, name: str) -> np.ndarray:
        """The ``(H, W)`` probability band of one class."""
        try:
            return self.values[self.class_names.index(name)]
        except ValueError:
            raise InputError(f"no class {name!r}; the classes are {list(self.class_names)}") from None

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.values, dtype=dtype)


def cost_from_probabilities(probs: Probabilities | np.ndarray, profile: CostProfile | MissionProfile, *,
                            class_names: Sequence[str] | None = None) -> np.ndarray:
    """Cost per metre ``max(sum_k p_k w_k + c_unknown, c_min)`` with a mission profile's class weights.

    Parameters
    ----------
    probs : Probabilities or ndarray, shape (K, H, W)
        Class probabilities (NaN = nodata), e.g. from :func:`geonav.classify_array`.
    profile : CostProfile or MissionProfile
        Weight per class name, ``c_unknown``, ``c_min`` (see :func:`geonav.load_profile`).
    class_names : sequence of str, optional
        The classes of a plain array's first axis (a :class:`Probabilities` carries its own).

    Returns
    -------
    ndarray, float32, shape (H, W)
        Cost per metre; NaN where any probability is NaN. The same bytes as the cost GeoTIFF that
        ``classify`` and ``costmap`` write for these probabilities.

    Raises
    ------
    ConfigError
        The profile lacks a weight for a class, or weighs a class the probabilities do not have.
    InputError
        A plain array without ``class_names``, or mismatched shapes.

    Examples
    --------
    >>> from geonav.config import CostProfile
    >>> prof = CostProfile({"building": 30.0, "other": -25.0}, c_unknown=30.0, c_min=1.0)
    >>> p = Probabilities(np.array([[[1.0, 0.0, np.nan]], [[0.0, 1.0, np.nan]]], np.float32), ("building", "other"))
    >>> cost_from_probabilities(p, prof).tolist()
    [[60.0, 5.0, nan]]
    """
    cost_profile = profile.cost if isinstance(profile, MissionProfile) else profile
    if isinstance(probs, Probabilities):
        names, values = probs.class_names, probs.values
    else:
        if class_names is None:
            raise InputError("`class_names` is needed for a plain probability array (or pass the Probabilities "
                             "that classify_array returns)", param="class_names")
        names, values = tuple(class_names), np.asarray(probs)
    weights = cost_profile.weights_for(names, source=f"the probabilities ({', '.join(names)})")
    return cost_from_probability(values, weights, cost_profile.c_unknown, cost_profile.c_min)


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
