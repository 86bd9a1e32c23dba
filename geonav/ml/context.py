"""The context network: a small U-Net that labels every pixel from ~100 ground metres of context.

The thesis's 29 x 29 network sees 29 m of ground at 1 m and learns from one centre pixel per patch; a
flat grey roof and a car park then look alike. This fully convolutional encoder-decoder (Ronneberger et
al.'s U-Net, with batch normalisation) sees a window of :attr:`ContextArchitecture.receptive_field_px`
pixels (96 px with the default four levels: 96 m at 1 m) and is trained on *dense* labels, every
labelled pixel of a chip at once (:mod:`geonav.ml.train_chips`).

Layers (``L = len(widths)`` levels, ``w_l`` channels at level ``l``, ``2^l`` times coarser):

* encoder level ``l``: two [3 x 3 convolution (no bias), batch norm, ReLU], then 2 x 2 max pooling
  (not after the last level);
* decoder level ``l = L-2 .. 0``: a 2 x 2 transposed convolution with stride 2 (``w_{l+1} -> w_l``),
  concatenated with the encoder's level-``l`` output, then two [3 x 3 convolution, batch norm, ReLU];
* a 1 x 1 convolution to ``K`` class logits. Probabilities are their softmax.

**Raw outputs.** The rest of the toolkit (Bayesian calibration, the ECE, ``raw_to_unit``) works on raw
outputs in the scaled tanh's range ``[-1.7159, 1.7159]`` with +1 meaning "present". The context
network's raw output of class ``k`` is ``1.7159 * (2 softmax_k - 1)``: the same range and meaning, so
its models are calibrated, evaluated and costed exactly as the reference network's.

**Evaluation on compute tiles** (:class:`ContextTileNet`): a tile of ``T x T`` output pixels is computed
from ``(T + 2h) x (T + 2h)`` input pixels, ``h`` = :attr:`ContextArchitecture.halo_px` (the receptive
field's radius rounded up to a multiple of ``2^(L-1)``, so the pooling grids of all tiles line up with
the image's). Each output pixel then depends on exactly the input pixels it would in a whole-image
evaluation, and the tiles, on a fixed grid, never depend on the processing block. Batch norm is folded
into the convolutions (eval mode). Invalid input pixels (nodata, outside the image) enter as 0 after
normalisation, i.e. as the mean colour; an output pixel is valid where its own input pixel is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from geonav.errors import InputError

__all__ = ["ContextArchitecture", "ContextNet", "ContextTileNet", "RAW_SCALE", "DEFAULT_WIDTHS",
           "logits_to_raw", "DEFAULT_CONTEXT_TILE_PX"]

#: raw output = RAW_SCALE * (2 p - 1): the scaled tanh's range
RAW_SCALE = 1.7159
DEFAULT_WIDTHS = (16, 32, 64, 128)
#: output side of a compute tile (the input tile adds the halo on each side)
DEFAULT_CONTEXT_TILE_PX = 256


@dataclass(frozen=True)
class ContextArchitecture:
    """Sizes of the context network (a U-Net of ``len(widths)`` levels)."""

    in_channels: int = 3
    n_classes: int = 2
    widths: tuple[int, ...] = DEFAULT_WIDTHS
    kind: str = "context"

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if self.in_channels < 1 or self.n_classes < 2:
            raise InputError(f"the context network needs >= 1 channel and >= 2 classes, got {self.in_channels} "
                             f"channel(s), {self.n_classes} class(es); add a class for the rest with `background`")
        if not 2 <= len(self.widths) <= 6 or min(self.widths) < 1:
            raise InputError(f"context network widths {list(self.widths)}: give 2 to 6 positive channel counts")
        if self.kind != "context":
            raise InputError(f"architecture kind {self.kind!r} is not the context network")

    @property
    def levels(self) -> int:
        return len(self.widths)

    @property
    def down_px(self) -> int:
        """Input pixels per pixel of the coarsest level (inputs must be multiples of it)."""
        return 2 ** (self.levels - 1)

    @property
    def reach_px(self) -> int:
        """How far (pixels, on one side) an output pixel's inputs reach, worst case over the pooling phases.

        Exact: the dependency interval of every output position is propagated through the layers in one
        dimension (a 3 x 3 convolution widens it by one position on each side, pooling and the transposed
        convolution map positions 2i, 2i+1 <-> i, a skip connection takes the union). Tested against
        the network's gradients."""
        d = self.down_px
        n = 8 * d * (self.levels + 4)
        lo = np.arange(n)
        hi = np.arange(n)

        def conv(lo, hi):
            return np.r_[lo[:1], lo[:-1]], np.r_[hi[1:], hi[-1:]]

        skips = []
        for level in range(self.levels):
            lo, hi = conv(*conv(lo, hi))
            if level < self.levels - 1:
                skips.append((lo, hi))
                lo, hi = lo[0::2], hi[1::2]
        for level in range(self.levels - 2, -1, -1):
            lo, hi = np.repeat(lo, 2), np.repeat(hi, 2)
            slo, shi = skips[level]
            lo, hi = conv(*conv(np.minimum(lo, slo), np.maximum(hi, shi)))
        mid = np.arange(n // 2 - d, n // 2 + d)
        return int(max((mid - lo[mid]).max(), (hi[mid] - mid).max()))

    @property
    def receptive_field_px(self) -> int:
        """Side of the input window an output pixel may depend on: ``2 * reach_px + 1``."""
        return 2 * self.reach_px + 1

    @property
    def halo_px(self) -> int:
        """Input pixels added on each side of a compute tile: :attr:`reach_px` rounded up to a multiple of
        :attr:`down_px` (so every tile's pooling grid lines up with the image's)."""
        return int(math.ceil(self.reach_px / self.down_px) * self.down_px)

    @property
    def patch_px(self) -> int:
        """The context window (``2 h + 1``): what the engine reads around each output pixel."""
        return 2 * self.halo_px + 1

    @property
    def mask_px(self) -> int:
        """Window that must be valid for an output to be valid: the pixel itself."""
        return 1

    @property
    def flop_per_px(self) -> int:
        """Multiply-adds x 2 per output pixel of a whole-image evaluation (no halo)."""
        w, c = self.widths, self.in_channels
        macs = 0.0
        prev = c
        for lvl, wl in enumerate(w):
            macs += (9 * prev * wl + 9 * wl * wl) / 4 ** lvl
            prev = wl
        for lvl in range(self.levels - 2, -1, -1):
            wl, wu = w[lvl], w[lvl + 1]
            macs += (4 * wu * wl + 9 * 2 * wl * wl + 9 * wl * wl) / 4 ** lvl
        macs += w[0] * self.n_classes
        return int(round(2 * macs))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "in_channels": self.in_channels, "n_classes": self.n_classes,
                "widths": list(self.widths)}

    @classmethod
    def from_dict(cls, d: dict) -> "ContextArchitecture":
        return cls(in_channels=int(d["in_channels"]), n_classes=int(d["n_classes"]),
                   widths=tuple(int(v) for v in d["widths"]), kind=str(d.get("kind", "context")))


def _double(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class ContextNet(nn.Module):
    """The U-Net ``(N, C, H, W) -> (N, K, H, W)`` class logits; ``H``, ``W`` multiples of ``arch.down_px``."""

    def __init__(self, arch: ContextArchitecture | None = None) -> None:
        super().__init__()
        self.arch = arch = arch or ContextArchitecture()
        w = arch.widths
        self.enc = nn.ModuleList([_double(arch.in_channels if i == 0 else w[i - 1], w[i]) for i in range(arch.levels)])
        self.up = nn.ModuleList([nn.ConvTranspose2d(w[i + 1], w[i], 2, stride=2) for i in range(arch.levels - 1)])
        self.dec = nn.ModuleList([_double(2 * w[i], w[i]) for i in range(arch.levels - 1)])
        self.head = nn.Conv2d(w[0], arch.n_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self.arch.down_px
        if x.shape[-1] % d or x.shape[-2] % d:
            raise InputError(f"context network input of {tuple(x.shape[-2:])} px: height and width must be "
                             f"multiples of {d}")
        skips = []
        for i, block in enumerate(self.enc):
            x = block(x)
            if i < self.arch.levels - 1:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for i in range(self.arch.levels - 2, -1, -1):
            x = self.up[i](x)
            x = self.dec[i](torch.cat([x, skips[i]], dim=1))
        return self.head(x)

    def n_weights(self) -> int:
        return sum(p.numel() for p in self.parameters())


def logits_to_raw(logits: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Raw outputs ``1.7159 (2 softmax - 1)`` of class logits (see the module docstring)."""
    return torch.softmax(logits.float(), dim=dim).mul_(2 * RAW_SCALE).sub_(RAW_SCALE)


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights and bias of ``bn(conv(x))`` in eval mode as one convolution."""
    scale = bn.weight.detach() / torch.sqrt(bn.running_var.detach() + bn.eps)
    w = conv.weight.detach() * scale.view(-1, 1, 1, 1)
    b = bn.bias.detach() - bn.running_mean.detach() * scale
    if conv.bias is not None:
        b = b + conv.bias.detach() * scale
    return w.float().contiguous(), b.float().contiguous()


class ContextTileNet:
    """The context network over fixed-size compute tiles (see the module docstring).

    Parameters
    ----------
    net : ContextNet
        The trained network (not modified; batch norm is folded from its running statistics).
    tile_px : int
        Output tile side; a multiple of ``net.arch.down_px``.
    device : torch.device or str
    precision : {"fp32", "bf16"}
        bf16: every convolution on bf16 inputs and weights (float32 accumulation in oneDNN), the softmax
        and the raw outputs in float32.
    """

    mode = "dense"
    step_px = 1

    def __init__(self, net: ContextNet, *, tile_px: int = DEFAULT_CONTEXT_TILE_PX, device: torch.device | str = "cpu",
                 precision: str = "fp32") -> None:
        arch = net.arch
        if tile_px % arch.down_px or tile_px < arch.down_px:
            raise InputError(f"tile of {tile_px} px must be a positive multiple of {arch.down_px}")
        if precision not in ("fp32", "bf16"):
            raise InputError(f"precision {precision!r} is unknown here; use fp32 or bf16")
        self.arch, self.tile_px, self.precision = arch, int(tile_px), precision
        self.halo_px, self.patch_px = arch.halo_px, arch.patch_px
        self.n_classes, self.in_channels = arch.n_classes, arch.in_channels
        self.device = torch.device(device)
        dt = torch.bfloat16 if precision == "bf16" else torch.float32
        cl = torch.channels_last
        net = net.eval()

        def conv(w, b):
            return (w.to(self.device, dt).contiguous(memory_format=cl), b.to(self.device, dt))

        self._enc = [[conv(*_fold(blk[0], blk[1])), conv(*_fold(blk[3], blk[4]))] for blk in net.enc]
        self._dec = [[conv(*_fold(blk[0], blk[1])), conv(*_fold(blk[3], blk[4]))] for blk in net.dec]
        self._up = [(u.weight.detach().float().to(self.device, dt).contiguous(), u.bias.detach().float().to(self.device, dt))
                    for u in net.up]
        self._head = conv(net.head.weight.detach().float(), net.head.bias.detach().float())
        self._dtype = dt

    @property
    def tile_input_px(self) -> int:
        return self.tile_px + 2 * self.halo_px

    def __call__(self, x: np.ndarray, *, mean: np.ndarray | None = None, inv_std: np.ndarray | None = None,
                 valid: np.ndarray | None = None) -> np.ndarray:
        """Raw outputs ``(K, T, T)`` (float32, in [-1.7159, 1.7159]) of one tile.

        Parameters
        ----------
        x : ndarray, shape (C, T + 2h, T + 2h)
            Input pixels, normalised here as ``(x - mean) * inv_std``.
        valid : ndarray of bool, shape (T + 2h, T + 2h), optional
            Invalid pixels enter as 0 after normalisation (the mean colour).
        """
        t_in = self.tile_input_px
        if x.shape != (self.in_channels, t_in, t_in):
            raise InputError(f"tile input has shape {x.shape}, expected {(self.in_channels, t_in, t_in)}")
        with torch.inference_mode():
            xt = torch.from_numpy(np.ascontiguousarray(x)).to(self.device, torch.float32, copy=True)
            if mean is not None:
                xt = xt.sub_(torch.from_numpy(np.asarray(mean, np.float32)).to(self.device).view(-1, 1, 1))
                xt = xt.mul_(torch.from_numpy(np.asarray(inv_std, np.float32)).to(self.device).view(-1, 1, 1))
            if valid is not None and not valid.all():
                xt = xt.mul_(torch.from_numpy(np.ascontiguousarray(valid)).to(self.device).view(1, t_in, t_in))
            h = xt[None].to(self._dtype).contiguous(memory_format=torch.channels_last)
            logits = self._forward(h)
            hp = self.halo_px
            raw = logits_to_raw(logits[:, :, hp:hp + self.tile_px, hp:hp + self.tile_px])[0]
            return raw.contiguous().cpu().numpy()

    def _forward(self, h: torch.Tensor) -> torch.Tensor:
        skips = []
        levels = len(self._enc)
        for i, ((w1, b1), (w2, b2)) in enumerate(self._enc):
            h = F.relu_(F.conv2d(h, w1, b1, padding=1))
            h = F.relu_(F.conv2d(h, w2, b2, padding=1))
            if i < levels - 1:
                skips.append(h)
                h = F.max_pool2d(h, 2)
        for i in range(levels - 2, -1, -1):
            wu, bu = self._up[i]
            h = F.conv_transpose2d(h, wu, bu, stride=2)
            (w1, b1), (w2, b2) = self._dec[i]
            h = F.relu_(F.conv2d(torch.cat([h, skips[i]], dim=1), w1, b1, padding=1))
            h = F.relu_(F.conv2d(h, w2, b2, padding=1))
        wh, bh = self._head
        return F.conv2d(h, wh, bh).float()
