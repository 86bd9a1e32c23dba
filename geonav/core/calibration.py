"""Bayesian calibration of raw network outputs into probabilities (pure numpy).

For every output k the calibration split gives two samples of raw outputs: those of patterns where
class k is present (target +1) and those where it is absent (target -1). Their densities
p(x | present) and p(x | absent) are estimated by a finely binned histogram smoothed with a Gaussian
kernel (a KDE on a grid, reflected at the ends of the output range), the priors are the split's class
frequencies, and Bayes' theorem gives

    B_k(x) = P(present | x) = pi1 p(x|present) / (pi1 p(x|present) + pi0 p(x|absent)).

B_k is stored as a lookup table over the output range, made monotone non-decreasing by isotonic
regression (pool-adjacent-violators, weighted by how many outputs fall in each bin), and applied with
``np.interp``. Where the calibration split has no outputs at all the table falls back to the prior
(one pseudo-pattern spread uniformly over the range, shared by the priors), so an untrained output range is *not*
read as confident.

The ``"cdf"`` variant is the thesis's cumulative-distribution form: with F1, F0 the empirical CDFs of
the present and absent outputs, ``B_k(x) = F1(x) * F0(x)``: the share of present patterns whose output
is at most x times the share of absent patterns whose output is at most x. It is monotone by
construction but is not a posterior (it ignores the priors).

Also here: the expected calibration error (ECE) and the Brier score, and :func:`raw_to_unit`, the
naive linear map of raw outputs to [0, 1] used as the "before calibration" reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geonav.errors import InputError

__all__ = ["Calibration", "fit_calibration", "raw_to_unit", "expected_calibration_error", "brier_score",
           "OUTPUT_RANGE"]

#: Output range of the scaled tanh 1.7159 * tanh(2x/3).
OUTPUT_RANGE = (-1.7159, 1.7159)
_FINE_PER_BIN = 8
FORMAT = "lrnav-calibration"


@dataclass(frozen=True)
class Calibration:
    """Monotone lookup tables raw output -> probability, one per class.

    Attributes
    ----------
    grid : ndarray, shape (B,)
        Raw-output abscissae, increasing.
    table : ndarray, shape (K, B)
        Probability of class k at each grid point, in [0, 1], non-decreasing along B.
    prior : ndarray, shape (K,)
        The Bayes prior the tables were built with: the calibration split's class frequencies, or the
        deployment prior given to :func:`fit_calibration`.
    method : str
        ``"bayes"`` or ``"cdf"``.
    n_samples : int
        Number of calibration patterns.
    exclusive : bool
        The classes are mutually exclusive (Method B): :meth:`apply` divides the K looked-up
        probabilities of each pattern/pixel by their sum, so they add up to 1 (each is then monotone
        in its own raw output for fixed others, no longer a function of it alone).
    """

    grid: np.ndarray
    table: np.ndarray
    prior: np.ndarray
    method: str = "bayes"
    n_samples: int = 0
    exclusive: bool = False

    @property
    def n_classes(self) -> int:
        return int(self.table.shape[0])

    def apply(self, raw: np.ndarray, axis: int = 0) -> np.ndarray:
        """Turn raw outputs into calibrated probabilities.

        Parameters
        ----------
        raw : ndarray
            Raw network outputs with the K classes along ``axis``, e.g. ``(K, H, W)`` rasters
            (``axis=0``) or ``(N, K)`` patterns (``axis=1``). NaN stays NaN.
        axis : int
            The class axis.

        Returns
        -------
        ndarray, float32, same shape as ``raw``, values in [0, 1].

        Raises
        ------
        InputError
            If ``raw`` does not have K entries along ``axis``.
        """
        raw = np.asarray(raw)
        if raw.ndim == 0 or raw.shape[axis] != self.n_classes:
            raise InputError(f"calibration has {self.n_classes} classes but the output array has shape "
                             f"{raw.shape} (class axis {axis}); pass the model's raw outputs")
        moved = np.moveaxis(raw, axis, 0)
        out = np.empty(moved.shape, dtype=np.float32)
        for k in range(self.n_classes):
            out[k] = np.interp(moved[k], self.grid, self.table[k])
        if self.exclusive and self.n_classes > 1:
            total = out.sum(axis=0, dtype=np.float32)
            with np.errstate(invalid="ignore", divide="ignore"):
                np.divide(out, total, out=out, where=total > 0)
            out[:, total == 0] = np.float32(1.0 / self.n_classes)  # every table at 0: no preference
            out[:, np.isnan(total)] = np.nan  # a missing output leaves the whole pattern/pixel undefined
        return np.moveaxis(out, 0, axis)

    def to_dict(self) -> dict:
        """JSON-serialisable form (lists of floats)."""
        return {"format": FORMAT, "version": 1, "method": self.method, "n_samples": int(self.n_samples),
                "exclusive": bool(self.exclusive),
                "grid": [float(v) for v in self.grid], "table": [[float(v) for v in row] for row in self.table],
                "prior": [float(v) for v in self.prior]}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        InputError
            If the dictionary is not a calibration or its tables are inconsistent.
        """
        try:
            if d.get("format") != FORMAT:
                raise KeyError("format")
            grid = np.asarray(d["grid"], dtype=np.float64)
            table = np.asarray(d["table"], dtype=np.float64)
            prior = np.asarray(d["prior"], dtype=np.float64)
            method = str(d["method"])
            n = int(d.get("n_samples", 0))
            exclusive = bool(d.get("exclusive", False))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"not a calibration table (missing or bad field {exc}); recalibrate the model "
                             f"with 'lrnav-geo calibrate'") from None
        if (table.ndim != 2 or table.shape[1] != grid.size or prior.shape != (table.shape[0],)
                or np.any(np.diff(grid) <= 0) or np.any(np.diff(table, axis=1) < -1e-12)
                or np.any((table < 0) | (table > 1))):
            raise InputError("calibration table is inconsistent (shape, order or range); recalibrate the "
                             "model with 'lrnav-geo calibrate'")
        return cls(grid=grid, table=table, prior=prior, method=method, n_samples=n, exclusive=exclusive)


def fit_calibration(raw: np.ndarray, targets: np.ndarray, *, method: str = "bayes", bins: int = 64,
                    output_range: tuple[float, float] = OUTPUT_RANGE,
                    bandwidth: float | None = None, prior: np.ndarray | None = None,
                    exclusive: bool = False) -> Calibration:
    """Fit per-class calibration tables on the calibration split.

    Parameters
    ----------
    raw : ndarray, shape (N, K)
        Raw network outputs.
    targets : ndarray, shape (N, K)
        Targets: > 0 means present (+1), otherwise absent (-1).
    method : {"bayes", "cdf"}
        Bayes posterior from smoothed class-conditional densities (default) or the thesis's product
        of cumulative distributions.
    bins : int
        Number of lookup-table points over ``output_range``.
    output_range : (float, float)
        Range of raw outputs covered by the table; outputs outside are clipped into it.
    bandwidth : float, optional
        Gaussian smoothing width in raw-output units; default Silverman's rule per class, at least
        one table bin.
    prior : ndarray, shape (K,), optional
        Deployment prior P(class k present), each in (0, 1). The class-conditional densities are
        still estimated on this split, but Bayes' theorem weighs them with ``prior`` instead of the
        split's own class frequencies (a calibration strip with 45 % buildings then no longer turns
        into 45 %-prior posteriors on an area with 25 %). Default: the split's frequencies.
    exclusive : bool
        Mark the classes mutually exclusive (Method B): probabilities are normalised to sum to 1 on
        :meth:`Calibration.apply`.

    Returns
    -------
    Calibration

    Raises
    ------
    InputError
        On mismatched shapes, an unknown method, non-finite outputs, or a class that is never present
        or never absent in the split (its posterior cannot be estimated).
    """
    raw = np.asarray(raw, dtype=np.float64)
    targets = np.asarray(targets)
    if raw.ndim != 2 or raw.shape != targets.shape:
        raise InputError(f"raw outputs {raw.shape} and targets {targets.shape} must both be (N, K)")
    if method not in ("bayes", "cdf"):
        raise InputError(f"calibration method {method!r} is unknown; use 'bayes' or 'cdf'")
    if bins < 4:
        raise InputError(f"calibration needs at least 4 bins, got {bins}")
    if not np.all(np.isfinite(raw)):
        raise InputError("raw outputs contain NaN or infinity; check the model and the patches")
    lo, hi = map(float, output_range)
    present = targets > 0
    n, k = raw.shape
    counts = present.sum(axis=0)
    for j in range(k):
        if counts[j] == 0 or counts[j] == n:
            state = "never present" if counts[j] == 0 else "never absent"
            raise InputError(f"class {j} is {state} in the calibration split ({n} patterns); "
                             f"build the dataset with both cases in the calibration split")
    if prior is None:
        prior = counts / n
    else:
        prior = np.asarray(prior, dtype=np.float64).reshape(-1)
        if prior.shape != (k,) or not np.all((prior > 0) & (prior < 1)):
            raise InputError(f"prior {prior.tolist()} must hold {k} probabilities strictly between 0 and 1")
    grid = np.linspace(lo, hi, bins)
    table = np.empty((k, bins))
    x = np.clip(raw, lo, hi)
    for j in range(k):
        pos, neg = x[present[:, j], j], x[~present[:, j], j]
        if method == "cdf":
            table[j] = _ecdf(pos, grid) * _ecdf(neg, grid)
        else:
            table[j] = _bayes_table(pos, neg, prior[j], lo, hi, bins, bandwidth)
    return Calibration(grid=grid, table=np.clip(table, 0.0, 1.0), prior=prior, method=method, n_samples=n,
                       exclusive=bool(exclusive and k > 1))


def _ecdf(sample: np.ndarray, grid: np.ndarray) -> np.ndarray:
    s = np.sort(sample)
    return np.searchsorted(s, grid, side="right") / s.size


def _bayes_table(pos: np.ndarray, neg: np.ndarray, pi1: float, lo: float, hi: float, bins: int,
                 bandwidth: float | None) -> np.ndarray:
    fine = bins * _FINE_PER_BIN
    width = (hi - lo) / fine
    centres = lo + (np.arange(fine) + 0.5) * width
    counts = []
    for sample in (pos, neg):
        h = bandwidth if bandwidth is not None else _silverman(sample)
        h = max(h, (hi - lo) / (bins - 1))
        hist = np.histogram(sample, bins=fine, range=(lo, hi))[0].astype(np.float64)
        counts.append(_gauss_smooth(hist, h / width))  # smoothed counts: n_c * p(x | c) * width
    # smoothed counts / class size = p(x | c) * width; reweighted by the prior: pi_c p(x | c) * width.
    # With pi1 = the split's frequency this is the plain count ratio of the split.
    n1, n0 = pos.size, neg.size
    c1 = counts[0] * (pi1 * (n1 + n0) / n1)
    c0 = counts[1] * ((1.0 - pi1) * (n1 + n0) / n0)
    # One pseudo-pattern spread uniformly, shared by the priors, pulls empty regions to the prior.
    pseudo = 1.0 / fine
    post_fine = (c1 + pi1 * pseudo) / (c1 + c0 + pseudo)
    post_fine = _isotonic(post_fine, c1 + c0 + pseudo)
    grid = np.linspace(lo, hi, bins)
    return np.interp(grid, centres, post_fine)


def _silverman(sample: np.ndarray) -> float:
    if sample.size < 2:
        return 0.0
    q75, q25 = np.percentile(sample, [75, 25])
    spread = min(np.std(sample), (q75 - q25) / 1.34) or np.std(sample)
    return 0.9 * spread * sample.size ** -0.2


def _gauss_smooth(hist: np.ndarray, sigma_bins: float) -> np.ndarray:
    """Gaussian smoothing of a 1-D histogram, reflected at both ends (mass stays in range)."""
    r = max(int(np.ceil(4 * sigma_bins)), 1)
    kx = np.arange(-r, r + 1)
    kernel = np.exp(-0.5 * (kx / sigma_bins) ** 2)
    kernel /= kernel.sum()
    return np.convolve(np.pad(hist, r, mode="symmetric"), kernel, mode="valid")


def _isotonic(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted isotonic (non-decreasing) regression by pool-adjacent-violators (a few hundred points)."""
    vals: list[float] = []
    wts: list[float] = []
    lens: list[int] = []
    for yi, wi in zip(y.tolist(), np.maximum(w, 1e-300).tolist()):
        vals.append(yi)
        wts.append(wi)
        lens.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            wsum = wts[-2] + wts[-1]
            v = (vals[-2] * wts[-2] + vals[-1] * wts[-1]) / wsum
            n = lens[-2] + lens[-1]
            del vals[-1], wts[-1], lens[-1]
            vals[-1], wts[-1], lens[-1] = v, wsum, n
    return np.repeat(vals, lens)


def raw_to_unit(raw: np.ndarray) -> np.ndarray:
    """Naive probability from a raw output: the linear map of [-1.7159, 1.7159] onto [0, 1]."""
    lo, hi = OUTPUT_RANGE
    return np.clip((np.asarray(raw, dtype=np.float64) - lo) / (hi - lo), 0.0, 1.0)


def expected_calibration_error(prob: np.ndarray, targets: np.ndarray, *, bins: int = 15) -> np.ndarray:
    """Expected calibration error per class, equal-width probability bins.

    Parameters
    ----------
    prob : ndarray, shape (N, K)
        Predicted probabilities that class k is present.
    targets : ndarray, shape (N, K)
        > 0 where present.
    bins : int
        Number of equal-width bins on [0, 1] (10-15 is usual).

    Returns
    -------
    ndarray, shape (K,)
        sum over bins of (bin share of patterns) * |mean predicted probability - observed frequency|.
    """
    prob = np.asarray(prob, dtype=np.float64)
    y = (np.asarray(targets) > 0).astype(np.float64)
    if prob.shape != y.shape or prob.ndim != 2:
        raise InputError(f"probabilities {prob.shape} and targets {y.shape} must both be (N, K)")
    idx = np.minimum((prob * bins).astype(np.int64), bins - 1)
    n, k = prob.shape
    ece = np.zeros(k)
    for j in range(k):
        cnt = np.bincount(idx[:, j], minlength=bins)
        sp = np.bincount(idx[:, j], weights=prob[:, j], minlength=bins)
        sy = np.bincount(idx[:, j], weights=y[:, j], minlength=bins)
        ece[j] = np.abs(sp - sy).sum() / max(n, 1)
    return ece


def brier_score(prob: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Brier score per class: mean of (p - y)^2 with y in {0, 1}; shape (K,)."""
    prob = np.asarray(prob, dtype=np.float64)
    y = (np.asarray(targets) > 0).astype(np.float64)
    if prob.shape != y.shape or prob.ndim != 2:
        raise InputError(f"probabilities {prob.shape} and targets {y.shape} must both be (N, K)")
    return ((prob - y) ** 2).mean(axis=0)
