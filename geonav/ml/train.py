"""Training loop of the reference CNN: MSE against +-1 targets, SDLM / Adam / SGD, early stopping.

Inputs are uint8 patches ``(N, C, P, P)``, normalised ``(pixel - mean) / std`` with the training
split's per-band statistics once up front (a float32 copy; beyond ``MAX_FLOAT_COPY_BYTES`` each batch
is normalised on the fly instead); each mini-batch is an ``index_select`` of a seeded per-epoch
permutation (several times cheaper than advanced indexing ``x[idx]`` for these small rows). The loss is the per-pattern
``1/2 * sum_k (y_k - t_k)^2`` averaged over the batch. The learning rate is multiplied by
``lr_decay`` after every epoch. SDLM (default) re-estimates the diagonal Hessian on
``hessian_patterns`` random training patterns before each epoch. After every epoch the test split's
loss and combined rate are measured; training stops after ``patience`` epochs without a lower test
loss and the best epoch's weights are returned.

Randomness (initial weights, permutations, Hessian samples) comes only from a ``torch.Generator``
seeded with ``config.seed``: on CPU two runs with the same seed give identical weights (tested). On
CUDA, cuDNN is switched to its deterministic kernels (not verified on a GPU here).
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from geonav.errors import InputError
from geonav.ml.model import TANH_A, TANH_S, ReferenceCNN
from geonav.ml.augment import AUGMENTS, Augmenter, dihedral
from geonav.ml.device import resolve_device
from geonav.ml.sdlm import SDLM, diagonal_hessian

__all__ = ["TrainConfig", "TrainResult", "train_network", "train_forward", "init_weights",
           "Normaliser", "dihedral", "AUGMENTS"]

log = logging.getLogger(__name__)

OPTIMIZERS = ("sdlm", "adam", "sgd")
DEFAULT_LR = {"sdlm": 0.01, "adam": 1e-3, "sgd": 0.01}
#: Training sets up to this size as float32 are normalised once up front (about 400 000 RGB 29 px patches).
MAX_FLOAT_COPY_BYTES = 4 * 1024 ** 3


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (all keyword, validated on creation).

    ``lr=None`` picks the optimiser's default (SDLM 0.01, Adam 1e-3, SGD 0.01). ``epoch_fraction``
    below 1 makes every epoch see only that share of the (shuffled) training split: used to build
    deliberately weak models.

    Regularisation (off by default except the dihedral and photometric augmentations):
    ``augment="dihedral"`` gives every training pattern one of the 8 flips / quarter turns, drawn per
    pattern and epoch (exact for nadir imagery: the labels do not change; the centre pixel stays the
    centre); ``jitter`` J scales each normalised pattern by U(1-J, 1+J) and shifts it by U(-J, J);
    ``weight_decay`` adds ``wd * w`` to every gradient; ``ema`` (e.g. 0.998) evaluates, early-stops on
    and returns an exponential moving average of the weights (decay per step) instead of the last
    weights; ``class_weights="balanced"`` weighs present and absent patterns of every output equally
    in the loss (SDLM's curvature estimate stays unweighted); ``photometric`` P > 0 (default 0.3,
    chosen across areas) changes gamma, per-band gain, saturation, contrast, brightness and adds noise
    per pattern (see :mod:`geonav.ml.augment`); ``photometric_colour=False`` leaves out the per-band
    gain and the saturation change, so every band gets the same change and no colour shift is
    introduced.
    """

    epochs: int = 20
    optimizer: str = "sdlm"
    batch: int = 64
    lr: float | None = None
    lr_decay: float = 0.95
    mu: float = 0.1
    hessian_patterns: int = 500
    patience: int = 6
    seed: int = 0
    device: str = "auto"
    threads: int = 2
    epoch_fraction: float = 1.0
    momentum: float = 0.0
    augment: str = "dihedral"
    jitter: float = 0.0
    weight_decay: float = 0.0
    ema: float = 0.0
    class_weights: str = "none"
    photometric: float = 0.3  # measured best across areas (docs/guide-training.md section 8)
    photometric_colour: bool = True

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"optimizer {self.optimizer!r} is unknown; use one of {', '.join(OPTIMIZERS)}")
        for param, value in (("epochs", self.epochs), ("batch", self.batch),
                             ("hessian_patterns", self.hessian_patterns), ("patience", self.patience)):
            if value < 1:
                default = getattr(TrainConfig, param)
                raise InputError(f"`{param}` {value} must be >= 1, e.g. `{param}` {default}", param=param)
        if self.lr is not None and not self.lr > 0:
            raise InputError(f"learning rate must be > 0, got {self.lr}")
        if self.augment not in AUGMENTS:
            raise InputError(f"augmentation {self.augment!r} is unknown; use one of {', '.join(AUGMENTS)}")
        if self.class_weights not in ("none", "balanced"):
            raise InputError(f"class weights {self.class_weights!r} are unknown; use none or balanced")
        if not 0 <= self.photometric < 1:
            raise InputError(f"`photometric` augmentation strength {self.photometric} must lie in [0, 1), e.g. 0.2 "
                             "(0 switches it off)")
        if not 0 <= self.ema < 1:
            raise InputError(f"ema {self.ema} must lie in [0, 1), e.g. 0.999 (0 switches weight averaging off)")
        if not 0 <= self.jitter < 1 or not self.weight_decay >= 0:
            raise InputError(f"need 0 <= jitter < 1 and weight decay >= 0, got {self.jitter}, {self.weight_decay}")
        if not 0 < self.lr_decay <= 1 or not 0 < self.epoch_fraction <= 1 or self.mu <= 0:
            raise InputError(f"need 0 < lr_decay <= 1, 0 < epoch_fraction <= 1 and mu > 0, got "
                             f"{self.lr_decay}, {self.epoch_fraction}, {self.mu}")

    @property
    def learning_rate(self) -> float:
        return self.lr if self.lr is not None else DEFAULT_LR[self.optimizer]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lr"] = self.learning_rate
        return d


@dataclass
class TrainResult:
    """Outcome of :func:`train_network`: the best epoch's network and the per-epoch history."""

    net: ReferenceCNN
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    stopped_early: bool = False
    patterns_per_s: float = 0.0


class Normaliser:
    """``(pixel - mean) / std`` per channel, uint8 in, float32 out, on a device."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, device: torch.device) -> None:
        mean = np.asarray(mean, dtype=np.float32)
        std = np.asarray(std, dtype=np.float32)
        if np.any(~np.isfinite(std)) or np.any(std <= 0):
            raise InputError(f"band standard deviations must be > 0, got {std.tolist()}")
        self.mean = torch.as_tensor(mean, device=device).view(1, -1, 1, 1)
        self.inv_std = torch.as_tensor(1.0 / std, device=device).view(1, -1, 1, 1)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x.float() - self.mean).mul_(self.inv_std)


def train_forward(net: ReferenceCNN, x: torch.Tensor, consts: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``net(x)`` computed with the scaled tanh's constants as 0-d tensors ``consts = (A, S)``.

    Same layers, same operations, bit-identical outputs (tested); it only spares autograd the
    conversion of the Python-float constants in every multiplication of the forward and backward pass,
    which is ~5 % of a training step of this small network.
    """
    a, s = consts
    x = torch.tanh(net.conv1(x) * s) * a
    x = torch.tanh(net.conv2(x) * s) * a
    x = torch.tanh(net.fc1(x.flatten(1)) * s) * a
    return torch.tanh(net.fc2(x) * s) * a


def _class_weights(t: torch.Tensor) -> torch.Tensor:
    """Per-pattern, per-output loss weights ``(N, K)``: ``1 / (2 share)`` of the target's sign in its output.

    Present and absent patterns of each output then weigh the same in total (the mean weight is 1), so
    the decision threshold 0 aims at balanced accuracy rather than at the training split's class mix.
    """
    pos = (t > 0).float()
    share = pos.mean(0, keepdim=True).clamp(1e-3, 1 - 1e-3)
    return pos * (0.5 / share) + (1 - pos) * (0.5 / (1 - share))


def init_weights(net: nn.Module, generator: torch.Generator) -> None:
    """LeCun initialisation: weights N(0, 1/fan_in), biases 0, drawn from ``generator`` (CPU)."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                fan_in = m.weight[0].numel()
                w = torch.randn(m.weight.shape, generator=generator) / fan_in ** 0.5
                m.weight.copy_(w.to(m.weight.device))
                m.bias.zero_()


def _optimizer(net: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    lr = cfg.learning_rate
    if cfg.optimizer == "sdlm":
        return SDLM(net.parameters(), lr=lr, mu=cfg.mu)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(net.parameters(), lr=lr, weight_decay=cfg.weight_decay, foreach=True)
    return torch.optim.SGD(net.parameters(), lr=lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay,
                           foreach=True)


@torch.no_grad()
def _evaluate(net: ReferenceCNN, x: torch.Tensor, t: torch.Tensor, norm: Normaliser,
              batch: int = 2048) -> tuple[float, float]:
    """Mean per-pattern loss and combined classification rate of a split."""
    net.eval()
    loss = 0.0
    right = 0
    for i in range(0, x.shape[0], batch):
        y = net(norm(x[i:i + batch]))
        tb = t[i:i + batch]
        loss += 0.5 * float(((y - tb) ** 2).sum())
        right += int(((y > 0) == (tb > 0)).all(1).sum())
    net.train()
    n = max(int(x.shape[0]), 1)
    return loss / n, right / n


def train_network(net: ReferenceCNN, train_x: np.ndarray, train_t: np.ndarray, test_x: np.ndarray,
                  test_t: np.ndarray, *, mean: np.ndarray, std: np.ndarray, config: TrainConfig,
                  init: bool = True, progress: Callable[[float, float], None] | None = None,
                  on_epoch: Callable[[dict], None] | None = None,
                  value_range: np.ndarray | None = None) -> TrainResult:
    """Train ``net`` in place and return the best epoch's weights.

    Parameters
    ----------
    net : ReferenceCNN
        The network; its weights are re-initialised from the seed unless ``init=False`` (fine-tuning).
    train_x, test_x : ndarray of uint8, shape (N, C, P, P)
        Patches of the training and test (early-stopping) splits.
    train_t, test_t : ndarray of float32, shape (N, K)
        Targets +1 / -1.
    mean, std : ndarray, shape (C,)
        Normalisation of raw pixel values (the training split's band statistics).
    config : TrainConfig
    init : bool
        Initialise the weights from ``config.seed`` (False keeps the given weights).
    progress : callable(done, total), optional
        Called after every batch with training patterns done / planned over all epochs.
    on_epoch : callable(dict), optional
        Called after every epoch with ``epoch, loss, test_loss, test_rate, lr, patterns_per_s, seconds``.
    value_range : ndarray, shape (C, 2), optional
        Per-band ``[lo, hi]`` of the raw pixels: maps inputs to about 0..1 for photometric
        augmentation (None: inputs are taken as standardised).

    Returns
    -------
    TrainResult

    Raises
    ------
    InputError
        If the arrays do not fit the network or a split is empty.

    Examples
    --------
    >>> import numpy as np
    >>> from geonav import train_network
    >>> from geonav.ml.model import Architecture, ReferenceCNN
    >>> rng = np.random.default_rng(0)
    >>> x = rng.integers(0, 255, (64, 3, 29, 29), dtype=np.uint8)
    >>> t = np.where(x.mean(axis=(1, 2, 3)) > 127, 1.0, -1.0).astype(np.float32)[:, None]  # bright or not
    >>> net = ReferenceCNN(Architecture(in_channels=3, n_classes=1))
    >>> res = train_network(net, x[:48], t[:48], x[48:], t[48:], mean=np.full(3, 127.0), std=np.full(3, 74.0),
    ...                     config=TrainConfig(epochs=2, batch=16, seed=0, device="cpu"))
    >>> len(res.history), res.best_epoch in (1, 2)
    (2, True)
    """
    a = net.arch
    for name, x, t in (("train", train_x, train_t), ("test", test_x, test_t)):
        if x.ndim != 4 or x.shape[1:] != (a.in_channels, a.patch_px, a.patch_px) or t.shape != (x.shape[0], a.n_classes):
            raise InputError(f"{name} split has patches {x.shape} and targets {t.shape}; the network expects "
                             f"(N, {a.in_channels}, {a.patch_px}, {a.patch_px}) and (N, {a.n_classes})")
        if x.shape[0] == 0:
            raise InputError(f"the {name} split is empty; rebuild the dataset with patterns in every split")
    cfg = config
    dev = resolve_device(cfg.device)
    if dev.type == "cpu" and cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if dev.type == "cuda":  # deterministic cuDNN kernels: cheap for a network this small
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
    gen = torch.Generator().manual_seed(cfg.seed)
    net.to(dev).train()
    if init:
        init_weights(net, gen)
    norm = Normaliser(mean, std, dev)
    xt = torch.as_tensor(np.ascontiguousarray(train_x), device=dev)
    if xt.numel() * 4 <= MAX_FLOAT_COPY_BYTES:
        xt = norm(xt)  # normalise once; batches are then plain index_select copies
        batch_of = xt.index_select
    else:  # too large for a float copy: gather uint8 rows and normalise each batch
        def batch_of(dim: int, idx: torch.Tensor) -> torch.Tensor:
            return norm(xt.index_select(dim, idx))
    tt = torch.as_tensor(np.asarray(train_t, dtype=np.float32), device=dev)
    tw = _class_weights(tt) if cfg.class_weights == "balanced" else None
    xv = torch.as_tensor(np.ascontiguousarray(test_x), device=dev)
    tv = torch.as_tensor(np.asarray(test_t, dtype=np.float32), device=dev)
    opt = _optimizer(net, cfg)
    params = list(net.parameters())
    unit = None
    if value_range is not None:
        vr = np.asarray(value_range, dtype=np.float64)
        span = np.maximum(vr[:, 1] - vr[:, 0], 1e-6)
        unit = (np.asarray(std, dtype=np.float64) / span, (np.asarray(mean, dtype=np.float64) - vr[:, 0]) / span)
        if not np.all(np.isfinite(unit)):
            unit = None
    aug = Augmenter(cfg.augment, jitter=cfg.jitter, seed=cfg.seed, device=dev, patch_px=a.patch_px,
                    photometric=cfg.photometric, unit_affine=unit,
                    photometric_colour=cfg.photometric_colour)
    wd = float(cfg.weight_decay) if cfg.optimizer == "sdlm" else 0.0
    sdlm = isinstance(opt, SDLM)
    consts = (torch.tensor(TANH_A, device=dev), torch.tensor(TANH_S, device=dev))
    n = xt.shape[0]
    per_epoch = max(1, int(round(n * cfg.epoch_fraction)))
    total = per_epoch * cfg.epochs
    best_loss, _ = _evaluate(net, xv, tv, norm) if not init else (float("inf"), 0.0)
    best_state = copy.deepcopy(net.state_dict())
    # weight averaging: an exponential moving average of the weights, evaluated (and kept) instead of them
    avg_net = copy.deepcopy(net) if cfg.ema > 0 else None
    avg_params = list(avg_net.parameters()) if avg_net is not None else []
    result = TrainResult(net=net)
    bad, done, train_time, train_seen = 0, 0, 0.0, 0
    for epoch in range(1, cfg.epochs + 1):
        lr = cfg.learning_rate * cfg.lr_decay ** (epoch - 1)
        for g in opt.param_groups:
            g["lr"] = lr
        perm = torch.randperm(n, generator=gen).to(dev)
        t0 = time.perf_counter()
        if sdlm:
            opt.set_hessian(diagonal_hessian(net, batch_of(0, perm[:cfg.hessian_patterns])))
        running = torch.zeros((), device=dev)
        stop = per_epoch
        offsets, jit = aug.draw(-(-stop // cfg.batch), stop) if aug.active else (None, None)
        for bi, i in enumerate(range(0, stop, cfg.batch)):
            idx = perm[i:min(i + cfg.batch, stop)]
            xb = batch_of(0, idx)
            if aug.active:
                xb = aug.apply(xb, None if offsets is None else offsets[bi], jit, slice(i, i + idx.shape[0]))
            y = train_forward(net, xb, consts)
            if tw is None:
                loss = F.mse_loss(y, tt.index_select(0, idx), reduction="sum") * (0.5 / idx.shape[0])
            else:
                err = y - tt.index_select(0, idx)
                loss = (err * err * tw.index_select(0, idx)).sum() * (0.5 / idx.shape[0])
            # autograd.grad returns the gradients directly: no zero_grad, no accumulation into .grad
            grads = torch.autograd.grad(loss, params)
            if wd:  # L2 penalty wd/2 |w|^2 added to the gradient (Adam/SGD get it from torch)
                with torch.no_grad():
                    torch._foreach_add_(grads, params, alpha=wd)
            if sdlm:
                opt.step_with(grads)
            else:
                for p, g in zip(params, grads):
                    p.grad = g
                opt.step()
            if avg_net is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(avg_params, params, 1.0 - cfg.ema)
            b = idx.shape[0]
            running += loss.detach() * b
            done += b
            if progress is not None:
                progress(done, total)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        secs = time.perf_counter() - t0
        train_time += secs
        train_seen += stop
        judged = avg_net if avg_net is not None else net
        test_loss, test_rate = _evaluate(judged, xv, tv, norm)
        rec = {"epoch": epoch, "loss": float(running) / stop, "test_loss": test_loss, "test_rate": test_rate,
               "lr": lr, "patterns_per_s": stop / secs, "seconds": secs}
        result.history.append(rec)
        log.info("epoch %d: loss %.4f, test loss %.4f, test rate %.4f, %.0f patterns/s",
                 epoch, rec["loss"], test_loss, test_rate, rec["patterns_per_s"])
        if on_epoch is not None:
            on_epoch(rec)
        if test_loss < best_loss:
            best_loss, bad, result.best_epoch = test_loss, 0, epoch
            best_state = copy.deepcopy(judged.state_dict())
        else:
            bad += 1
            if bad >= cfg.patience:
                result.stopped_early = epoch < cfg.epochs
                break
    net.load_state_dict(best_state)
    net.eval()
    result.patterns_per_s = train_seen / train_time if train_time > 0 else 0.0
    return result
