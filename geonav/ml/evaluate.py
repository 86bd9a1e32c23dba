"""Raw network outputs for a stack of patches (batched, on the chosen device)."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from geonav.errors import InputError
from geonav.ml.model import ReferenceCNN
from geonav.ml.device import resolve_device
from geonav.ml.train import Normaliser

__all__ = ["raw_outputs"]


@torch.no_grad()
def raw_outputs(net: ReferenceCNN, patches: np.ndarray, *, mean: np.ndarray, std: np.ndarray,
                batch: int = 2048, device: str = "auto", threads: int = 2,
                progress: Callable[[float, float], None] | None = None) -> np.ndarray:
    """Evaluate the network on patches.

    Parameters
    ----------
    net : ReferenceCNN
    patches : ndarray of uint8 (or float), shape (N, C, P, P)
        Raw pixel values, normalised here with ``mean``/``std``.
    mean, std : ndarray, shape (C,)
        The model's normalisation.
    batch : int
        Patterns per forward pass.
    device : str
        ``"auto"`` (cuda if available), ``"cpu"`` or ``"cuda"``.
    threads : int
        torch CPU threads (0 leaves torch's setting).
    progress : callable(done, total), optional

    Returns
    -------
    ndarray of float32, shape (N, K)
        Raw outputs in about (-1.7159, 1.7159).

    Raises
    ------
    InputError
        If the patches do not fit the network.
    """
    a = net.arch
    if patches.ndim != 4 or patches.shape[1:] != (a.in_channels, a.patch_px, a.patch_px):
        raise InputError(f"patches have shape {patches.shape}; the model expects "
                         f"(N, {a.in_channels}, {a.patch_px}, {a.patch_px})")
    dev = resolve_device(device)
    if dev.type == "cpu" and threads > 0:
        torch.set_num_threads(threads)
    was_training = net.training
    net.eval()
    param = next(net.parameters())
    old_device = param.device
    net.to(dev)
    norm = Normaliser(mean, std, dev)
    n = patches.shape[0]
    out = np.empty((n, a.n_classes), dtype=np.float32)
    try:
        for i in range(0, n, batch):
            xb = torch.as_tensor(np.ascontiguousarray(patches[i:i + batch]), device=dev)
            out[i:i + batch] = net(norm(xb)).cpu().numpy()
            if progress is not None:
                progress(min(i + batch, n), n)
    finally:
        net.to(old_device)
        net.train(was_training)
    return out
