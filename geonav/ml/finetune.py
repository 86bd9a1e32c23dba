"""Network surgery for fine-tuning: copy a network, add output classes (torch)."""
from __future__ import annotations

import copy
import dataclasses

import torch

from geonav.ml.model import ReferenceCNN

__all__ = ["copy_net", "with_more_classes"]


def copy_net(net: ReferenceCNN) -> ReferenceCNN:
    """A deep copy on the CPU (fine-tuning never changes the caller's network)."""
    return copy.deepcopy(net).cpu()


def with_more_classes(net: ReferenceCNN, n_classes: int, *, seed: int = 0) -> ReferenceCNN:
    """A copy of ``net`` with ``n_classes`` outputs: the old outputs keep their weights, new ones start
    from small random weights (``seed``) and a bias of -1 (absent), so existing classes are unchanged
    until training moves them."""
    old = net.arch.n_classes
    if n_classes < old:
        raise ValueError(f"cannot shrink {old} outputs to {n_classes}")
    new = ReferenceCNN(dataclasses.replace(net.arch, n_classes=n_classes))
    state = {k: v.clone() for k, v in net.state_dict().items()}
    gen = torch.Generator().manual_seed(seed)
    w = torch.randn((n_classes - old, net.arch.hidden), generator=gen) * (1.0 / net.arch.hidden ** 0.5)
    state["fc2.weight"] = torch.cat([state["fc2.weight"], w.to(state["fc2.weight"].dtype)], dim=0)
    state["fc2.bias"] = torch.cat([state["fc2.bias"], torch.full((n_classes - old,), -1.0)])
    new.load_state_dict(state)
    return new.eval()
