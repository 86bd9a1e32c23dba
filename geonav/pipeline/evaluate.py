"""``lrnav-geo evaluate`` and ``lrnav-geo calibrate``: thesis metrics and (re)calibration of a model file."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from geonav.core.calibration import (Calibration, brier_score, expected_calibration_error, fit_calibration,
                                     raw_to_unit)
from geonav.core.metrics import classification_report
from geonav.errors import DatasetError
from geonav.io.datasetfile import TrainingSet, read_dataset
from geonav.ml.bundle import check_dataset_fit, load_model, save_model
from geonav.ml.bundle import ModelBundle
from geonav.ml.evaluate import raw_outputs

__all__ = ["Evaluation", "evaluate_bundle", "evaluate_model", "calibrate_bundle", "calibrate_model",
           "load_split", "resolve_prior", "PRIOR_SOURCES",
           "subsample_split", "model_inputs", "check_dataset_range"]

log = logging.getLogger(__name__)

SPLITS = ("train", "test", "calibration")
#: Where the Bayes prior of the calibration comes from (or a comma-separated list of probabilities).
PRIOR_SOURCES = ("dataset", "outside-test", "split")


def resolve_prior(spec: str | Sequence[float], ts: TrainingSet, *, source: str = "") -> np.ndarray | None:
    """The Bayes prior for calibrating a model on a split of the training set ``ts``.

    Parameters
    ----------
    spec : str or sequence of float
        ``"dataset"``: class shares over all patterns of the dataset file. The patterns of every split
        are drawn uniformly from all eligible patches of the labelled image(s), so these are the shares
        of the whole labelled area: the prior of a map classified over it. ``"outside-test"``: the same
        without the test split (train + calibration patterns only). ``"split"``: the calibration
        split's own frequencies (returns None). Or K probabilities, e.g. ``"0.25"`` or
        ``"0.2,0.1,0.05,0.3"``: a deployment prior the user knows.

    Returns
    -------
    ndarray, shape (K,), or None for ``"split"``.

    Raises
    ------
    DatasetError
        If a share is 0 or 1 (the class never / always present), the list has the wrong length, or the
        text is not understood.
    """
    k = len(ts.class_names)
    if isinstance(spec, str) and spec in PRIOR_SOURCES:
        if spec == "split":
            return None
        names = ("train", "test", "calibration") if spec == "dataset" else ("train", "calibration")
        targets = np.concatenate([ts.select(n).targets for n in names])
        prior = (targets > 0).mean(axis=0) if len(targets) else np.full(k, np.nan)
    else:
        try:
            vals = [float(v) for v in spec.split(",")] if isinstance(spec, str) else [float(v) for v in spec]
        except ValueError:
            raise DatasetError(f"`prior` {spec!r} is not understood; use {', '.join(PRIOR_SOURCES)} or {k} "
                               f"probabilities like 0.25") from None
        if len(vals) != k:
            raise DatasetError(f"`prior` {spec!r} has {len(vals)} value(s) but the model has {k} class(es) "
                               f"({', '.join(ts.class_names)}); give one probability per class")
        prior = np.asarray(vals, dtype=np.float64)
    if not np.all((prior > 0) & (prior < 1)):
        raise DatasetError(f"{source}: prior {np.round(prior, 4).tolist()} from `prior` {spec!r} must lie strictly "
                           f"between 0 and 1 for every class ({', '.join(ts.class_names)}); use `prior` split "
                           f"or give the probabilities")
    return prior


@dataclass
class Evaluation:
    """Metrics of one model on one split (see :meth:`to_dict` for the JSON layout)."""

    split: str
    report: object
    ece_raw: np.ndarray
    brier_raw: np.ndarray
    ece: np.ndarray | None
    brier: np.ndarray | None
    mean_abs_from_prior: np.ndarray | None
    dataset: str = ""
    model: str = ""
    unit: str = "patterns"  # "pixels" for a chips set (the context network)

    def to_dict(self) -> dict:
        def lst(a):
            return None if a is None else [float(v) for v in a]
        return {"model": self.model, "dataset": self.dataset, "split": self.split, **self.report.to_dict(),
                "ece_before": lst(self.ece_raw), "brier_before": lst(self.brier_raw),
                "ece_after": lst(self.ece), "brier_after": lst(self.brier),
                "mean_abs_p_minus_prior": lst(self.mean_abs_from_prior)}


def model_inputs(bundle: ModelBundle, part: TrainingSet) -> np.ndarray:
    """The patches of ``part`` as ``bundle`` reads them: raw, or standardised per image.

    A ``per-image`` model sees every patch standardised by its own image's valid-pixel band mean and
    std (stored per image in the training set's metadata); its own ``mean``/``std`` are then 0 and 1.

    Raises
    ------
    DatasetError
        A per-image model given a version 1 training set (which has no per-image statistics).
    """
    if bundle.normalisation != "per-image":
        return part.patches
    from geonav.core.radiometry import standardise_patches
    imgs = part.meta["images"]
    if any("mean" not in im for im in imgs):
        raise DatasetError("the model normalises each image by its own statistics, but this training set has "
                           "no per-image statistics (an older file); rebuild it with 'lrnav-geo dataset'")
    return standardise_patches(part.patches, part.image_id, [im["mean"] for im in imgs], [im["std"] for im in imgs])


def check_dataset_range(bundle: ModelBundle, ts: TrainingSet, *, path: str) -> None:
    """Refuse a training set whose pixel values do not fit the model's (see :mod:`geonav.core.radiometry`)."""
    if bundle.normalisation == "per-image":
        return
    from geonav.core.radiometry import check_value_range
    check_value_range(ts.value_range, bundle.training_range, path=path, model_dtype=bundle.dtype,
                      image_dtype=ts.dtype)


def subsample_split(part: TrainingSet, n: int, *, seed: int = 0) -> TrainingSet:
    """At most ``n`` patterns of a split, drawn at random (seeded) as evenly over the classes as possible.

    Method B: up to ``n // K`` per centre class (a rarer class gives all it has, the rest is not
    refilled). Method A: a plain random sample. Order of the kept rows is preserved.

    Raises
    ------
    InputError
        If ``n`` < 1.
    """
    from geonav.errors import InputError
    from geonav.io.datasetfile import ARRAYS
    if n < 1:
        raise InputError(f"`max_patterns` {n} must be >= 1, e.g. 500")
    if len(part) <= n:
        return part
    rng = np.random.default_rng(seed)
    if part.method == "B":
        cls = part.targets.argmax(1)
        k = part.targets.shape[1]
        keep = np.concatenate([rng.choice(np.flatnonzero(cls == j), size=min(int(np.count_nonzero(cls == j)), n // k),
                                          replace=False) for j in range(k)])
    else:
        keep = rng.choice(len(part), size=n, replace=False)
    keep = np.sort(keep)
    return TrainingSet(**{a: getattr(part, a)[keep] for a in ARRAYS}, meta=part.meta)


def load_split(path: str | os.PathLike, split: str, *, bundle: ModelBundle | None = None,
               ts: TrainingSet | None = None) -> TrainingSet:
    """Read a training set and return one split, checked against ``bundle`` if given.

    Raises
    ------
    DatasetError
        Unknown split name, or the split is empty.
    ModelFileError
        If the dataset's classes, bands, patch size or method do not fit the model.
    """
    if split not in SPLITS:
        raise DatasetError(f"split {split!r} is unknown; use one of {', '.join(SPLITS)}")
    ts = ts if ts is not None else read_dataset(path)
    if bundle is not None:
        check_dataset_fit(bundle, class_names=ts.class_names, bands=ts.meta["bands"], patch_px=ts.patch_px,
                          method=ts.method, path=path)
        check_dataset_range(bundle, ts, path=os.fspath(path))
    part = ts.select(split)
    if len(part) == 0:
        raise DatasetError(f"{os.fspath(path)} has no patterns in the {split} split; choose another `split` "
                           f"or rebuild it with a non-zero share for that split")
    return part


def evaluate_bundle(bundle: ModelBundle, part: TrainingSet, *, split: str = "test", device: str = "auto",
                    ece_bins: int = 15, raw: np.ndarray | None = None) -> Evaluation:
    """Thesis metrics, ECE and Brier (before and after calibration) of ``bundle`` on ``part``.

    Parameters
    ----------
    bundle : ModelBundle
    part : TrainingSet
        One split of a training set.
    raw : ndarray (N, K), optional
        Precomputed raw outputs (skips the forward pass).
    """
    if raw is None:
        raw = raw_outputs(bundle.net, model_inputs(bundle, part), mean=bundle.mean, std=bundle.std, device=device)
    t = part.targets
    report = classification_report(raw, t, class_names=bundle.class_names, method=bundle.method)
    p_raw = raw_to_unit(raw)
    ece = brier = dist = None
    if bundle.calibration is not None:
        p = bundle.calibration.apply(raw, axis=1)
        ece = expected_calibration_error(p, t, bins=ece_bins)
        brier = brier_score(p, t)
        dist = np.abs(p - bundle.calibration.prior[None, :]).mean(axis=0)
    return Evaluation(split=split, report=report, ece_raw=expected_calibration_error(p_raw, t, bins=ece_bins),
                      brier_raw=brier_score(p_raw, t), ece=ece, brier=brier, mean_abs_from_prior=dist)


def evaluate_model(model: str | os.PathLike, dataset: str | os.PathLike, *, split: str = "test",
                   device: str = "auto") -> Evaluation:
    """Load a model file and evaluate it on one split of a training set.

    Raises
    ------
    ModelFileError, DatasetError
        Unreadable files, or a dataset that does not fit the model.
    """
    bundle = load_model(model)
    if _is_chips(dataset):  # the context network: every labelled pixel of the split's chips
        from geonav.io.chipfile import read_chips
        from geonav.pipeline.train_context import check_chips_fit, evaluate_chips
        cs = read_chips(dataset)
        check_chips_fit(bundle, cs)
        ev = evaluate_chips(bundle, cs, split=split, device=device)
    else:
        part = load_split(dataset, split, bundle=bundle)
        ev = evaluate_bundle(bundle, part, split=split, device=device)
    ev.model, ev.dataset = os.fspath(model), os.fspath(dataset)
    return ev


def _is_chips(path) -> bool:
    from geonav.io.chipfile import is_chips_file
    return os.path.isfile(path) and is_chips_file(path)


def calibrate_bundle(bundle: ModelBundle, part: TrainingSet, *, method: str = "bayes", bins: int = 64,
                     device: str = "auto", source: str = "", prior: np.ndarray | None = None) -> Calibration:
    """Fit a calibration of ``bundle`` on a split (normally the calibration split).

    ``prior`` (K,) is the Bayes prior (see :func:`resolve_prior`; None: the split's frequencies). For
    Method B models the calibration is marked exclusive: the K probabilities are normalised to sum to 1.

    Raises
    ------
    DatasetError
        If a class is never present or never absent in the split.
    """
    present = (part.targets > 0).sum(axis=0)
    for name, cnt in zip(bundle.class_names, present):
        if cnt == 0 or cnt == len(part):
            state = "never present" if cnt == 0 else "never absent"
            raise DatasetError(f"{source}: class {name!r} is {state} in the calibration split ({len(part)} "
                               f"patterns), so its posterior cannot be estimated; rebuild the dataset with a "
                               f"larger `calibration_share`")
    raw = raw_outputs(bundle.net, model_inputs(bundle, part), mean=bundle.mean, std=bundle.std, device=device)
    return fit_calibration(raw, part.targets, method=method, bins=bins, prior=prior,
                           exclusive=bundle.method == "B")


def calibrate_model(model: str | os.PathLike, dataset: str | os.PathLike, *, output: str | os.PathLike | None = None,
                    method: str = "bayes", bins: int = 64, split: str = "calibration",
                    device: str = "auto", prior: str | Sequence[float] = "outside-test",
                    max_patterns: int | None = None, seed: int = 0,
                    ) -> tuple[ModelBundle, Evaluation | None, Evaluation | None]:
    """Redo the calibration of a model file and write it (in place unless ``output`` is given).

    ``prior`` selects the Bayes prior (see :func:`resolve_prior`): by default the class shares of the
    whole dataset, i.e. of the labelled area it was sampled from. ``max_patterns`` fits on at most that
    many patterns of the split (:func:`subsample_split`, seeded by ``seed``): a few hundred labelled
    patterns of a new area (e.g. cut from an existing GIS layer) recalibrate a model for that area.

    Returns
    -------
    (bundle, before, after)
        The recalibrated bundle and its test-split evaluation before and after (None when the dataset
        has no test split).
    """
    bundle = load_model(model)
    if _is_chips(dataset):
        return _calibrate_on_chips(bundle, model, dataset, output=output, method=method, bins=bins, split=split,
                                   device=device, prior=prior, max_pixels=max_patterns, seed=seed)
    ts = read_dataset(dataset)
    part = load_split(dataset, split, bundle=bundle, ts=ts)
    if max_patterns is not None:
        part = subsample_split(part, int(max_patterns), seed=seed)
    test = ts.select("test")
    before = after = None
    raw_test = None
    if len(test):
        raw_test = raw_outputs(bundle.net, model_inputs(bundle, test), mean=bundle.mean, std=bundle.std, device=device)
        before = evaluate_bundle(bundle, test, device=device, raw=raw_test)
    pri = resolve_prior(prior, ts, source=os.fspath(dataset))
    calib = calibrate_bundle(bundle, part, method=method, bins=bins, device=device, source=os.fspath(dataset),
                             prior=pri)
    meta = dict(bundle.meta)
    meta["calibration"] = {"dataset": os.path.abspath(os.fspath(dataset)), "split": split, "method": method,
                           "bins": bins, "patterns": len(part), "prior_source": prior if isinstance(prior, str)
                           else [float(v) for v in prior], "prior": [float(v) for v in calib.prior],
                           "exclusive": calib.exclusive}
    bundle = replace(bundle, calibration=calib, meta=meta)
    if raw_test is not None:
        after = evaluate_bundle(bundle, test, device=device, raw=raw_test)
        report = dict(meta.get("training") or {})
        report["ece_after"] = [float(v) for v in after.ece]
        report["brier_after"] = [float(v) for v in after.brier]
        meta["training"] = report
    save_model(output if output is not None else model, bundle)
    log.info("calibrated %s on %d %s patterns (%s)", model, len(part), split, method)
    return bundle, before, after



def _calibrate_on_chips(bundle: ModelBundle, model, dataset, *, output, method: str, bins: int, split: str,
                        device: str, prior, max_pixels: int | None, seed: int):
    """:func:`calibrate_model` for a context network and a chips set: ``max_pixels`` labelled pixels
    (a seeded sample; default :data:`geonav.pipeline.train_context.CALIBRATION_PIXELS`)."""
    from geonav.io.chipfile import read_chips
    from geonav.pipeline.train_context import (CALIBRATION_PIXELS, calibrate_chips, check_chips_fit, chips_prior,
                                               evaluate_chips)
    cs = read_chips(dataset)
    check_chips_fit(bundle, cs)
    has_test = len(cs.indices("test")) > 0
    before = evaluate_chips(bundle, cs, split="test", device=device) if has_test else None
    calib, n = calibrate_chips(bundle, cs, split=split, method=method, bins=bins, prior=chips_prior(prior, cs),
                               max_pixels=CALIBRATION_PIXELS if max_pixels is None else int(max_pixels), seed=seed,
                               device=device)
    meta = dict(bundle.meta)
    meta["calibration"] = {"dataset": os.path.abspath(os.fspath(dataset)), "split": split, "method": method,
                           "bins": bins, "pixels": n, "prior_source": prior if isinstance(prior, str)
                           else [float(v) for v in prior], "prior": [float(v) for v in calib.prior], "exclusive": True}
    bundle = replace(bundle, calibration=calib, meta=meta)
    after = evaluate_chips(bundle, cs, split="test", device=device) if has_test else None
    save_model(output if output is not None else model, bundle)
    log.info("calibrated %s on %d labelled pixels of the %s chips (%s)", model, n, split, method)
    return bundle, before, after
