"""Numeric precision of the CNN: ``fp32`` (the exact reference) or ``bf16`` where the hardware has it.

bfloat16 keeps float32's exponent and 8 bits of mantissa. Its matrix units (Intel AMX, AVX512-BF16;
CUDA compute capability >= 8.0) multiply several times faster than float32, but they are worth it only
where they exist: elsewhere torch emulates bf16 and runs *slower* than fp32. So support is detected,
never assumed:

* CPU: torch's oneDNN backend is available and ``/proc/cpuinfo`` lists ``amx_bf16`` or ``avx512_bf16``
  (on other systems: torch's own CPU capability report says ``AVX512_BF16`` / ``AMX``);
* CUDA: ``torch.cuda.is_bf16_supported()``.

:func:`resolve_precision` turns the user's ``"fp32" | "bf16" | "auto"`` into what runs. ``"auto"`` picks
bf16 where it is supported and fp32 elsewhere; an explicit ``"bf16"`` on hardware without it falls back
to fp32 and logs one warning (per process) that says so.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import torch

from geonav.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["PRECISIONS", "Precision", "resolve_precision", "bf16_support"]

PRECISIONS = ("fp32", "bf16", "auto")


@dataclass(frozen=True)
class Precision:
    """What runs: ``name`` (``"fp32"`` or ``"bf16"``), what was asked, and why (one line)."""

    name: str
    requested: str
    reason: str

    @property
    def dtype(self) -> torch.dtype:
        return torch.bfloat16 if self.name == "bf16" else torch.float32

    @property
    def fell_back(self) -> bool:
        return self.requested == "bf16" and self.name == "fp32"


def _cpu_flags() -> frozenset[str]:
    from geonav.io.cpuinfo import cpu_flags
    return cpu_flags()


def bf16_support(device: torch.device | str) -> tuple[bool, str]:
    """``(supported, reason)`` for fast bf16 on ``device``."""
    dev = torch.device(device)
    if dev.type == "cuda":
        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        return ok, ("CUDA device supports bf16" if ok else "this CUDA device has no bf16 support")
    if not torch.backends.mkldnn.is_available():
        return False, "torch was built without oneDNN (mkldnn)"
    flags = _cpu_flags()
    found = sorted(flags & {"amx_bf16", "avx512_bf16"})
    if found:
        return True, f"CPU has {', '.join(found)}"
    if not flags:  # no /proc/cpuinfo (macOS, Windows): ask torch what it dispatches to
        cap = str(getattr(torch.backends.cpu, "get_cpu_capability", lambda: "")())
        if "AMX" in cap or "BF16" in cap:
            return True, f"torch reports CPU capability {cap}"
    return False, "the CPU has neither AMX-BF16 nor AVX512-BF16 (bf16 would be emulated, slower than fp32)"


_warned: set[str] = set()


def resolve_precision(precision: str, device: torch.device | str) -> Precision:
    """The precision that runs on ``device`` for a requested ``"fp32" | "bf16" | "auto"``.

    Raises
    ------
    InputError
        Unknown ``precision``.
    """
    if precision not in PRECISIONS:
        raise InputError(f"precision {precision!r} is unknown; use fp32, bf16 or auto")
    if precision == "fp32":
        return Precision("fp32", "fp32", "requested")
    ok, why = bf16_support(device)
    if ok:
        return Precision("bf16", precision, why)
    if precision == "bf16" and why not in _warned:
        _warned.add(why)
        log.warning("bf16 requested but %s; running in fp32", why)
    return Precision("fp32", precision, f"bf16 unavailable: {why}")
