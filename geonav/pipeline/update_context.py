"""Fine-tuning the context network from new labels (``update``, ``simulate``), with a memory of chips.

The context network learns from chips (:mod:`geonav.core.chips`), so its memory keeps chips, not patches:
a :class:`~geonav.core.memory.PatternMemory` whose "patterns" are ``(C + 1, S, S)`` uint8 arrays, the C
bands of a chip **standardised** as the model reads them (``z = (pixel - mean) / std`` of its image, or of
the model's training set for a dataset-normalised model; stored as ``round(32 z + 128)``, clipped to
0..255: a 1/32 standard-deviation step, +-4 standard deviations) and its labels as the last channel.
Standardised chips of different images then train together whatever each image's own statistics were.
Chips are grouped by presence (the first class a chip holds), so every class keeps its share of the
memory. The memory records ``architecture = context`` and a fingerprint of the model's classes, bands,
chip size and normalisation; a memory of the reference network (patches) is refused by name, and the
other way round.

:func:`finetune_context` fine-tunes a copy of a model on chips (early stopping on held-out chips, never
worse than the start on them) and recalibrates it; :func:`update_context_model` is ``update`` for a
context model: chips of the new labels (split into training, validation, test and calibration chips that
never share a pixel), plus a balanced draw from the memory.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time

import numpy as np

from geonav.core.chips import IGNORE, NODATA
from geonav.core.memory import PatternMemory, model_fingerprint
from geonav.errors import ClassNameError, DatasetError, InputError, MemoryFileError

__all__ = ["CHIP_MEMORY_PX", "chip_memory_fingerprint", "empty_chip_memory", "standardise_chips", "pack_chips",
           "unpack_chips", "finetune_context", "chip_rates", "update_context_model", "check_memory_architecture",
           "ContextUpdateConfig"]

log = logging.getLogger(__name__)

#: side of the chips a context model's memory keeps
CHIP_MEMORY_PX = 128
Z_SCALE, Z_OFFSET = 32.0, 128.0


@dataclasses.dataclass(frozen=True)
class ContextUpdateConfig:
    """Settings of one context-network update (the memory holds chips: a few dozen per class group)."""

    per_class: int = 12
    short_per_class: int = 40
    long_per_class: int = 40
    chip_px: int = CHIP_MEMORY_PX
    calibration: str = "bayes"
    calibration_bins: int = 64
    epochs: int = 3
    steps_per_epoch: int = 15
    lr: float = 1e-3
    seed: int = 0
    device: str = "auto"
    threads: int = 2

    def train_config(self):
        from geonav.ml.train_chips import ChipTrainConfig
        return ChipTrainConfig(epochs=self.epochs, steps_per_epoch=self.steps_per_epoch, lr=self.lr, patience=3,
                               photometric=0.0, seed=self.seed, device=self.device, threads=self.threads,
                               crop_px=min(128, self.chip_px))


def chip_memory_fingerprint(bundle, chip_px: int = CHIP_MEMORY_PX) -> str:
    """What a context model shares with the models fine-tuned from it (not the weights)."""
    return model_fingerprint(class_names=bundle.class_names, method="CHIPS", bands=bundle.bands, patch_px=chip_px,
                             mean=bundle.mean, std=bundle.std)


def empty_chip_memory(bundle, *, chip_px: int = CHIP_MEMORY_PX, short_per_class: int = 40,
                      long_per_class: int = 40) -> PatternMemory:
    mem = PatternMemory.empty(class_names=bundle.class_names, method="A", fingerprint=chip_memory_fingerprint(bundle, chip_px),
                              channels=len(bundle.bands) + 1, patch_px=chip_px, short_per_class=short_per_class,
                              long_per_class=long_per_class)
    mem.meta["architecture"] = "context"
    return mem


def check_memory_architecture(memory: PatternMemory, *, context: bool, path: str, model: str) -> None:
    """Refuse a memory written for the other architecture, naming it.

    Raises
    ------
    MemoryFileError
    """
    is_ctx = memory.meta.get("architecture") == "context"
    if is_ctx != context:
        other = "the context network (chips)" if is_ctx else "the reference network (patches)"
        this = "a context network" if context else "the reference network"
        raise MemoryFileError(f"{path} was written by {other}, but {model} is {this}; give the memory file kept with "
                              f"{model}, or leave it out to start a new one")


def standardise_chips(pixels: np.ndarray, mean: np.ndarray, std: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``(N, C, S, S)`` pixels as uint8 standardised codes (module docstring); NODATA pixels hold the mean (128).

    ``mean``, ``std``: ``(N, C)`` per chip (its image's, or the model's)."""
    z = (pixels.astype(np.float32) - mean[:, :, None, None].astype(np.float32)) / \
        np.maximum(std[:, :, None, None].astype(np.float32), 1e-6)
    u = np.clip(np.rint(z * Z_SCALE + Z_OFFSET), 0, 255).astype(np.uint8)
    u[np.broadcast_to((labels == NODATA)[:, None], u.shape)] = int(Z_OFFSET)
    return u


def pack_chips(codes: np.ndarray, labels: np.ndarray, n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Memory patterns ``(N, C + 1, S, S)`` and presence targets ``(N, K)`` of standardised chips."""
    patterns = np.concatenate([codes, labels[:, None]], axis=1)
    present = np.stack([(labels == k).any(axis=(1, 2)) for k in range(n_classes)], axis=1)
    return patterns, np.where(present, 1.0, -1.0).astype(np.float32)


def unpack_chips(patterns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(patterns[:, :-1]), np.ascontiguousarray(patterns[:, -1])


def _data(codes: np.ndarray, labels: np.ndarray):
    from geonav.ml.train_chips import ChipData
    n, c = codes.shape[0], codes.shape[1]
    return ChipData(codes, labels, np.zeros(n, np.int64), np.zeros(n, np.int64), np.full((1, c), Z_OFFSET),
                    np.full((1, c), Z_SCALE))


def chip_rates(bundle, codes: np.ndarray, labels: np.ndarray, *, device: str = "auto") -> dict | None:
    """Pixel balanced accuracy and per-class recall of ``bundle`` on standardised chips (None if no label)."""
    from geonav.ml.train_chips import balanced_accuracy, confusion, labelled_raw_outputs
    if codes.shape[0] == 0 or not (labels < IGNORE).any():
        return None
    raw, y = labelled_raw_outputs(bundle.net, _data(codes, labels), device=device)
    conf = confusion(raw.argmax(1), y, bundle.n_classes)
    rows = conf.sum(1)
    return {"pixels": int(y.size), "balanced_accuracy": balanced_accuracy(conf),
            "recall": {n: (float(conf[k, k] / rows[k]) if rows[k] else None) for k, n in enumerate(bundle.class_names)}}


def finetune_context(bundle, train: tuple[np.ndarray, np.ndarray], stop: tuple[np.ndarray, np.ndarray], *,
                     config: ContextUpdateConfig, calib: tuple[np.ndarray, np.ndarray] | None = None,
                     prior: np.ndarray | None = None, timings: dict | None = None):
    """Fine-tune a copy of a context model on standardised chips and recalibrate it.

    ``stop`` chips drive early stopping (the start's weights are kept unless an epoch beats them there);
    ``calib`` chips refit the calibration (kept from the previous model, with a note, when a class is
    never present or never absent in them). Returns ``(bundle, notes)``.
    """
    from geonav.core.calibration import fit_calibration
    from geonav.ml.finetune import copy_net
    from geonav.ml.train_chips import labelled_raw_outputs, train_context
    notes: list[str] = []
    t0 = time.perf_counter()
    net = copy_net(bundle.net)
    res = train_context(net, _data(*train), _data(*stop), config=config.train_config(), init=False)
    new = dataclasses.replace(bundle, net=res.net.cpu().eval(), meta=dict(bundle.meta))
    if res.best_epoch == 0:
        notes.append("no epoch beat the starting weights on the held-out chips: the weights are kept")
    t1 = time.perf_counter()
    if calib is not None and calib[0].shape[0]:
        raw, y = labelled_raw_outputs(new.net, _data(*calib), device=config.device)
        t = np.where(np.arange(new.n_classes)[None] == y[:, None], 1.0, -1.0)
        present = (t > 0).sum(0)
        if y.size and np.all((present > 0) & (present < y.size)):
            new.calibration = fit_calibration(raw, t, method=config.calibration, bins=config.calibration_bins,
                                              prior=prior, exclusive=True)
        else:
            notes.append("calibration kept from the previous model: a class is never present or never absent in "
                         "the calibration chips")
    else:
        notes.append("calibration kept from the previous model: no calibration chips")
    if timings is not None:
        timings["train_s"] = t1 - t0
        timings["calibrate_s"] = time.perf_counter() - t1
    return new, notes


def update_context_model(bundle, model: str, image, labels, opts, output: str, *, memory=None, memory_out=None,
                         config: ContextUpdateConfig = ContextUpdateConfig(), background: str | None = None,
                         raster_crs: str | None = None, add_classes: bool = False):
    """``update`` for a context model (see the module docstring); returns an
    :class:`~geonav.pipeline.update.UpdateSummary` (``patterns`` counts chips).

    Raises
    ------
    ClassNameError, MemoryFileError, DatasetError, InputError
    """
    from geonav.core.splits import SplitSpec
    from geonav.io.chipfile import read_chips
    from geonav.io.memoryfile import load_memory, save_memory
    from geonav.ml.bundle import save_model
    from geonav.pipeline.chips import ChipsConfig, make_chips
    from geonav.pipeline.dataset import ImagePair
    from geonav.pipeline.update import UpdateSummary

    t0 = time.perf_counter()
    if add_classes:
        raise InputError("adding classes is not available for the context network; train a new model on chips "
                         "with every class ('lrnav-geo dataset' with `method` chips, then 'lrnav-geo train')",
                         param="add_classes")
    s = int(config.chip_px)
    mem: PatternMemory | None = None
    if memory is not None and os.path.exists(memory):
        mem = load_memory(memory)
        check_memory_architecture(mem, context=True, path=os.fspath(memory), model=os.fspath(model))
        if mem.fingerprint != chip_memory_fingerprint(bundle, s):
            raise MemoryFileError(f"{memory} belongs to another model (classes {list(mem.class_names)}); use the "
                                  f"memory file kept with {model}, or leave it out to start a new one")
    from geonav.io.manifest import scratch_folder
    with scratch_folder() as tmp:
        path = os.path.join(tmp, "new.lrchips")
        cfg = ChipsConfig(chip_px=s, split=SplitSpec("blocks", split_block_px=s, test_share=0.3, calibration_share=0.2),
                          validation_share=0.2, seed=config.seed, background=background, gsd_m=bundle.gsd_m,
                          bands=",".join(str(b) for b in bundle.bands), raster_crs=raster_crs, min_labelled=0.02)
        build = make_chips([ImagePair(os.fspath(image), None if labels is None else os.fspath(labels))], opts, cfg, path)
        cs = read_chips(path)
        names = cs.class_names
        extra = [n for n in names if n not in bundle.class_names]
        if extra:
            raise ClassNameError(f"the labels name class(es) {extra} that {model} does not have (it has "
                                 f"{list(bundle.class_names)}); fix the class names (or `background`)")
        lab = np.asarray(cs.labels)
        remap = np.full(256, IGNORE, np.uint8)
        remap[IGNORE], remap[NODATA] = IGNORE, NODATA
        for k, n in enumerate(names):
            remap[k] = bundle.class_names.index(n)
        lab = remap[lab]
        im = cs.meta["images"][0]
        if bundle.normalisation == "per-image":
            mean, std = np.asarray(im["mean"], np.float64), np.asarray(im["std"], np.float64)
        else:
            mean, std = np.asarray(bundle.mean, np.float64), np.asarray(bundle.std, np.float64)
        n = len(cs)
        codes = standardise_chips(np.asarray(cs.pixels), np.tile(mean, (n, 1)), np.tile(std, (n, 1)), lab)
        split = np.asarray(cs.split)
        notes = list(build.notes)
    parts = {name: np.flatnonzero(split == code) for name, code in (("train", 0), ("test", 1), ("calibration", 2),
                                                                      ("validation", 3))}
    for name in ("train", "validation"):
        if parts[name].size == 0:
            raise DatasetError(f"the labels of {image} gave no {name} chips of {s} px; label a larger area")
    if parts["test"].size == 0:
        notes.append("no test chips: the rates before and after are on the validation chips")
        parts["test"] = parts["validation"]
    if mem is None:
        mem = empty_chip_memory(bundle, chip_px=s, short_per_class=config.short_per_class,
                                long_per_class=config.long_per_class)
    rng = np.random.default_rng(config.seed)
    old, _, _ = mem.contents()
    old_codes, old_lab = unpack_chips(old) if len(mem) else (codes[:0], lab[:0])
    dev = config.device
    before = {"new_labels": chip_rates(bundle, codes[parts["test"]], lab[parts["test"]], device=dev),
              "memory": chip_rates(bundle, old_codes, old_lab, device=dev)}
    mx, _ = mem.balanced_sample(config.per_class, rng) if len(mem) else (old[:0], None)
    mcodes, mlab = unpack_chips(mx) if len(mx) else (codes[:0], lab[:0])
    tr = parts["train"]
    new, fnotes = finetune_context(bundle, (np.concatenate([codes[tr], mcodes]), np.concatenate([lab[tr], mlab])),
                                   (codes[parts["validation"]], lab[parts["validation"]]), config=config,
                                   calib=(codes[parts["calibration"]], lab[parts["calibration"]]))
    notes += fnotes
    after = {"new_labels": chip_rates(new, codes[parts["test"]], lab[parts["test"]], device=dev),
             "memory": chip_rates(new, old_codes, old_lab, device=dev)}
    cycle = int(mem.meta.get("updates", 0)) + 1
    pat, tgt = pack_chips(codes[tr], lab[tr], bundle.n_classes)
    mem.add(pat, tgt, cycle=cycle, rng=rng)
    mem.meta["updates"] = cycle
    history = list(new.meta.get("updates", []))
    history.append({"image": os.path.abspath(os.fspath(image)), "labels": None if labels is None else
                    os.path.abspath(os.fspath(labels)), "chips": {k: int(v.size) for k, v in parts.items()},
                    "memory_chips": int(mx.shape[0]), "rates": {"before": before, "after": after},
                    "config": dataclasses.asdict(config)})
    new.meta["updates"] = history
    save_model(output, new)
    mem_path = os.fspath(memory_out if memory_out is not None else memory) if (memory or memory_out) else None
    if mem_path is not None:
        save_memory(mem_path, mem)
    rate_doc = {k: {"before": before[k], "after": after[k]} for k in ("new_labels", "memory")}
    return UpdateSummary(new, mem, rate_doc, {**{k: int(v.size) for k, v in parts.items()},
                                              "memory_drawn": int(mx.shape[0])}, (), notes,
                         time.perf_counter() - t0, output, mem_path)
