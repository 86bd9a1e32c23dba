"""``train`` on a chips set: the context network, calibrated and evaluated per pixel, in one model file.

Reads the chips file (memory-mapped: a set larger than memory streams from disk), builds the context
network (:mod:`geonav.ml.context`) for its bands and classes, trains it on the training chips with early
stopping on the validation chips (:func:`geonav.ml.train_chips.train_context`), fits the Bayesian
calibration on up to :data:`CALIBRATION_PIXELS` labelled pixels of the calibration chips, evaluates the
test chips pixel by pixel (the thesis metrics, ECE and Brier before and after calibration) and writes
one ``.lrnav`` file. The model records the areas it was trained on (names, footprints, pixels per class,
colour statistics) so that ``classify`` can say when an image lies far from all of them.

Normalisation: ``per-image`` (the default for the context network: every image standardised by its own
band statistics, which removes most brightness and contrast differences between areas and sensors) or
``dataset`` (one mean/std, the training chips').
"""
from __future__ import annotations

import logging
import os
import time
from typing import Callable, Sequence

import numpy as np

from geonav.core.calibration import brier_score, expected_calibration_error, fit_calibration, raw_to_unit
from geonav.core.chips import CHIP_SPLITS, IGNORE
from geonav.core.metrics import classification_report
from geonav.errors import DatasetError, InputError
from geonav.io.chipfile import ChipSet, read_chips
from geonav.ml.bundle import ModelBundle, load_model, save_model

__all__ = ["train_context_model", "chip_data", "chip_pixel_outputs", "evaluate_chips", "calibrate_chips",
           "check_chips_fit", "chips_prior", "CALIBRATION_PIXELS"]

log = logging.getLogger(__name__)

#: labelled pixels of the calibration chips the calibration is fitted on (a seeded sample)
CALIBRATION_PIXELS = 200_000
#: labelled test pixels evaluated (a seeded sample; every pixel of smaller sets)
EVALUATION_PIXELS = 2_000_000


def chip_data(cs: ChipSet, split: str, bundle: ModelBundle):
    """The :class:`~geonav.ml.train_chips.ChipData` of one split, normalised as ``bundle`` reads images."""
    from geonav.ml.train_chips import ChipData
    imgs = cs.meta["images"]
    if bundle.normalisation == "per-image":
        mean = np.asarray([im["mean"] for im in imgs], dtype=np.float64)
        std = np.asarray([im["std"] for im in imgs], dtype=np.float64)
    else:
        mean = np.tile(np.asarray(bundle.mean, dtype=np.float64), (len(imgs), 1))
        std = np.tile(np.asarray(bundle.std, dtype=np.float64), (len(imgs), 1))
    return ChipData(cs.pixels, cs.labels, cs.image_id, cs.area_id, mean, np.maximum(std, 1e-6),
                    index=cs.indices(split))


def chip_pixel_outputs(bundle: ModelBundle, cs: ChipSet, split: str, *, max_pixels: int | None = None, seed: int = 0,
                       device: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Raw outputs ``(N, K)`` and +1/-1 targets ``(N, K)`` of the labelled pixels of a split's chips.

    Each chip is classified whole (its edge acts as the image edge); at most ``max_pixels`` labelled
    pixels are kept, a seeded random sample."""
    from geonav.ml.train_chips import labelled_raw_outputs
    k = bundle.n_classes
    raw, lab = labelled_raw_outputs(bundle.net, chip_data(cs, split, bundle), device=device)
    if max_pixels is not None and lab.size > max_pixels:
        keep = np.sort(np.random.default_rng(seed).choice(lab.size, size=int(max_pixels), replace=False))
        raw, lab = raw[keep], lab[keep]
    targets = np.where(np.arange(k)[None, :] == lab[:, None], 1.0, -1.0).astype(np.float32)
    return raw.astype(np.float32), targets


def chips_prior(spec: str | Sequence[float], cs: ChipSet) -> np.ndarray | None:
    """The Bayes prior for calibrating on chips: ``outside-test`` (pixel class shares of the training,
    validation and calibration chips), ``dataset`` (all chips), ``split`` (None: the calibration
    sample's own) or K probabilities.

    Raises
    ------
    DatasetError
        A share of 0 or 1, the wrong number of values, or text not understood.
    """
    k = len(cs.class_names)
    per = cs.meta["counts"]["pixels_per_split_class"]
    if isinstance(spec, str) and spec in ("dataset", "outside-test", "split"):
        if spec == "split":
            return None
        names = CHIP_SPLITS if spec == "dataset" else ("train", "validation", "calibration")
        counts = np.sum([per[n] for n in names], axis=0).astype(np.float64)
        prior = counts / max(counts.sum(), 1.0)
    else:
        try:
            vals = [float(v) for v in spec.split(",")] if isinstance(spec, str) else [float(v) for v in spec]
        except ValueError:
            raise DatasetError(f"`prior` {spec!r} is not understood; use dataset, outside-test, split or {k} "
                               f"probabilities") from None
        if len(vals) != k:
            raise DatasetError(f"`prior` {spec!r} has {len(vals)} value(s) but the model has {k} classes "
                               f"({', '.join(cs.class_names)}); give one probability per class")
        prior = np.asarray(vals, dtype=np.float64)
    if not np.all((prior > 0) & (prior < 1)):
        raise DatasetError(f"{cs.path}: prior {np.round(prior, 4).tolist()} from `prior` {spec!r} must lie strictly "
                           f"between 0 and 1 for every class ({', '.join(cs.class_names)}); use `prior` split")
    return prior


def calibrate_chips(bundle: ModelBundle, cs: ChipSet, *, split: str = "calibration", method: str = "bayes",
                    bins: int = 64, prior: np.ndarray | None = None, max_pixels: int = CALIBRATION_PIXELS,
                    seed: int = 0, device: str = "auto"):
    """Fit the Bayesian calibration on labelled pixels of a split's chips (exclusive classes).

    Raises
    ------
    DatasetError
        The split has no chips, or a class is never present or never absent in its pixels.
    """
    if len(cs.indices(split)) == 0:
        raise DatasetError(f"{cs.path} has no {split} chips; rebuild the set with a non-zero calibration share")
    raw, t = chip_pixel_outputs(bundle, cs, split, max_pixels=max_pixels, seed=seed, device=device)
    present = (t > 0).sum(axis=0)
    for name, cnt in zip(bundle.class_names, present):
        if cnt == 0 or cnt == len(t):
            state = "never present" if cnt == 0 else "never absent"
            raise DatasetError(f"{cs.path}: class {name!r} is {state} in the {split} chips ({len(t)} pixels), so its "
                               f"posterior cannot be estimated; rebuild the set with more calibration chips")
    return fit_calibration(raw, t, method=method, bins=bins, prior=prior, exclusive=True), len(t)


def evaluate_chips(bundle: ModelBundle, cs: ChipSet, *, split: str = "test", device: str = "auto",
                   max_pixels: int = EVALUATION_PIXELS, ece_bins: int = 15):
    """The thesis metrics, ECE and Brier of ``bundle`` over the labelled pixels of a split's chips."""
    from geonav.pipeline.evaluate import Evaluation
    if len(cs.indices(split)) == 0:
        raise DatasetError(f"{cs.path} has no {split} chips; choose another `split`")
    raw, t = chip_pixel_outputs(bundle, cs, split, max_pixels=max_pixels, device=device)
    if len(t) == 0:
        raise DatasetError(f"{cs.path}: the {split} chips hold no labelled pixel")
    report = classification_report(raw, t, class_names=bundle.class_names, method="B")
    ece = brier = dist = None
    if bundle.calibration is not None:
        p = bundle.calibration.apply(raw, axis=1)
        ece = expected_calibration_error(p, t, bins=ece_bins)
        brier = brier_score(p, t)
        dist = np.abs(p - bundle.calibration.prior[None, :]).mean(axis=0)
    p_raw = raw_to_unit(raw)
    return Evaluation(split=split, report=report, ece_raw=expected_calibration_error(p_raw, t, bins=ece_bins),
                      brier_raw=brier_score(p_raw, t), ece=ece, brier=brier, mean_abs_from_prior=dist, unit="pixels")


def check_chips_fit(bundle: ModelBundle, cs: ChipSet) -> None:
    """Refuse a chips set whose classes or bands differ from a context model's.

    Raises
    ------
    ModelFileError
        A reference model, or classes/bands that differ.
    """
    from geonav.errors import ModelFileError
    from geonav.pipeline.classify import is_context
    if not is_context(bundle):
        raise ModelFileError(f"{cs.path} is a chips set (dense labels) but the model is the reference network, "
                             f"which learns from patches; build a Method B set ('lrnav-geo dataset' with `method` B) "
                             f"or train a context network on the chips")
    if tuple(cs.class_names) != tuple(bundle.class_names):
        raise ModelFileError(f"the model has classes {','.join(bundle.class_names)} but {cs.path} has "
                             f"{','.join(cs.class_names)}; use a set built with the same classes")
    if tuple(int(b) for b in cs.meta["bands"]) != tuple(bundle.bands):
        raise ModelFileError(f"the model reads bands {list(bundle.bands)} but {cs.path} holds bands "
                             f"{cs.meta['bands']}; rebuild the set with the model's `bands`")


def _area_records(cs: ChipSet) -> list[dict]:
    """Per area: name, footprint, pixels per class, and the colour statistics of its images (for the
    distance ``classify`` reports)."""
    imgs = cs.meta["images"]
    out = []
    for a in cs.meta["areas"]:
        members = [imgs[i] for i in a["images"]]
        out.append({"name": a["name"], "footprint": a["footprint"], "pixels_per_class": a["pixels_per_class"],
                    "images": [os.path.basename(m["image"]) for m in members],
                    "mean": np.mean([m["mean"] for m in members], axis=0).tolist(),
                    "std": np.mean([m["std"] for m in members], axis=0).tolist()})
    return out


def train_context_model(dataset: str | os.PathLike, output: str | os.PathLike, *, config=None,
                        init: str | os.PathLike | None = None, widths: Sequence[int] | None = None,
                        calibration: str = "bayes", calibration_bins: int = 64,
                        prior: str | Sequence[float] = "outside-test", normalisation: str = "per-image",
                        progress: Callable[[float, float], None] | None = None,
                        on_epoch: Callable[[dict], None] | None = None):
    """Train, calibrate, evaluate and save the context network on a chips set.

    Parameters
    ----------
    dataset : path
        Chips set written by ``lrnav-geo dataset`` (``method`` chips).
    output : path
        Model file to write (.lrnav), atomically, at the end.
    config : ChipTrainConfig, optional
    init : path, optional
        A context model to fine-tune (its weights and normalisation kept; classes and bands must match).
    widths : sequence of int, optional
        Channels per level of a new network (default :data:`geonav.ml.context.DEFAULT_WIDTHS`).
    calibration, calibration_bins, prior
        As for the reference network (:func:`chips_prior` for the prior's sources).
    normalisation : {"per-image", "dataset"}

    Returns
    -------
    TrainSummary
        ``patterns_per_s`` is in training *pixels* per second.

    Raises
    ------
    DatasetError, ModelFileError, InputError
    """
    from geonav.ml.context import DEFAULT_WIDTHS, ContextArchitecture, ContextNet
    from geonav.ml.train_chips import ChipTrainConfig, train_context
    from geonav.pipeline.train import TrainSummary

    t0 = time.perf_counter()
    dataset = os.fspath(dataset)
    out_dir = os.path.dirname(os.path.abspath(os.fspath(output)))
    if not os.path.isdir(out_dir):
        raise InputError(f"{output}: output folder {out_dir} does not exist; create it first")
    config = config or ChipTrainConfig()
    cs = read_chips(dataset)
    for name in ("train", "validation"):
        if len(cs.indices(name)) == 0:
            raise DatasetError(f"{dataset} has no {name} chips; rebuild it with 'lrnav-geo dataset' with `method` chips "
                               f"and more images or a smaller `chip_px`")
    if normalisation not in ("dataset", "per-image"):
        raise InputError(f"`normalisation` {normalisation!r} is unknown; use per-image or dataset",
                         param="normalisation")
    notes: list[str] = []
    c = int(cs.pixels.shape[1])
    names = cs.class_names
    band_names = cs.meta.get("band_names")
    if init is not None:
        start = load_model(init)
        check_chips_fit(start, cs)
        bundle = start
        notes.append(f"fine-tuned from {os.path.abspath(os.fspath(init))} (its normalisation kept)")
    else:
        arch = ContextArchitecture(in_channels=c, n_classes=len(names), widths=tuple(widths or DEFAULT_WIDTHS))
        mean, std = (np.zeros(c), np.ones(c)) if normalisation == "per-image" else \
            (np.asarray(cs.meta["mean"], np.float64), np.asarray(cs.meta["std"], np.float64))
        bundle = ModelBundle(net=ContextNet(arch), class_names=names, method="B", bands=tuple(cs.meta["bands"]),
                             mean=mean, std=std, dtype=cs.meta["dtype"],
                             value_range=np.asarray([[np.nan if v is None else v for v in r]
                                                     for r in cs.meta["value_range"]], np.float64),
                             gsd_m=cs.meta.get("gsd_m"), band_names=None if band_names is None else tuple(band_names),
                             normalisation=normalisation)
    if bundle.normalisation == "dataset":
        from geonav.core.radiometry import check_value_range
        vr = np.asarray([[np.nan if v is None else v for v in r] for r in cs.meta["value_range"]], np.float64)
        check_value_range(vr, bundle.training_range, path=dataset, model_dtype=bundle.dtype,
                          image_dtype=cs.meta["dtype"])
    train, val = chip_data(cs, "train", bundle), chip_data(cs, "validation", bundle)
    log.info("training the context network on %d chips of %d px, early stop on %d", len(train), cs.chip_px, len(val))
    res = train_context(bundle.net, train, val, config=config, init=init is None, progress=progress,
                        on_epoch=on_epoch)
    bundle.net = res.net.cpu().eval()
    bundle.calibration = None
    n_cal = 0
    try:
        bundle.calibration, n_cal = calibrate_chips(bundle, cs, method=calibration, bins=calibration_bins,
                                                    prior=chips_prior(prior, cs), seed=config.seed,
                                                    device=config.device)
    except DatasetError as exc:
        notes.append(f"not calibrated: {exc}")
        log.warning("model left uncalibrated: %s", exc)
    has_test = len(cs.indices("test")) > 0
    ev = evaluate_chips(bundle, cs, split="test" if has_test else "validation", device=config.device)
    if not has_test:
        notes.append("the set has no test chips: the figures below are on the validation chips (used for early "
                     "stopping, so optimistic)")
    seconds = time.perf_counter() - t0
    bundle.meta = {
        "training": {"architecture": "context", "config": config.to_dict(), "normalisation": bundle.normalisation,
                     "epochs_run": len(res.history), "best_epoch": res.best_epoch,
                     "stopped_early": res.stopped_early, "pixels_per_s": res.pixels_per_s, "seconds": seconds,
                     "history": res.history, "n_weights": bundle.net.n_weights(),
                     "class_weights": res.class_weights, "receptive_field_px": bundle.net.arch.receptive_field_px,
                     "test": ev.to_dict(), "ece_after": None if ev.ece is None else [float(v) for v in ev.ece],
                     "brier_after": None if ev.brier is None else [float(v) for v in ev.brier]},
        "dataset": {"path": os.path.abspath(dataset), "kind": "chips", "images": cs.meta.get("images"),
                    "seed": cs.meta.get("seed"), "split": cs.meta.get("split"), "chip_px": cs.chip_px,
                    "chips": cs.meta["counts"]["chips"], "band_names": band_names},
        "areas": _area_records(cs),
        "calibration": None if bundle.calibration is None else
        {"dataset": os.path.abspath(dataset), "split": "calibration", "method": calibration, "bins": calibration_bins,
         "pixels": n_cal, "prior_source": prior if isinstance(prior, str) else [float(v) for v in prior],
         "prior": [float(v) for v in bundle.calibration.prior], "exclusive": True},
        "notes": notes,
    }
    save_model(output, bundle)
    log.info("wrote %s (%.0f s)", output, seconds)
    return TrainSummary(bundle=bundle, evaluation=ev, history=res.history, best_epoch=res.best_epoch,
                        stopped_early=res.stopped_early, patterns_per_s=res.pixels_per_s, seconds=seconds,
                        notes=notes)
