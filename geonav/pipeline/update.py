"""``update``: a model + new labels on an image -> a fine-tuned, recalibrated model and an updated memory.

Chain: :func:`geonav.io.modelfile.load_model`; :func:`geonav.pipeline.dataset.build_dataset` on the image
and its labels (the options of ``dataset``; the model's method, patch size and bands) with spatially
disjoint train / test / calibration parts; the pattern memory (:mod:`geonav.core.memory`, file
:mod:`geonav.io.memoryfile`), refused when it belongs to another model; :func:`finetune_bundle`
(the fine-tuning of ``train`` from an initial model, :func:`geonav.ml.train.train_network` with the weights kept) on the
new train patterns plus a balanced draw from the memory (old knowledge, so nothing is forgotten);
recalibration on the new calibration part; rates before and after on the new labels' test part and on
the memory; :func:`geonav.io.modelfile.save_model` and :func:`geonav.io.memoryfile.save_memory`.

Class names: labels may name only classes of the model. A Method B model's classes are exclusive, so
a pattern of one class is a -1 for every other (a label file with fewer classes is fine); a Method A
model needs labels for all its classes (absence is not known otherwise). ``add_classes=True`` adds the
labels' other classes to the network as new outputs (old outputs keep their weights).
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from geonav.core.memory import PatternMemory, model_fingerprint
from geonav.errors import ClassNameError, DatasetError, InputError
from geonav.io.datasetfile import TrainingSet
from geonav.ml.bundle import ModelBundle
from geonav.ml.train import TrainConfig

__all__ = ["UpdateConfig", "UpdateSummary", "update_model", "finetune_bundle", "bundle_fingerprint_for_memory",
           "rates", "part_of"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class UpdateConfig:
    """Settings of one update.

    ``per_class``: memory patterns drawn per class group for training (balanced);
    ``short_per_class`` / ``long_per_class``: capacities of a new memory; ``add_classes``: accept label
    classes the model lacks (added as outputs); ``train``: the fine-tuning settings (epochs, optimiser...).
    """

    per_class: int = 300
    short_per_class: int = 500
    long_per_class: int = 500
    add_classes: bool = False
    calibration: str = "bayes"
    calibration_bins: int = 64
    train: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=3, optimizer="adam", patience=2,
                                                                   photometric=0.0))  # same-area fine-tuning

    def __post_init__(self) -> None:
        if int(self.per_class) < 1:
            raise InputError(f"per_class = {self.per_class}; draw at least 1 memory pattern per class")
        if int(self.short_per_class) < 1 or int(self.long_per_class) < 0:
            raise InputError(f"memory sizes short_per_class = {self.short_per_class} (>= 1) and long_per_class = "
                             f"{self.long_per_class} (>= 0) are not valid")


@dataclass
class UpdateSummary:
    """What :func:`update_model` did; ``rates`` holds ``{"new_labels"|"memory": {"before", "after"}}``."""

    bundle: ModelBundle
    memory: PatternMemory
    rates: dict
    patterns: dict
    added_classes: tuple[str, ...]
    notes: list[str]
    seconds: float
    output: str
    memory_path: str | None


def bundle_fingerprint_for_memory(bundle: ModelBundle) -> str:
    """The memory fingerprint of a model (see :func:`geonav.core.memory.model_fingerprint`)."""
    return model_fingerprint(class_names=bundle.class_names, method=bundle.method, bands=bundle.bands,
                             patch_px=bundle.patch_px, mean=bundle.mean, std=bundle.std)


def part_of(patches: np.ndarray, targets: np.ndarray, bundle: ModelBundle) -> TrainingSet:
    """Patterns as a :class:`TrainingSet` part (what the evaluation and calibration functions take)."""
    n = patches.shape[0]
    z = np.zeros(n, np.int32)
    return TrainingSet(patches=patches, targets=np.asarray(targets, np.float32), rows=z, cols=z,
                       x=np.zeros(n), y=np.zeros(n), image_id=z, split=np.zeros(n, np.int8),
                       meta={"class_names": list(bundle.class_names), "method": bundle.method,
                             "patch_px": bundle.patch_px})


def rates(bundle: ModelBundle, patches: np.ndarray, targets: np.ndarray, *, device: str = "auto") -> dict | None:
    """Per-class rate, combined rate and balanced accuracy of ``bundle`` on patterns (None if none)."""
    if patches.shape[0] == 0:
        return None
    from geonav.core.metrics import classification_report
    from geonav.ml.evaluate import raw_outputs
    raw = raw_outputs(bundle.net, patches, mean=bundle.mean, std=bundle.std, device=device)
    rep = classification_report(raw, targets, class_names=bundle.class_names, method=bundle.method)
    return {"patterns": int(patches.shape[0]), "rate": {c: float(v) for c, v in zip(bundle.class_names, rep.rate)},
            "combined_rate": float(rep.combined_rate), "balanced_accuracy": float(rep.balanced_accuracy)}


def finetune_bundle(bundle: ModelBundle, train_x: np.ndarray, train_t: np.ndarray, stop_x: np.ndarray,
                    stop_t: np.ndarray, *, config: TrainConfig, calib_x: np.ndarray | None = None,
                    calib_t: np.ndarray | None = None, calibration: str = "bayes", bins: int = 64,
                    prior: np.ndarray | None = None, timings: dict | None = None) -> tuple[ModelBundle, list[str]]:
    """Fine-tune a copy of ``bundle`` (weights and normalisation kept) and recalibrate it.

    ``stop_x/stop_t`` drive early stopping (the best epoch is kept, never worse than the start on
    them); ``calib_x/calib_t`` refit the calibration (skipped, with a note, when a class is never
    present or never absent there: the old calibration is kept). ``timings``, if given, receives
    ``train_s`` and ``calibrate_s``.

    Returns
    -------
    (bundle, notes)
    """
    from geonav.ml.finetune import copy_net
    from geonav.ml.train import train_network
    from geonav.pipeline.evaluate import calibrate_bundle

    notes: list[str] = []
    t0 = time.perf_counter()
    net = copy_net(bundle.net)
    res = train_network(net, train_x, train_t, stop_x, stop_t, mean=bundle.mean, std=bundle.std, config=config,
                        init=False)
    new = dataclasses.replace(bundle, net=res.net.cpu().eval(), meta=dict(bundle.meta))
    t1 = time.perf_counter()
    if calib_x is not None and calib_x.shape[0]:
        try:
            new.calibration = calibrate_bundle(new, part_of(calib_x, calib_t, new), method=calibration, bins=bins,
                                               device=config.device, source="the update's calibration patterns",
                                               prior=prior)
        except DatasetError as exc:
            notes.append(f"calibration kept from the previous model: {exc}")
    else:
        notes.append("calibration kept from the previous model: no calibration patterns")
    if timings is not None:
        timings["train_s"] = t1 - t0
        timings["calibrate_s"] = time.perf_counter() - t1
    return new, notes


def _labels_outside(image, labels, opts, raster_crs) -> list[str]:
    """Notes on vector label features lying wholly outside the image (a labels file may cover several
    images; those features are not used, and the report says so). Labels of which *none* overlaps the
    image are refused by :func:`geonav.io.vectors.read_labels` (``ExtentError``)."""
    import shapely
    from geonav.io.rasters import open_raster
    from geonav.io.vectors import read_labels
    from geonav.pipeline.dataset import is_mask_file

    if labels is not None and is_mask_file(labels):
        return []
    with open_raster(image, crs=raster_crs) as src:
        grid = src.grid
    ls = read_labels(grid, path=labels, class_field=opts.class_field, classes=opts.classes,
                     label_files=opts.label_files, buffer_m=opts.buffer_m, buffer_field=opts.buffer_field,
                     labels_crs=opts.labels_crs)
    box = shapely.box(*grid.bounds)
    notes = []
    for name, geoms in zip(ls.class_names, ls.geometries):
        if geoms.size:
            out = int((~shapely.intersects(geoms, box)).sum())
            if out:
                notes.append(f"{out} of {geoms.size} {name!r} label feature(s) lie outside {image} and were not used")
    return notes


def _map_targets(t: np.ndarray, names: Sequence[str], model_names: Sequence[str], method: str) -> np.ndarray:
    out = -np.ones((t.shape[0], len(model_names)), np.float32)
    for i, n in enumerate(names):
        out[:, list(model_names).index(n)] = t[:, i]
    return out


def update_model(model: str | os.PathLike, image: str | os.PathLike, labels: str | os.PathLike | None, opts,
                 output: str | os.PathLike, *, memory: str | os.PathLike | None = None,
                 memory_out: str | os.PathLike | None = None, config: UpdateConfig = UpdateConfig(),
                 count: int = 4000, split: str = "blocks:64", background: str | None = None,
                 raster_crs: str | None = None, seed: int = 0,
                 progress: Callable[[float, float], None] | None = None) -> UpdateSummary:
    """Fine-tune ``model`` on new labels of ``image``; keep a memory; recalibrate; report rates.

    Parameters
    ----------
    model : path
        The ``.lrnav`` model to start from (not modified).
    image, labels : path
        The image and its labels (vector file or masks GeoTIFF; None with ``opts.label_files``).
    opts : ClassOptions
        The class options of ``dataset`` (``class_field``, ``classes``, ``label_files``...).
    output : path
        The new model file.
    memory : path, optional
        A memory file of this model's lineage (created if it does not exist); written back to
        ``memory_out`` (default: the same path) with the new patterns.
    config : UpdateConfig
    count : int
        Patterns to cut from the new labels (all parts together).
    split : str
        How the new labels are split into train / test / calibration (see the ``split`` of a dataset).
    background : str, optional
        Method B: the class of centres no label covers (as the ``background`` of a dataset).

    Raises
    ------
    ClassNameError
        Label classes the model lacks (unless ``config.add_classes``), or a Method A model whose labels
        leave out some of its classes.
    ExtentError
        Labels outside the image (none of them overlaps it; features partly outside are reported in
        the notes).
    MemoryFileError
        A memory file of another model.
    ModelFileError, InputError, DatasetError
    """
    from geonav.core.splits import SplitSpec
    from geonav.io.memoryfile import load_memory, save_memory
    from geonav.ml.bundle import load_model, save_model
    from geonav.pipeline.dataset import DatasetConfig, ImagePair, build_dataset

    t0 = time.perf_counter()
    output = os.fspath(output)
    if not os.path.isdir(os.path.dirname(os.path.abspath(output))):
        raise InputError(f"{output}: output folder does not exist; create it first")
    bundle = load_model(model)
    from geonav.pipeline.classify import is_context
    from geonav.pipeline.update_context import ContextUpdateConfig, check_memory_architecture, update_context_model
    if is_context(bundle):  # the context network learns from chips and keeps a memory of chips
        ccfg = ContextUpdateConfig(seed=seed, device=config.train.device, threads=config.train.threads,
                                   calibration=config.calibration, calibration_bins=config.calibration_bins,
                                   epochs=config.train.epochs)
        return update_context_model(bundle, os.fspath(model), image, labels, opts, output, memory=memory,
                                    memory_out=memory_out, config=ccfg, background=background,
                                    raster_crs=raster_crs, add_classes=config.add_classes)
    fp = bundle_fingerprint_for_memory(bundle)
    mem: PatternMemory | None = None
    if memory is not None and os.path.exists(memory):
        check_memory_architecture(load_memory(memory), context=False, path=os.fspath(memory), model=os.fspath(model))
        mem = load_memory(memory, fingerprint=fp, model=os.fspath(model))
    cfg = DatasetConfig(method=bundle.method, count=count, split=SplitSpec.parse(split), seed=seed,
                        patch_px=bundle.patch_px, background=background if bundle.method == "B" else None,
                        bands=",".join(str(b) for b in bundle.bands), raster_crs=raster_crs)
    outside = _labels_outside(image, labels, opts, raster_crs)
    build = build_dataset([ImagePair(os.fspath(image), None if labels is None else os.fspath(labels))], opts, cfg)
    ts = build.training_set
    names = ts.class_names
    extra = tuple(n for n in names if n not in bundle.class_names)
    if extra and not config.add_classes:
        raise ClassNameError(f"the labels name class(es) {list(extra)} that {model} does not have (it has "
                             f"{list(bundle.class_names)}); fix the class names, or add them as new classes "
                             "with add_classes")
    notes: list[str] = outside + list(ts.meta.get("counts", {}).get("notes", []))
    added: tuple[str, ...] = ()
    if extra:
        from geonav.ml.finetune import with_more_classes
        added = extra
        new_names = tuple(bundle.class_names) + extra
        bundle = dataclasses.replace(bundle, net=with_more_classes(bundle.net, len(new_names), seed=seed),
                                     class_names=new_names, calibration=None)
        notes.append(f"added class(es) {list(extra)} as new outputs")
        if mem is not None:
            mem = mem.with_classes(new_names, bundle_fingerprint_for_memory(bundle))
    missing = [n for n in bundle.class_names if n not in names]
    if missing and bundle.method == "A":
        raise ClassNameError(f"{model} is a Method A (presence) model with classes {list(bundle.class_names)}; "
                             f"the labels leave out {missing}, so their absence is unknown; give labels for every class")
    fp = bundle_fingerprint_for_memory(bundle)
    if mem is None:
        mem = PatternMemory.empty(class_names=bundle.class_names, method=bundle.method, fingerprint=fp,
                                  channels=len(bundle.bands), patch_px=bundle.patch_px,
                                  short_per_class=config.short_per_class, long_per_class=config.long_per_class)
    targets = _map_targets(ts.targets, names, bundle.class_names, bundle.method)
    parts = {s: np.flatnonzero(ts.split == code) for s, code in (("train", 0), ("test", 1), ("calibration", 2))}
    for s in ("train", "test"):
        if parts[s].size == 0:
            raise DatasetError(f"the labels of {image} gave no {s} patterns (split {split!r}); label a larger area "
                               "or use a finer split, e.g. blocks:32")
    rng = np.random.default_rng(seed)
    old_x, old_t, _ = mem.contents()
    dev = config.train.device
    before = {"new_labels": rates(bundle, ts.patches[parts["test"]], targets[parts["test"]], device=dev),
              "memory": rates(bundle, old_x, old_t, device=dev)}
    mx, mt = mem.balanced_sample(config.per_class, rng) if len(mem) else (old_x[:0], old_t[:0])
    train_x = np.concatenate([ts.patches[parts["train"]], mx])
    train_t = np.concatenate([targets[parts["train"]], mt])
    new_bundle, fnotes = finetune_bundle(bundle, train_x, train_t, ts.patches[parts["test"]], targets[parts["test"]],
                                         config=config.train, calib_x=ts.patches[parts["calibration"]],
                                         calib_t=targets[parts["calibration"]], calibration=config.calibration,
                                         bins=config.calibration_bins)
    notes += fnotes
    if new_bundle.calibration is None:
        notes.append("the model is uncalibrated (new classes and no usable calibration patterns)")
    after = {"new_labels": rates(new_bundle, ts.patches[parts["test"]], targets[parts["test"]], device=dev),
             "memory": rates(new_bundle, old_x, old_t, device=dev)}
    cycle = int(mem.meta.get("updates", 0)) + 1
    mem.add(ts.patches[parts["train"]], targets[parts["train"]], cycle=cycle, rng=rng)
    mem.meta["updates"] = cycle
    mem.fingerprint = fp
    history = list(new_bundle.meta.get("updates", []))
    history.append({"image": os.path.abspath(os.fspath(image)), "labels": None if labels is None else
                    os.path.abspath(os.fspath(labels)), "patterns": {k: int(v.size) for k, v in parts.items()},
                    "memory_patterns": int(mx.shape[0]), "added_classes": list(added),
                    "rates": {"before": before, "after": after}, "config": config.train.to_dict()})
    new_bundle.meta["updates"] = history
    save_model(output, new_bundle)
    mem_path = os.fspath(memory_out if memory_out is not None else memory) if (memory or memory_out) else None
    if mem_path is not None:
        save_memory(mem_path, mem)
    rate_doc = {k: {"before": before[k], "after": after[k]} for k in ("new_labels", "memory")}
    return UpdateSummary(new_bundle, mem, rate_doc, {**{k: int(v.size) for k, v in parts.items()},
                                                     "memory_drawn": int(mx.shape[0])},
                         added, notes, time.perf_counter() - t0, output, mem_path)
