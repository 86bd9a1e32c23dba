"""Network weights to and from plain numpy arrays (so that file I/O needs no torch import)."""
from __future__ import annotations

import numpy as np
import torch

from geonav.errors import ModelFileError
from geonav.ml.model import Architecture, ReferenceCNN

__all__ = ["weights_to_numpy", "net_from_numpy"]


def weights_to_numpy(net: ReferenceCNN) -> dict[str, np.ndarray]:
    """``state_dict`` as contiguous float32 numpy arrays, keyed ``conv1.weight`` ... ``fc2.bias``."""
    return {k: np.ascontiguousarray(v.detach().cpu().numpy().astype(np.float32, copy=False))
            for k, v in net.state_dict().items()}


def net_from_numpy(arch, arrays: dict[str, np.ndarray], *, path: str = ""):
    """Build the network of ``arch`` (a :class:`ReferenceCNN` for an :class:`Architecture`, a
    :class:`~geonav.ml.context.ContextNet` for a :class:`~geonav.ml.context.ContextArchitecture`) holding
    ``arrays`` (eval mode, CPU).

    Raises
    ------
    ModelFileError
        If a tensor is missing, unexpected, or of the wrong shape for the architecture.
    """
    if getattr(arch, "kind", "reference") == "context":
        from geonav.ml.context import ContextNet
        net = ContextNet(arch)
    else:
        net = ReferenceCNN(arch)
    expected = net.state_dict()
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected))
    if missing or extra:
        raise ModelFileError(f"{path}: weights do not match the stored architecture (missing {missing}, "
                             f"unexpected {extra}); the file is corrupt, retrain the model")
    arrays = dict(arrays)
    for k, v in expected.items():
        if v.dim() == 0 and arrays[k].size == 1:  # a scalar (batch norm's step count) is stored with shape (1,)
            arrays[k] = np.asarray(arrays[k]).reshape(())
        if tuple(arrays[k].shape) != tuple(v.shape):
            raise ModelFileError(f"{path}: tensor {k} has shape {tuple(arrays[k].shape)}, the architecture "
                                 f"needs {tuple(v.shape)}; the file is corrupt, retrain the model")
    net.load_state_dict({k: torch.from_numpy(np.array(v, dtype=np.float32)).to(expected[k].dtype)
                         for k, v in arrays.items()})
    return net.eval()
