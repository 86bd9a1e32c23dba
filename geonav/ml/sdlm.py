"""Stochastic diagonal Levenberg-Marquardt (LeCun et al., "Efficient BackProp", 1998, section 9.1).

Every weight w_k gets its own step ``eta / (mu + h_kk)``, where h_kk is a running estimate of the
diagonal of the Gauss-Newton Hessian of the per-pattern loss ``E = 1/2 * sum_k (y_k - t_k)^2``.
The estimate is computed once before each epoch on a few hundred patterns (~500) and held fixed for
the epoch, so the per-step cost is a single element-wise multiply on top of plain SGD.

The diagonal is obtained by back-propagating second derivatives (LeCun's Gauss-Newton
approximation, off-diagonal terms dropped), in one batched pass over the sample:

    d2E/dy^2     = 1
    d2E/da^2     = f'(a)^2 * d2E/dy^2                  (a: pre-activation, y = f(a))
    d2E/dw_ij^2  = sum over patterns/positions of  d2E/da_i^2 * x_j^2
    d2E/dx_j^2   = sum_i w_ij^2 * d2E/da_i^2           (back to the layer below)

For the two fully connected layers this is the exact Gauss-Newton diagonal (every path from one of
their weights to an output is unique); for the convolutions it drops the cross terms between paths
that fan out through several units (and positions of a shared weight) and meet again, as LeCun does. The backward products use
the same convolution kernel as autograd (``aten.convolution_backward``, input and weight gradients in
one call) applied to squared activations and squared weights, so the pass costs about one forward and
backward over the ~500 patterns: 3-6 % of an epoch of 8 000-15 000 patterns.
"""
from __future__ import annotations

import torch

from geonav.ml.model import TANH_A, TANH_S, ReferenceCNN

__all__ = ["SDLM", "diagonal_hessian"]


def _act_and_slope2(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled tanh of ``a`` and the square of its derivative."""
    th = torch.tanh(TANH_S * a)
    slope = (TANH_A * TANH_S) * (1.0 - th * th)
    return TANH_A * th, slope * slope


def _conv_backward(grad: torch.Tensor, inp: torch.Tensor, weight: torch.Tensor, conv, *, need_input: bool):
    """Input, weight and bias gradients of ``conv`` in one ``convolution_backward`` call (what autograd runs)."""
    return torch.ops.aten.convolution_backward(
        grad, inp, weight, [weight.shape[0]], conv.stride, conv.padding, conv.dilation, False, [0, 0],
        conv.groups, [need_input, True, True])


@torch.no_grad()
def diagonal_hessian(net: ReferenceCNN, x: torch.Tensor) -> list[torch.Tensor]:
    """Gauss-Newton diagonal of the per-pattern squared-error loss, averaged over ``x``.

    Parameters
    ----------
    net : ReferenceCNN
        The network (its current weights).
    x : Tensor, shape (N, C, P, P)
        Normalised input patterns, on the network's device.

    Returns
    -------
    list of Tensor
        One non-negative tensor per parameter, in ``net.parameters()`` order and with the same
        shapes: conv1.weight, conv1.bias, conv2.weight, conv2.bias, fc1.weight, fc1.bias,
        fc2.weight, fc2.bias.
    """
    c1, c2, f1, f2 = net.conv1, net.conv2, net.fc1, net.fc2
    n = x.shape[0]
    a1 = c1(x)
    z1, s1 = _act_and_slope2(a1)
    a2 = c2(z1)
    z2, s2 = _act_and_slope2(a2)
    z2f = z2.flatten(1)
    a3 = f1(z2f)
    z3, s3 = _act_and_slope2(a3)
    a4 = f2(z3)
    _, s4 = _act_and_slope2(a4)

    h_a4 = s4                                            # d2E/dy^2 = 1
    h_w4 = h_a4.T @ (z3 * z3)
    h_b4 = h_a4.sum(0)
    h_a3 = (h_a4 @ (f2.weight * f2.weight)) * s3
    h_w3 = h_a3.T @ (z2f * z2f)
    h_b3 = h_a3.sum(0)
    h_a2 = (h_a3 @ (f1.weight * f1.weight)).view_as(a2) * s2
    h_z1, h_w2, h_b2 = _conv_backward(h_a2, z1 * z1, c2.weight * c2.weight, c2, need_input=True)
    h_a1 = h_z1 * s1
    _, h_w1, h_b1 = _conv_backward(h_a1, x * x, c1.weight * c1.weight, c1, need_input=False)
    by_param = {id(c1.weight): h_w1, id(c1.bias): h_b1, id(c2.weight): h_w2, id(c2.bias): h_b2,
                id(f1.weight): h_w3, id(f1.bias): h_b3, id(f2.weight): h_w4, id(f2.bias): h_b4}
    return [by_param[id(p)] / n for p in net.parameters()]


class SDLM(torch.optim.Optimizer):
    """Per-weight step ``w -= lr / (mu + h) * grad`` with ``h`` set by :meth:`set_hessian`.

    Parameters
    ----------
    params : iterable of Tensor
        The network's parameters, in the order :func:`diagonal_hessian` returns them.
    lr : float
        Global learning rate eta (decayed by the caller between epochs).
    mu : float
        Damping: bounds the step where the curvature is tiny (LeCun uses 0.02).
    """

    def __init__(self, params, lr: float = 0.01, mu: float = 0.02) -> None:
        if lr <= 0 or mu <= 0:
            raise ValueError(f"SDLM needs lr > 0 and mu > 0, got lr={lr}, mu={mu}")
        super().__init__(params, {"lr": lr, "mu": mu})
        self._steps: list[torch.Tensor] | None = None
        self._key: tuple | None = None
        self._hessian: list[torch.Tensor] | None = None

    def set_hessian(self, hessian: list[torch.Tensor]) -> None:
        """Install a new diagonal Hessian estimate (one tensor per parameter)."""
        params = [p for g in self.param_groups for p in g["params"]]
        if len(hessian) != len(params) or any(h.shape != p.shape for h, p in zip(hessian, params)):
            raise ValueError("Hessian estimate does not match the parameters")
        self._hessian = [h.detach() for h in hessian]
        self._steps = None

    def _step_sizes(self) -> list[torch.Tensor]:
        key = tuple((g["lr"], g["mu"]) for g in self.param_groups)
        if self._steps is None or key != self._key:
            params = [(p, g) for g in self.param_groups for p in g["params"]]
            hs = self._hessian or [torch.zeros_like(p) for p, _ in params]
            self._steps = [g["lr"] / (g["mu"] + h) for (p, g), h in zip(params, hs)]
            self._key = key
        return self._steps

    @torch.no_grad()
    def step_with(self, grads: list[torch.Tensor]) -> None:
        """Update with gradients given in parameter order (from ``torch.autograd.grad``; skips ``.grad``)."""
        params = [p for g in self.param_groups for p in g["params"]]
        torch._foreach_addcmul_(params, list(grads), self._step_sizes(), value=-1.0)

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim.Optimizer protocol
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        steps = self._step_sizes()
        params, grads, sizes = [], [], []
        for p, s in zip((p for g in self.param_groups for p in g["params"]), steps):
            if p.grad is not None:
                params.append(p)
                grads.append(p.grad)
                sizes.append(s)
        if params:
            torch._foreach_addcmul_(params, grads, sizes, value=-1.0)
        return loss
