"""The reference CNN (architecture only; training lives in :mod:`geonav.ml.train`).

C input channels of P x P (29) -> conv 5x5 stride 2 -> 6 maps 13x13 -> conv 5x5 stride 2 -> 50 maps 5x5
-> fully connected 100 -> fully connected K; scaled tanh ``1.7159 * tanh(2x/3)`` after every layer.
With C = 3 and K = 4 this has 133 510 weights. Layer widths are configurable.

The layers are plain ``Conv2d``/``Linear`` so that a fully convolutional equivalent (for dense
evaluation over a whole image) can be built from the same weights.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

__all__ = ["Architecture", "ReferenceCNN", "ScaledTanh", "scaled_tanh"]

TANH_A = 1.7159
TANH_S = 2.0 / 3.0


def scaled_tanh(x: torch.Tensor) -> torch.Tensor:
    """LeCun's scaled tanh, 1.7159 * tanh(2x/3): f(+-1) = +-1."""
    return TANH_A * torch.tanh(TANH_S * x)


class ScaledTanh(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return scaled_tanh(x)


@dataclass(frozen=True)
class Architecture:
    """Sizes of the reference network."""

    in_channels: int = 3
    n_classes: int = 4
    patch_px: int = 29
    conv1_maps: int = 6
    conv2_maps: int = 50
    hidden: int = 100
    kernel_px: int = 5
    stride: int = 2

    def __post_init__(self) -> None:
        from geonav.errors import InputError
        if self.in_channels < 1 or self.n_classes < 1:
            raise InputError(f"architecture needs >= 1 channel and class, got {self.in_channels}, {self.n_classes}")
        if self.conv2_out_px < 1:
            raise InputError(f"patch of {self.patch_px} px is too small for two {self.kernel_px}x{self.kernel_px} stride-{self.stride} convolutions")

    @property
    def conv1_out_px(self) -> int:
        return (self.patch_px - self.kernel_px) // self.stride + 1

    @property
    def conv2_out_px(self) -> int:
        return (self.conv1_out_px - self.kernel_px) // self.stride + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Architecture":
        return cls(**d)


class ReferenceCNN(nn.Module):
    """Patch classifier ``(N, C, P, P) -> (N, K)`` raw outputs in about (-1.7, 1.7)."""

    def __init__(self, arch: Architecture | None = None) -> None:
        super().__init__()
        self.arch = arch = arch or Architecture()
        k, s = arch.kernel_px, arch.stride
        self.conv1 = nn.Conv2d(arch.in_channels, arch.conv1_maps, k, stride=s)
        self.conv2 = nn.Conv2d(arch.conv1_maps, arch.conv2_maps, k, stride=s)
        self.fc1 = nn.Linear(arch.conv2_maps * arch.conv2_out_px ** 2, arch.hidden)
        self.fc2 = nn.Linear(arch.hidden, arch.n_classes)
        self.act = ScaledTanh()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act(self.conv1(x))
        x = self.act(self.conv2(x))
        x = self.act(self.fc1(x.flatten(1)))
        return self.act(self.fc2(x))

    def n_weights(self) -> int:
        return sum(p.numel() for p in self.parameters())
