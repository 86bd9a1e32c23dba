"""Training loop of the context network on dense labels (chips), with early stopping on a validation region.

Data: ``S x S`` chips of pixels ``(N, C, S, S)`` (any real dtype; a memory map streams from disk) and
labels ``(N, S, S)`` uint8 (class index; :data:`IGNORE` for a valid pixel without a label, :data:`NODATA`
for an invalid pixel), each chip from image ``image_id[n]`` of area ``area_id[n]``; every image has its
own normalisation ``(pixel - mean[image]) / std[image]`` (its own band statistics for a per-image model,
the set's for a dataset-normalised one). Invalid pixels enter as 0 after normalisation.

One step: ``batch`` random ``crop_px`` crops of training chips, drawn **evenly over areas** (an area is
drawn uniformly, then one of its chips, then a crop offset) unless ``area_balance`` is off (chips drawn
uniformly), each given one of the 8 symmetries of the square (exact for nadir imagery: labels move
with the pixels) and a photometric change (:func:`geonav.ml.augment.photometric_transform`); loss:
cross-entropy over labelled pixels, class-weighted so every class weighs the same in total
(``loss="balanced"``; "sqrt" takes the square root of those weights, "plain" weighs pixels alike,
"focal" adds the focal term with gamma 2);
AdamW with a one-cycle learning rate (warm-up over the first 15 % of the planned steps, cosine decay to
1/100). After every epoch of ``steps_per_epoch`` steps the validation chips are classified whole and
their balanced accuracy (mean recall over classes, labelled pixels) decides early stopping (``patience``
epochs without a better one) and which weights are returned. Randomness comes only from
``numpy.random.Generator(seed)`` and a seeded ``torch.Generator``: two runs with the same seed and
threads give the same weights on one machine.
"""
from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from geonav.errors import InputError
from geonav.ml.augment import photometric_transform
from geonav.ml.context import ContextNet
from geonav.ml.device import resolve_device

__all__ = ["ChipTrainConfig", "ChipData", "ChipTrainResult", "train_context", "IGNORE", "NODATA",
           "chip_inputs", "predict_chips", "labelled_raw_outputs", "confusion", "balanced_accuracy"]

log = logging.getLogger(__name__)

IGNORE = 254  # a valid pixel without a label: not in the loss, not in the metrics
NODATA = 255  # an invalid pixel: not in the loss, enters the network as 0 (the mean colour)
LOSSES = ("balanced", "sqrt", "plain", "focal")


@dataclass(frozen=True)
class ChipTrainConfig:
    """Settings of :func:`train_context` (validated on creation); defaults chosen by measurement
    (docs/guide-training.md, "The context network")."""

    epochs: int = 25
    steps_per_epoch: int = 40
    batch: int = 8
    crop_px: int = 128
    lr: float = 3e-3
    weight_decay: float = 1e-4
    patience: int = 8
    seed: int = 0
    device: str = "auto"
    threads: int = 2
    augment: str = "dihedral"
    photometric: float = 0.3
    loss: str = "balanced"
    area_balance: bool = True
    time_budget_s: float | None = None
    scale: float = 0.0

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "batch", "patience", "threads"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"`{name}` {getattr(self, name)} must be >= 1, e.g. `{name}` "
                                 f"{getattr(ChipTrainConfig, name)}", param=name)
        if not self.lr > 0 or not self.weight_decay >= 0:
            raise InputError(f"need a learning rate > 0 and weight decay >= 0, got {self.lr}, {self.weight_decay}")
        if self.augment not in ("dihedral", "none"):
            raise InputError(f"augmentation {self.augment!r} is unknown; use dihedral or none", param="augment")
        if not 0 <= self.photometric < 1:
            raise InputError(f"`photometric` augmentation strength {self.photometric} must lie in [0, 1), e.g. 0.3",
                             param="photometric")
        if self.loss not in LOSSES:
            raise InputError(f"loss {self.loss!r} is unknown; use one of {', '.join(LOSSES)}", param="loss")
        if not 0 <= self.scale < 1:
            raise InputError(f"`scale` augmentation {self.scale} must lie in [0, 1), e.g. 0.25 (0 switches it off)",
                             param="scale")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise InputError(f"`time_budget_s` {self.time_budget_s} must be a positive number of seconds")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ChipData:
    """Chips of one split and how to normalise them (see the module docstring).

    ``pixels``, ``labels``, ``image_id`` and ``area_id`` may hold a whole chips file (memory maps);
    ``index`` then says which of its chips belong here (default: all)."""

    pixels: np.ndarray      # (M, C, S, S)
    labels: np.ndarray      # (M, S, S) uint8
    image_id: np.ndarray    # (M,) int
    area_id: np.ndarray     # (M,) int
    mean: np.ndarray        # (n_images, C) raw units
    std: np.ndarray         # (n_images, C)
    index: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.index is None:
            self.index = np.arange(int(self.labels.shape[0]))
        self.index = np.asarray(self.index, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.index.size)

    def chip(self, j: int) -> int:
        """The row of chip ``j`` (0-based within this split) in the arrays."""
        return int(self.index[j])


@dataclass
class ChipTrainResult:
    net: ContextNet
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    stopped_early: bool = False
    pixels_per_s: float = 0.0
    class_weights: list[float] = field(default_factory=list)
    start_score: float | None = None  # fine-tuning: the validation balanced accuracy of the initial weights


def chip_inputs(data: ChipData, idx: np.ndarray, r0: np.ndarray | None = None, c0: np.ndarray | None = None,
                size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normalised float32 inputs ``(B, C, s, s)`` and int64 labels ``(B, s, s)`` (-100 where not labelled)
    of chips ``idx`` (crops at ``r0, c0`` of side ``size``; whole chips by default)."""
    s_full = data.labels.shape[-1]
    size = size or s_full
    b = len(idx)
    c = data.pixels.shape[1]
    x = np.empty((b, c, size, size), np.float32)
    y = np.empty((b, size, size), np.int64)
    for j, pos in enumerate(idx):
        n = data.chip(int(pos))
        r, q = (0, 0) if r0 is None else (int(r0[j]), int(c0[j]))
        lab = np.asarray(data.labels[n, r:r + size, q:q + size])
        px = np.asarray(data.pixels[n, :, r:r + size, q:q + size], dtype=np.float32)
        img = int(data.image_id[n])
        xj = (px - data.mean[img][:, None, None].astype(np.float32)) / data.std[img][:, None, None].astype(np.float32)
        xj[:, lab == NODATA] = 0.0
        x[j] = xj
        y[j] = np.where(lab >= IGNORE, -100, lab.astype(np.int64))
    return x, y


def confusion(pred: np.ndarray, truth: np.ndarray, n_classes: int) -> np.ndarray:
    """``(K, K)`` counts (rows: truth, columns: prediction) over pixels whose truth is a class (>= 0)."""
    ok = truth >= 0
    return np.bincount(truth[ok].astype(np.int64) * n_classes + pred[ok].astype(np.int64),
                       minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def balanced_accuracy(conf: np.ndarray) -> float:
    """Mean recall over the classes present in ``conf``'s rows (NaN if none)."""
    rows = conf.sum(1)
    present = rows > 0
    if not present.any():
        return float("nan")
    return float(np.mean(np.diag(conf)[present] / rows[present]))


@torch.no_grad()
def predict_chips(net: ContextNet, data: ChipData, *, device: torch.device, batch: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``(logits (N, K, S, S) float32, labels (N, S, S) int64)`` of whole chips, eval mode."""
    was = net.training
    net.eval()
    outs, labs = [], []
    for i in range(0, len(data), batch):
        idx = np.arange(i, min(i + batch, len(data)))
        x, y = chip_inputs(data, idx)
        outs.append(net(torch.from_numpy(x).to(device)).float().cpu().numpy())
        labs.append(y)
    net.train(was)
    k = net.arch.n_classes
    if not outs:
        return np.empty((0, k) + data.labels.shape[1:], np.float32), np.empty((0,) + data.labels.shape[1:], np.int64)
    return np.concatenate(outs), np.concatenate(labs)


@torch.no_grad()
def labelled_raw_outputs(net: ContextNet, data: ChipData, *, device: str | torch.device = "auto",
                         batch: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Raw outputs ``(N, K)`` (:func:`geonav.ml.context.logits_to_raw`) and class indices ``(N,)`` of every
    labelled pixel of the chips, each chip classified whole (its edge acts as the image edge)."""
    from geonav.ml.context import logits_to_raw
    dev = resolve_device(device)
    was = net.training
    net.to(dev).eval()
    raws, labs = [], []
    for i in range(0, len(data), batch):
        x, y = chip_inputs(data, np.arange(i, min(i + batch, len(data))))
        raw = logits_to_raw(net(torch.from_numpy(x).to(dev))).cpu().numpy()
        ok = y >= 0
        raws.append(np.moveaxis(raw, 1, -1)[ok])
        labs.append(y[ok])
    net.cpu().train(was)
    k = net.arch.n_classes
    return (np.concatenate(raws).astype(np.float32) if raws else np.zeros((0, k), np.float32),
            np.concatenate(labs) if labs else np.zeros(0, np.int64))


def _class_weights(counts: np.ndarray, n_classes: int, mode: str) -> np.ndarray:
    """Loss weight per class from its labelled pixel count: ``1 / (K share)`` (balanced, focal), or 1."""
    counts = np.asarray(counts, dtype=np.float64)
    if mode == "plain" or counts.sum() == 0:
        return np.ones(n_classes)
    share = counts / counts.sum()
    w = np.where(share > 0, 1.0 / (n_classes * np.maximum(share, 1e-12)), 0.0)
    if mode == "sqrt":  # half-way between plain and balanced (in log weight)
        w = np.sqrt(w)
    return np.clip(w, 0.05, 20.0)


def train_context(net: ContextNet, train: ChipData, val: ChipData, *, config: ChipTrainConfig,
                  init: bool = True, progress: Callable[[float, float], None] | None = None,
                  on_epoch: Callable[[dict], None] | None = None) -> ChipTrainResult:
    """Train ``net`` in place on ``train`` chips, early-stopping on ``val``; return the best epoch's weights.

    Parameters
    ----------
    net : ContextNet
        Its weights are re-initialised from ``config.seed`` unless ``init=False`` (fine-tuning).
    train, val : ChipData
        Chips of the training and validation regions (never sharing a pixel).
    config : ChipTrainConfig
    progress : callable(done, total), optional
        Training steps done / planned.
    on_epoch : callable(dict), optional
        After every epoch: ``epoch, loss, val_balanced_accuracy, lr, seconds, pixels_per_s``.

    Raises
    ------
    InputError
        Chips that do not fit the network, an empty split, or a crop larger than the chips.

    Examples
    --------
    >>> import numpy as np
    >>> from geonav.ml.context import ContextArchitecture, ContextNet
    >>> rng = np.random.default_rng(0)
    >>> px = rng.integers(0, 255, (4, 3, 32, 32)).astype(np.uint8)
    >>> lab = (px.mean(1) > 127).astype(np.uint8)          # bright pixels are class 1
    >>> data = ChipData(px, lab, np.zeros(4, int), np.zeros(4, int), np.full((1, 3), 127.0), np.full((1, 3), 74.0))
    >>> net = ContextNet(ContextArchitecture(widths=(4, 8)))
    >>> res = train_context(net, data, data, config=ChipTrainConfig(epochs=2, steps_per_epoch=2, batch=2,
    ...                                                              crop_px=16, device="cpu", threads=1))
    >>> len(res.history), 0.0 <= res.history[-1]["val_balanced_accuracy"] <= 1.0
    (2, True)
    """
    cfg = config
    arch = net.arch
    for name, d in (("training", train), ("validation", val)):
        if len(d) == 0:
            raise InputError(f"the {name} split has no chips; rebuild the set with chips in every split")
        if d.pixels.ndim != 4 or d.pixels.shape[1] != arch.in_channels or d.labels.shape[1:] != d.pixels.shape[2:]:
            raise InputError(f"{name} chips of shape {d.pixels.shape} / labels {d.labels.shape} do not fit a network "
                             f"of {arch.in_channels} channel(s)")
    s = int(train.labels.shape[-1])
    crop = min(int(cfg.crop_px), s) // arch.down_px * arch.down_px
    if crop < arch.down_px:
        raise InputError(f"chips of {s} px are smaller than the network's coarsest level ({arch.down_px} px); "
                         f"build chips of at least {4 * arch.down_px} px")
    if val.labels.shape[-1] % arch.down_px:
        raise InputError(f"chips of {val.labels.shape[-1]} px must be a multiple of {arch.down_px} px")
    dev = resolve_device(cfg.device)
    if dev.type == "cpu":
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(int(cfg.seed))
    rng = np.random.default_rng(int(cfg.seed))
    gen = torch.Generator().manual_seed(int(cfg.seed) + 0x5EED)
    if init:
        _init(net, torch.Generator().manual_seed(int(cfg.seed)))
    net.to(dev).train()
    k = arch.n_classes
    counts = np.zeros(k, np.int64)
    labelled = np.zeros(len(train), bool)
    for j in range(len(train)):  # one chip at a time: a memory-mapped set is never read whole
        lab = np.asarray(train.labels[train.chip(j)])
        lab = lab[lab < IGNORE]
        labelled[j] = lab.size > 0
        counts += np.bincount(lab, minlength=k)[:k]
    weights = _class_weights(counts, k, cfg.loss)
    wt = torch.as_tensor(weights, dtype=torch.float32, device=dev)
    # chips worth drawing: those with a labelled pixel; grouped by area for area-balanced draws
    if not labelled.any():
        raise InputError("no training chip holds a labelled pixel; check the labels and `background`")
    chips = np.flatnonzero(labelled)
    areas = np.asarray(train.area_id)[train.index[chips]]
    by_area = [chips[areas == a] for a in np.unique(areas)]
    total = int(cfg.epochs) * int(cfg.steps_per_epoch)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=total, pct_start=0.15,
                                                div_factor=10.0, final_div_factor=10.0, anneal_strategy="cos")
    unit_a = torch.full((1, arch.in_channels, 1, 1), 0.2, device=dev)  # standardised -> about 0..1
    unit_b = torch.full((1, arch.in_channels, 1, 1), 0.5, device=dev)
    result = ChipTrainResult(net=net, class_weights=[float(v) for v in weights])
    best = -1.0
    best_state = copy.deepcopy(net.state_dict())
    if not init:  # fine-tuning: the weights it starts from are the ones to beat (never worse than the start)
        logits_v, labels_v = predict_chips(net, val, device=dev)
        best = balanced_accuracy(confusion(logits_v.argmax(1), labels_v, k))
        best = best if np.isfinite(best) else -1.0
        result.start_score = best
    bad = done = 0
    train_s = 0.0
    t_start = time.perf_counter()
    for epoch in range(1, int(cfg.epochs) + 1):
        t0 = time.perf_counter()
        running = 0.0
        for _ in range(int(cfg.steps_per_epoch)):
            if cfg.area_balance:
                pick = [by_area[a][rng.integers(len(by_area[a]))] for a in rng.integers(len(by_area), size=cfg.batch)]
            else:
                pick = list(chips[rng.integers(len(chips), size=cfg.batch)])
            r0 = rng.integers(0, s - crop + 1, size=cfg.batch)
            c0 = rng.integers(0, s - crop + 1, size=cfg.batch)
            x, y = chip_inputs(train, np.asarray(pick), r0, c0, crop)
            if cfg.augment == "dihedral":
                for j, t in enumerate(rng.integers(8, size=cfg.batch)):
                    x[j], y[j] = _dihedral(x[j], int(t)), _dihedral(y[j], int(t))
            xt = torch.from_numpy(x).to(dev)
            yt = torch.from_numpy(y).to(dev)
            if cfg.scale > 0:
                xt, yt = _rescale(xt, yt, rng.uniform(-1, 1, size=cfg.batch) * math.log1p(cfg.scale))
            if cfg.photometric > 0:
                invalid = (yt == -100)[:, None] & (xt == 0).all(1, keepdim=True)
                r = torch.rand((cfg.batch, 4 + arch.in_channels), generator=gen).to(dev) * 2 - 1
                noise = torch.randn(xt.shape, generator=gen).to(dev)
                xt = photometric_transform(xt, r, noise, cfg.photometric, unit_a, unit_b).masked_fill_(invalid, 0.0)
            logits = net(xt)
            if cfg.loss == "focal":
                ce = F.cross_entropy(logits, yt, reduction="none", ignore_index=-100)
                pt = torch.exp(-ce)
                wpix = wt[yt.clamp_min(0)] * (yt >= 0)
                loss = ((1 - pt) ** 2 * ce * wpix).sum() / wpix.sum().clamp_min(1.0)
            else:
                loss = F.cross_entropy(logits, yt, weight=wt, ignore_index=-100)
            if not torch.isfinite(loss):  # a crop without labelled pixels gives NaN: skip the step
                loss = None
            opt.zero_grad(set_to_none=True)
            if loss is not None:
                loss.backward()
                opt.step()
                running += float(loss.detach())
            sched.step()
            done += 1
            if progress is not None:
                progress(done, total)
        secs = time.perf_counter() - t0
        train_s += secs
        logits_v, labels_v = predict_chips(net, val, device=dev)
        conf = confusion(logits_v.argmax(1), labels_v, k)
        ba = balanced_accuracy(conf)
        rec = {"epoch": epoch, "loss": running / cfg.steps_per_epoch, "val_balanced_accuracy": ba,
               "lr": float(opt.param_groups[0]["lr"]), "seconds": secs,
               "pixels_per_s": cfg.steps_per_epoch * cfg.batch * crop * crop / max(secs, 1e-9)}
        result.history.append(rec)
        log.info("epoch %d: loss %.4f, validation balanced accuracy %.4f", epoch, rec["loss"], ba)
        if on_epoch is not None:
            on_epoch(rec)
        if np.isfinite(ba) and ba > best:
            best, bad, result.best_epoch = ba, 0, epoch
            best_state = copy.deepcopy(net.state_dict())
        else:
            bad += 1
        out_of_time = cfg.time_budget_s is not None and time.perf_counter() - t_start > cfg.time_budget_s
        if bad >= cfg.patience or out_of_time:
            result.stopped_early = epoch < cfg.epochs
            if progress is not None:
                progress(total, total)
            break
    net.load_state_dict(best_state)
    net.eval()
    result.pixels_per_s = done * cfg.batch * crop * crop / max(train_s, 1e-9) if done else 0.0
    return result


def _rescale(x: torch.Tensor, y: torch.Tensor, log_zoom: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Zoom every crop by ``exp(log_zoom[i])`` about its centre (bilinear pixels, nearest labels), keeping
    its size: a zoomed-in crop is cut to size, a zoomed-out one padded (pixels 0, labels not counted)."""
    b, c, h, w = x.shape
    xo, yo = torch.zeros_like(x), torch.full_like(y, -100)
    for i in range(b):
        z = float(np.exp(log_zoom[i]))
        n = max(8, int(round(h * z)))
        xi = F.interpolate(x[i:i + 1], size=(n, n), mode="bilinear", align_corners=False)
        yi = F.interpolate(y[i:i + 1, None].float(), size=(n, n), mode="nearest")[:, 0].long()
        if n >= h:
            o = (n - h) // 2
            xo[i], yo[i] = xi[0, :, o:o + h, o:o + w], yi[0, o:o + h, o:o + w]
        else:
            o = (h - n) // 2
            xo[i, :, o:o + n, o:o + n], yo[i, o:o + n, o:o + n] = xi[0], yi[0]
    return xo, yo


def _dihedral(a: np.ndarray, k: int) -> np.ndarray:
    """Symmetry ``k`` (0..7) of the square on the last two axes: ``k % 4`` quarter turns, then a flip if k >= 4."""
    b = np.rot90(a, k % 4, axes=(-2, -1))
    if k >= 4:
        b = b[..., ::-1]
    return np.ascontiguousarray(b)


def _init(net: ContextNet, gen: torch.Generator) -> None:
    """He (Kaiming) normal initialisation of the convolutions from ``gen``; batch norm at (1, 0)."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                fan_in = m.weight[0].numel() if isinstance(m, torch.nn.Conv2d) else m.weight.shape[0] * 4
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen) * math.sqrt(2.0 / fan_in))
                if m.bias is not None:
                    m.bias.zero_()
            elif isinstance(m, torch.nn.BatchNorm2d):
                m.weight.fill_(1.0)
                m.bias.zero_()
                m.reset_running_stats()
