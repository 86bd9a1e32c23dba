"""Navigation cost per metre from class probabilities (pure numpy).

The thesis's cost model: for class probabilities ``B_k(o_k)`` and per-class weights ``w_k`` from the
mission profile,

    cost = max(sum_k B_k(o_k) * w_k + c_unknown, c_min)        [cost per metre]

so ground the classifier knows nothing about costs ``c_unknown``, classes with negative weights make
ground cheaper (roads, tracks), positive weights dearer (buildings, water), and ``c_min > 0`` keeps
every step positive for A*. A pixel with any NaN probability (nodata) has NaN cost.

**Risk-averse cost** (the profile's ``risk = λ >= 0``): read the class of a pixel as a random variable
with the calibrated probabilities, so its cost ``c`` is random too, and price the pixel at its mean
plus λ standard deviations::

    cost = max(E[c] + λ·σ[c] + c_unknown, c_min)

* Method B (exclusive classes, probabilities sum to 1): the pixel is class ``k`` with probability
  ``p_k`` and costs ``w_k`` then, so ``E[c] = Σ p_k w_k`` and ``σ²[c] = Σ p_k (w_k − E[c])²``.
* Method A (non-exclusive presence): each class ``k`` is present with probability ``p_k``,
  independently, and adds ``w_k`` when present, so ``E[c] = Σ p_k w_k`` (the same expectation) and
  ``σ²[c] = Σ w_k² p_k (1 − p_k)`` (a sum of independent Bernoulli variances).

A sure pixel (every ``p_k`` 0 or 1) has ``σ = 0``; a 50/50 building/lawn pixel of the demo profile
(weights 30, −25) has ``σ = 27.5``. ``λ = 0`` computes nothing more: the bytes of the expected cost.

**Hazards** (the profile's ``[cost.hazards]``, class -> limit in (0, 1]): a pixel whose probability of a
hazard class is at or above that class's limit costs ``+inf`` (impassable, as a pixel touching an
exclusion zone is for the router); below every limit it costs as above. NaN stays NaN (nodata).

Also the uint8 quantisation of probabilities used by ``dtype uint8`` probability rasters, so that
cost recomputed from a stored file equals the cost computed while classifying.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from geonav.config import CostProfile, MissionProfile, check_risk
from geonav.errors import InputError

__all__ = ["Probabilities", "Pricing", "cost_from_probabilities", "cost_from_probability", "cost_sd",
           "quantize_probability", "dequantize_probability", "UINT8_NODATA", "UINT8_SCALE", "METHODS"]

#: Training-set methods: A (non-exclusive presence), B (exclusive classes).
METHODS = ("A", "B")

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
    method : {"A", "B"} or None
        The model's method (B: exclusive classes), which the risk-averse cost needs; None: unknown.

    ``np.asarray(probs)`` gives ``values``.

    Examples
    --------
    >>> p = Probabilities(np.full((2, 1, 3), 0.5, np.float32), ("building", "other"))
    >>> p.shape, p["other"].tolist()
    ((2, 1, 3), [[0.5, 0.5, 0.5]])
    """

    values: np.ndarray
    class_names: tuple[str, ...]
    method: str | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.values)
        if v.ndim != 3 or v.shape[0] != len(self.class_names):
            raise InputError(f"probabilities of shape {v.shape} do not match {len(self.class_names)} class "
                             f"name(s) {list(self.class_names)}; give (K, H, W) values and K names")
        object.__setattr__(self, "class_names", tuple(str(c) for c in self.class_names))
        object.__setattr__(self, "method", _check_method(self.method, allow_none=True))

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
                            class_names: Sequence[str] | None = None, risk: float | None = None,
                            method: str | None = None) -> np.ndarray:
    """Cost per metre ``max(E[c] + λ·σ[c] + c_unknown, c_min)`` with a mission profile (see the module docstring).

    Parameters
    ----------
    probs : Probabilities or ndarray, shape (K, H, W)
        Class probabilities (NaN = nodata), e.g. from :func:`geonav.classify_array`.
    profile : CostProfile or MissionProfile
        Weight per class name, ``c_unknown``, ``c_min``, ``risk`` and ``hazards`` (see
        :func:`geonav.load_profile`).
    class_names : sequence of str, optional
        The classes of a plain array's first axis (a :class:`Probabilities` carries its own).
    risk : float, optional
        λ >= 0, instead of the profile's ``risk``; 0 is the expected cost, byte for byte.
    method : {"A", "B"}, optional
        Needed when λ > 0 and ``probs`` does not carry it: B for exclusive classes (σ² = Σ p_k (w_k − E)²),
        A for independent presence (σ² = Σ w_k² p_k (1 − p_k)).

    Returns
    -------
    ndarray, float32, shape (H, W)
        Cost per metre; NaN where any probability is NaN; ``inf`` where a hazard class's probability
        reaches its limit. The same bytes as the cost GeoTIFF that ``classify`` and ``costmap`` write
        for these probabilities.

    Raises
    ------
    ConfigError
        The profile lacks a weight for a class, weighs a class or names a hazard the probabilities
        do not have, or λ < 0.
    InputError
        A plain array without ``class_names``, mismatched shapes, λ > 0 without a ``method``.

    Examples
    --------
    >>> from geonav.config import CostProfile
    >>> prof = CostProfile({"building": 30.0, "other": -25.0}, c_unknown=30.0, c_min=1.0)
    >>> p = Probabilities(np.array([[[1.0, 0.0, 0.5, np.nan]], [[0.0, 1.0, 0.5, np.nan]]], np.float32),
    ...                   ("building", "other"), method="B")
    >>> cost_from_probabilities(p, prof).tolist()                   # expected cost: 60, 5, 32.5
    [[60.0, 5.0, 32.5, nan]]
    >>> cost_from_probabilities(p, prof, risk=1.0).tolist()         # + one standard deviation (27.5 at 50/50)
    [[60.0, 5.0, 60.0, nan]]
    >>> hazard = CostProfile({"building": 30.0, "other": -25.0}, hazards={"building": 0.5})
    >>> cost_from_probabilities(p, hazard).tolist()                 # building p >= 0.5: impassable
    [[inf, 5.0, inf, nan]]
    """
    cost_profile = profile.cost if isinstance(profile, MissionProfile) else profile
    if isinstance(probs, Probabilities):
        names, values = probs.class_names, probs.values
        method = method if method is not None else probs.method
    else:
        if class_names is None:
            raise InputError("`class_names` is needed for a plain probability array (or pass the Probabilities "
                             "that classify_array returns)", param="class_names")
        names, values = tuple(class_names), np.asarray(probs)
    pricing = Pricing.of(cost_profile, names, method=method, risk=risk,
                         source=f"the probabilities ({', '.join(names)})")
    return pricing.cost(values)


@dataclass(frozen=True, eq=False)
class Pricing:
    """How class probabilities become cost per metre, in one model's class order (see the module docstring).

    Built from a profile with :meth:`of`; :meth:`cost` prices a ``(K, H, W)`` block.

    Attributes
    ----------
    class_names : tuple of str
    weights : ndarray, float32, shape (K,)
    c_unknown, c_min : float
    risk : float
        λ >= 0.
    method : {"A", "B"} or None
        Needed (for σ) when ``risk > 0``.
    hazard_limits : ndarray, float64, shape (K,)
        Probability limit per class; ``inf`` for classes that are not hazards.

    Examples
    --------
    >>> from geonav.config import CostProfile
    >>> pr = Pricing.of(CostProfile({"building": 30.0, "other": -25.0}, risk=0.5, hazards={"building": 0.35}),
    ...                 ("building", "other"), method="B")
    >>> pr.hazards, pr.risk
    ({'building': 0.35}, 0.5)
    >>> pr.cost(np.array([[[0.1, 0.4]], [[0.9, 0.6]]], np.float32)).tolist()   # 10.5 + 0.5 * 16.5; p >= 0.35
    [[18.75, inf]]
    """

    class_names: tuple[str, ...]
    weights: np.ndarray
    c_unknown: float
    c_min: float
    risk: float = 0.0
    method: str | None = None
    hazard_limits: np.ndarray | None = None

    def __post_init__(self) -> None:
        K = len(self.class_names)
        w = np.asarray(self.weights, dtype=np.float32)
        if w.shape != (K,):
            raise InputError(f"{w.shape[0] if w.ndim else 0} weights for {K} classes {list(self.class_names)}")
        lim = (np.full(K, np.inf) if self.hazard_limits is None
               else np.asarray(self.hazard_limits, dtype=np.float64))
        if lim.shape != (K,) or np.any(~(lim > 0)) or np.any(np.isfinite(lim) & (lim > 1)):
            raise InputError(f"hazard limits {lim.tolist()} must be K = {K} probabilities in (0, 1] (inf: no hazard)")
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "hazard_limits", lim)
        object.__setattr__(self, "class_names", tuple(self.class_names))
        object.__setattr__(self, "risk", check_risk(self.risk, error=InputError))
        object.__setattr__(self, "method", _check_method(self.method, allow_none=True))
        if self.risk > 0 and self.method is None:
            raise InputError(f"a risk-averse cost (`risk` {self.risk:g}) needs the model's method: B for exclusive "
                             "classes, A for independent presence", param="method")

    @classmethod
    def of(cls, profile: CostProfile | MissionProfile, class_names: Sequence[str], *, method: str | None = None,
           risk: float | None = None, source: str = "the model") -> "Pricing":
        """The pricing a profile gives ``class_names`` (``risk``: λ instead of the profile's).

        Raises
        ------
        ConfigError
            Weights missing or unknown, a hazard class ``class_names`` lacks, λ < 0.
        """
        prof = profile.cost if isinstance(profile, MissionProfile) else profile
        prof = prof.with_risk(risk)
        names = tuple(class_names)
        return cls(names, prof.weights_for(names, source=source), float(prof.c_unknown), float(prof.c_min),
                   prof.risk, method if prof.risk > 0 else _check_method(method, allow_none=True),
                   prof.hazard_limits_for(names, source=source))

    @property
    def hazards(self) -> dict[str, float]:
        """Hazard class -> probability limit."""
        return {n: float(v) for n, v in zip(self.class_names, self.hazard_limits) if math.isfinite(v)}

    @property
    def exact_expectation(self) -> bool:
        """λ = 0 and no hazards: the cost is today's ``max(Σ p_k w_k + c_unknown, c_min)``."""
        return self.risk == 0 and not self.hazards

    def cost(self, probs: np.ndarray) -> np.ndarray:
        """Cost per metre of probabilities ``(K, H, W)``: float32 ``(H, W)``, NaN nodata, ``inf`` hazards."""
        return cost_from_probability(probs, self.weights, self.c_unknown, self.c_min, risk=self.risk,
                                     method=self.method, hazard_limits=self.hazard_limits)


def cost_from_probability(probs: np.ndarray, weights: np.ndarray, c_unknown: float, c_min: float, *,
                          risk: float = 0.0, method: str | None = None,
                          hazard_limits: np.ndarray | None = None) -> np.ndarray:
    """Cost per metre ``max(Σ p_k w_k + λ·σ + c_unknown, c_min)``, ``inf`` at hazards (module docstring).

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
    risk : float
        λ >= 0 (0: nothing but the expected cost is computed).
    method : {"A", "B"}, optional
        σ of Method A (independent presence) or B (exclusive classes); needed when ``risk > 0``.
    hazard_limits : ndarray, shape (K,), optional
        Probability at or above which a class makes the pixel impassable (``inf``: never).

    Returns
    -------
    ndarray, float32, shape (H, W)
        Cost per metre; NaN wherever any class probability is NaN; ``inf`` at hazards.

    Raises
    ------
    InputError
        Mismatched shapes, a non-positive or non-finite ``c_min``, λ < 0, λ > 0 without ``method``.
    """
    probs = np.asarray(probs)
    weights = np.asarray(weights, dtype=np.float32)
    if probs.ndim != 3 or weights.shape != (probs.shape[0],):
        raise InputError(f"cost needs probabilities (K, H, W) and K weights, got {probs.shape} and {weights.shape}")
    if not (math.isfinite(c_min) and c_min > 0) or not math.isfinite(c_unknown):
        raise InputError(f"c_min = {c_min!r} must be finite and > 0 and c_unknown = {c_unknown!r} finite")
    risk = check_risk(risk, error=InputError)
    # a fixed summation order in float32: the same bytes whether computed while classifying or later
    acc = np.full(probs.shape[1:], np.float32(c_unknown), dtype=np.float32)
    for k in range(probs.shape[0]):
        acc += probs[k].astype(np.float32, copy=False) * weights[k]
    if risk > 0:
        acc += np.float32(risk) * cost_sd(probs, weights, method=method)
    out = np.maximum(acc, np.float32(c_min), out=acc, where=~np.isnan(acc))
    if hazard_limits is not None:
        lim = np.asarray(hazard_limits, dtype=np.float64)
        if lim.shape != weights.shape:
            raise InputError(f"{lim.size} hazard limits for {weights.size} classes")
        for k in np.flatnonzero(np.isfinite(lim)):
            # compared in float32 (the stored probabilities' precision); NaN compares False: nodata stays NaN
            out[probs[k].astype(np.float32, copy=False) >= np.float32(lim[k])] = np.inf
    return out


def cost_sd(probs: np.ndarray, weights: np.ndarray, *, method: str | None) -> np.ndarray:
    """Standard deviation σ[c] of a pixel's cost per metre, float32 ``(H, W)`` (module docstring).

    Method B: ``σ² = Σ p_k (w_k − E)²`` with ``E = Σ p_k w_k``; Method A: ``σ² = Σ w_k² p_k (1 − p_k)``.
    NaN where any probability is NaN.

    Examples
    --------
    >>> p = np.array([[[0.5, 1.0]], [[0.5, 0.0]]], np.float32)
    >>> cost_sd(p, np.array([30.0, -25.0]), method="B").tolist()      # 50/50: half the weights' gap
    [[27.5, 0.0]]
    >>> [round(float(v), 2) for v in cost_sd(p, np.array([30.0, -25.0]), method="A")[0]]  # sqrt(30² + 25²) / 2
    [19.53, 0.0]
    """
    method = _check_method(method, allow_none=False)
    probs = np.asarray(probs)
    w = np.asarray(weights, dtype=np.float32)
    var = np.zeros(probs.shape[1:], dtype=np.float32)
    if method == "B":
        mean = np.zeros(probs.shape[1:], dtype=np.float32)
        for k in range(probs.shape[0]):
            mean += probs[k].astype(np.float32, copy=False) * w[k]
        for k in range(probs.shape[0]):
            d = w[k] - mean
            var += probs[k].astype(np.float32, copy=False) * (d * d)
    else:
        for k in range(probs.shape[0]):
            p = probs[k].astype(np.float32, copy=False)
            var += (w[k] * w[k]) * (p * (np.float32(1) - p))
    np.maximum(var, np.float32(0), out=var, where=~np.isnan(var))  # a probability a hair outside [0, 1]
    return np.sqrt(var, out=var)


def _check_method(method, *, allow_none: bool) -> str | None:
    if method is None and allow_none:
        return None
    m = str(method).upper() if method is not None else None
    if m not in METHODS:
        raise InputError(f"`method` {method!r} is not A or B (B: exclusive classes, A: independent presence)",
                         param="method")
    return m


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
