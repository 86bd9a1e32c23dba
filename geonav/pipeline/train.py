"""``lrnav-geo train``: training set -> trained, calibrated model file.

Reads the training set, builds the reference network for its channels/classes/patch size (or starts
from ``init``, a model file, to fine-tune), trains on the train split with early stopping on the test
split, calibrates on the calibration split, evaluates on the test split (thesis metrics, ECE and
Brier before/after calibration) and writes one ``.lrnav`` file holding all of it.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from geonav.errors import DatasetError, InputError
from geonav.io.datasetfile import read_dataset
from geonav.ml.bundle import check_dataset_fit, load_model, save_model
from geonav.ml.bundle import ModelBundle
from geonav.ml.model import Architecture, ReferenceCNN
from geonav.ml.train import TrainConfig, train_network
from geonav.pipeline.evaluate import Evaluation, calibrate_bundle, evaluate_bundle, resolve_prior

__all__ = ["TrainSummary", "train_model", "architecture_for", "dataset_kind", "ChipTrainConfig",
           "train_context_model"]


def dataset_kind(path: str | os.PathLike) -> str:
    """``"chips"`` for a chips set (the context network's), ``"patches"`` for a Method A / B set (or
    anything else: reading it says what is wrong)."""
    from geonav.io.chipfile import is_chips_file
    return "chips" if os.path.isfile(path) and is_chips_file(path) else "patches"


def __getattr__(name: str):  # the context network's training, imported when used
    if name == "ChipTrainConfig":
        from geonav.ml.train_chips import ChipTrainConfig
        return ChipTrainConfig
    if name == "train_context_model":
        from geonav.pipeline.train_context import train_context_model
        return train_context_model
    raise AttributeError(name)

log = logging.getLogger(__name__)


@dataclass
class TrainSummary:
    """What :func:`train_model` produced."""

    bundle: ModelBundle
    evaluation: Evaluation
    history: list[dict]
    best_epoch: int
    stopped_early: bool
    patterns_per_s: float
    seconds: float
    notes: list[str]


def architecture_for(channels: int, n_classes: int, patch_px: int, *, width: float = 1.0) -> Architecture:
    """The reference architecture for a dataset, layer widths scaled by ``width`` (0.5 halves, 2 doubles).

    Raises
    ------
    InputError
        If ``width`` is not positive.
    """
    if not width > 0:
        raise InputError(f"`width` must be > 0 (0.5 halves, 2 doubles the layers), got {width}")
    base = Architecture()
    return Architecture(in_channels=channels, n_classes=n_classes, patch_px=patch_px,
                        conv1_maps=max(1, round(base.conv1_maps * width)),
                        conv2_maps=max(1, round(base.conv2_maps * width)),
                        hidden=max(1, round(base.hidden * width)))


def train_model(dataset: str | os.PathLike, output: str | os.PathLike, *, config: TrainConfig = TrainConfig(),
                init: str | os.PathLike | None = None, width: float = 1.0, calibration: str = "bayes",
                calibration_bins: int = 64, prior: str | Sequence[float] = "outside-test",
                normalisation: str = "dataset",
                progress: Callable[[float, float], None] | None = None,
                on_epoch: Callable[[dict], None] | None = None) -> TrainSummary:
    """Train, calibrate, evaluate and save a model.

    Parameters
    ----------
    dataset : path
        Training set written by ``lrnav-geo dataset`` (.npz).
    output : path
        Model file to write (.lrnav); written atomically at the end.
    config : TrainConfig
        Optimiser, epochs, batch, seed, device...
    init : path, optional
        A model file to start from (fine-tuning / resuming): its weights and normalisation are kept;
        its classes, bands, patch size and method must match the dataset.
    width : float
        Layer-width scale of a new network (ignored with ``init``).
    calibration : {"bayes", "cdf"}
    calibration_bins : int
    prior : str or sequence of float
        Bayes prior of the calibration (see :func:`geonav.pipeline.evaluate.resolve_prior`):
        ``"dataset"`` (class shares of all patterns: the labelled area), ``"outside-test"``,
        ``"split"`` (the calibration split's frequencies) or K probabilities.
    normalisation : {"dataset", "per-image"}
        ``dataset``: ``(pixel - mean) / std`` with the train split's band statistics, in the images'
        units; ``per-image``: every image standardised by its own valid pixels' band mean and std (at
        classification too), which removes brightness/contrast differences between images and areas.
    progress : callable(done, total), optional
        Training patterns done / planned.
    on_epoch : callable(dict), optional
        Per-epoch summary (see :func:`geonav.ml.train.train_network`).

    Returns
    -------
    TrainSummary

    Raises
    ------
    DatasetError
        Unreadable dataset or an empty train/test split.
    ModelFileError
        ``init`` is not a usable model or does not fit the dataset.
    InputError
        Bad settings, or an output folder that does not exist.
    """
    t0 = time.perf_counter()
    dataset = os.fspath(dataset)
    out_dir = os.path.dirname(os.path.abspath(os.fspath(output)))
    if not os.path.isdir(out_dir):
        raise InputError(f"{output}: output folder {out_dir} does not exist; create it first")
    ts = read_dataset(dataset)
    train, test, cal = ts.select("train"), ts.select("test"), ts.select("calibration")
    for name, part in (("train", train), ("test", test)):
        if len(part) == 0:
            raise DatasetError(f"{dataset} has no patterns in the {name} split; rebuild it with 'lrnav-geo "
                               f"dataset' and a non-zero share for that split")
    notes: list[str] = []
    if normalisation not in ("dataset", "per-image"):
        raise InputError(f"`normalisation` {normalisation!r} is unknown; use dataset or per-image")
    if init is not None:
        start = load_model(init)
        check_dataset_fit(start, class_names=ts.class_names, bands=ts.meta["bands"], patch_px=ts.patch_px,
                          method=ts.method, path=dataset)
        net, mean, std = start.net, start.mean, start.std
        normalisation = start.normalisation
        from geonav.pipeline.evaluate import check_dataset_range
        check_dataset_range(start, ts, path=dataset)
        notes.append(f"fine-tuned from {os.path.abspath(os.fspath(init))} (its normalisation kept)")
    else:
        c = ts.patches.shape[1]
        net = ReferenceCNN(architecture_for(c, len(ts.class_names), ts.patch_px, width=width))
        mean, std = ts.mean, ts.std
        if normalisation == "per-image":
            mean, std = np.zeros(c), np.ones(c)
    band_names = ts.meta.get("band_names")
    bundle = ModelBundle(net=net, class_names=ts.class_names, method=ts.method,
                         bands=tuple(int(b) for b in ts.meta["bands"]), mean=np.asarray(mean, dtype=np.float64),
                         std=np.asarray(std, dtype=np.float64), dtype=ts.dtype, value_range=ts.value_range,
                         gsd_m=ts.gsd_m, band_names=None if band_names is None else tuple(band_names),
                         normalisation=normalisation)
    from geonav.pipeline.evaluate import model_inputs
    log.info("training on %d patterns, early stop on %d, %s", len(train), len(test), config.optimizer)
    res = train_network(net, model_inputs(bundle, train), train.targets, model_inputs(bundle, test), test.targets,
                        mean=mean, std=std, config=config, init=init is None, progress=progress, on_epoch=on_epoch,
                        value_range=ts.value_range if normalisation == "dataset" else None)
    bundle.net = res.net.cpu().eval()
    pri = resolve_prior(prior, ts, source=dataset)
    try:
        bundle.calibration = calibrate_bundle(bundle, cal, method=calibration, bins=calibration_bins,
                                              device=config.device, source=dataset, prior=pri)
    except DatasetError as exc:
        if len(cal) and "never" not in str(exc):
            raise
        notes.append(f"not calibrated: {exc if len(cal) else 'the calibration split is empty'}")
        log.warning("model left uncalibrated: %s", notes[-1])
    ev = evaluate_bundle(bundle, test, split="test", device=config.device)
    seconds = time.perf_counter() - t0
    bundle.meta = {
        "training": {
            "config": config.to_dict(), "width": width, "normalisation": normalisation, "epochs_run": len(res.history),
            "best_epoch": res.best_epoch, "stopped_early": res.stopped_early,
            "patterns_per_s": res.patterns_per_s, "seconds": seconds, "history": res.history,
            "n_weights": bundle.net.n_weights(),
            "test": ev.to_dict(), "ece_after": None if ev.ece is None else [float(v) for v in ev.ece],
            "brier_after": None if ev.brier is None else [float(v) for v in ev.brier],
        },
        "dataset": {"path": os.path.abspath(dataset), "images": ts.meta.get("images"),
                    "seed": ts.meta.get("seed"), "split": ts.meta.get("split"),
                    "patterns": {"train": len(train), "test": len(test), "calibration": len(cal)},
                    "band_names": ts.meta.get("band_names")},
        "calibration": None if bundle.calibration is None else
        {"dataset": os.path.abspath(dataset), "split": "calibration", "method": calibration,
         "bins": calibration_bins, "patterns": len(cal),
         "prior_source": prior if isinstance(prior, str) else [float(v) for v in prior],
         "prior": [float(v) for v in bundle.calibration.prior], "exclusive": bundle.calibration.exclusive},
        "notes": notes,
    }
    save_model(output, bundle)
    log.info("wrote %s (%.0f s)", output, seconds)
    return TrainSummary(bundle=bundle, evaluation=ev, history=res.history, best_epoch=res.best_epoch,
                        stopped_early=res.stopped_early, patterns_per_s=res.patterns_per_s, seconds=seconds,
                        notes=notes)
