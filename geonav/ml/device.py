"""Which torch device computes: the one place that turns a ``device`` parameter into a ``torch.device``."""
from __future__ import annotations

import torch

from geonav.errors import InputError

__all__ = ["resolve_device", "set_cpu_threads"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The torch device for a ``device`` parameter.

    Parameters
    ----------
    device : {"auto", "cpu", "cuda", "cuda:N"} or torch.device
        ``"auto"``: CUDA when torch sees a GPU, else the CPU.

    Returns
    -------
    torch.device
        On CUDA, cuDNN autotuning and TF32 are switched off and deterministic kernels chosen, so the
        bytes of a classification do not depend on the block size on the GPU either.

    Raises
    ------
    InputError
        If the device is unknown, or CUDA is asked for and absent (``param="device"``).

    Examples
    --------
    >>> resolve_device("cpu")
    device(type='cpu')
    """
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError):
            dev = None
        if dev is None or dev.type not in ("cpu", "cuda"):
            raise InputError(f"`device` {device!r} is unknown; use auto, cpu or cuda", param="device") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"`device` {device}: no CUDA GPU is available to torch; use `device` cpu or auto",
                             param="device")
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return dev


def set_cpu_threads(threads: int | None) -> None:
    """Use ``threads`` torch CPU threads (None: leave torch's default, all cores).

    Raises
    ------
    InputError
        If ``threads`` < 1 (``param="threads"``).
    """
    if threads is None:
        return
    if int(threads) < 1:
        raise InputError(f"`threads` {threads} must be >= 1", param="threads")
    torch.set_num_threads(int(threads))
