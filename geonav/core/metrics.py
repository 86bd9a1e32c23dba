"""Classification metrics of the thesis (pure numpy).

Raw outputs and targets are ``(N, K)``; a target > 0 means class k present (+1), otherwise absent (-1).

* **per-class rate**: share of patterns whose output sign agrees with the target sign;
* **combined classification rate**: share of patterns for which *every* class is right;
* **balanced accuracy**: per class the mean of the true-positive and true-negative rates; overall
  the mean over classes (Method A), or the mean per-class recall of the confusion matrix (Method B);
* **precision / recall / IoU** per class, from the sign decisions;
* **confusion matrix** (Method B, exclusive classes): rows true class (argmax of the targets),
  columns predicted class (argmax of the outputs); with a single output it is the 2x2
  absent/present table.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from geonav.errors import InputError

__all__ = ["ClassificationReport", "classification_report", "confusion_matrix"]


@dataclass(frozen=True)
class ClassificationReport:
    """Thesis Table 1 metrics for one split. Per-class lists follow ``class_names``."""

    class_names: tuple[str, ...]
    method: str
    n_patterns: int
    rate: list[float]
    combined_rate: float
    balanced_accuracy: float
    class_balanced_accuracy: list[float]
    precision: list[float]
    recall: list[float]
    iou: list[float]
    frequency: list[float]
    confusion: list[list[int]] | None = None
    confusion_labels: list[str] | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready dictionary; undefined ratios (NaN, e.g. precision with no positive call) become None."""
        d = asdict(self)
        d["class_names"] = list(self.class_names)
        return _nan_to_none(d)


def _nan_to_none(v):
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, dict):
        return {k: _nan_to_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_nan_to_none(x) for x in v]
    return v


def _safe_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = np.full(a.shape, np.nan)
    np.divide(a, b, out=out, where=b > 0)
    return out


def confusion_matrix(raw: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Confusion matrix of exclusive classes, rows true, columns predicted.

    Parameters
    ----------
    raw, targets : ndarray, shape (N, K)
        With K >= 2 the true class is ``argmax(targets)`` and the prediction ``argmax(raw)``;
        with K == 1 the classes are (absent, present) decided by sign.

    Returns
    -------
    ndarray of int64, shape (K, K), or (2, 2) when K == 1.
    """
    raw = np.asarray(raw)
    targets = np.asarray(targets)
    if raw.shape[1] == 1:
        truth = (targets[:, 0] > 0).astype(np.int64)
        pred = (raw[:, 0] > 0).astype(np.int64)
        m = 2
    else:
        truth = np.argmax(targets, axis=1)
        pred = np.argmax(raw, axis=1)
        m = raw.shape[1]
    return np.bincount(truth * m + pred, minlength=m * m).reshape(m, m)


def classification_report(raw: np.ndarray, targets: np.ndarray, *, class_names: tuple[str, ...] | list[str],
                          method: str = "A") -> ClassificationReport:
    """Compute the thesis's metrics.

    Parameters
    ----------
    raw : ndarray, shape (N, K)
        Raw network outputs (sign decides).
    targets : ndarray, shape (N, K)
        +1 / -1 targets.
    class_names : sequence of str, length K
    method : {"A", "B"}
        ``"B"`` adds the confusion matrix and uses its mean recall as the balanced accuracy.

    Returns
    -------
    ClassificationReport

    Raises
    ------
    InputError
        If shapes disagree, the split is empty, or the method is unknown.
    """
    raw = np.asarray(raw, dtype=np.float64)
    targets = np.asarray(targets)
    if raw.ndim != 2 or raw.shape != targets.shape:
        raise InputError(f"raw outputs {raw.shape} and targets {targets.shape} must both be (N, K)")
    if raw.shape[0] == 0:
        raise InputError("the split has no patterns; choose another `split` or rebuild the dataset")
    if len(class_names) != raw.shape[1]:
        raise InputError(f"{len(class_names)} class names for {raw.shape[1]} outputs")
    if method not in ("A", "B"):
        raise InputError(f"method {method!r} is unknown; use 'A' or 'B'")
    truth = targets > 0
    pred = raw > 0
    right = truth == pred
    tp = (truth & pred).sum(0)
    tn = (~truth & ~pred).sum(0)
    fp = (~truth & pred).sum(0)
    fn = (truth & ~pred).sum(0)
    tpr = _safe_div(tp, tp + fn)
    tnr = _safe_div(tn, tn + fp)
    class_bal = np.nanmean(np.stack([tpr, tnr]), axis=0)
    confusion = labels = None
    if method == "B":
        cm = confusion_matrix(raw, targets)
        confusion = cm.tolist()
        labels = ["absent", class_names[0]] if raw.shape[1] == 1 else list(class_names)
        recall_b = _safe_div(np.diag(cm), cm.sum(1))
        balanced = float(np.nanmean(recall_b))
    else:
        balanced = float(np.nanmean(class_bal))

    def f(v):
        return [float(x) for x in np.asarray(v, dtype=np.float64)]

    return ClassificationReport(
        class_names=tuple(class_names), method=method, n_patterns=int(raw.shape[0]),
        rate=f(right.mean(0)), combined_rate=float(right.all(1).mean()), balanced_accuracy=balanced,
        class_balanced_accuracy=f(class_bal), precision=f(_safe_div(tp, tp + fp)), recall=f(tpr),
        iou=f(_safe_div(tp, tp + fp + fn)), frequency=f(truth.mean(0)), confusion=confusion,
        confusion_labels=labels)
