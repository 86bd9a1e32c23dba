"""Fully convolutional evaluation of the reference CNN: dense (every pixel) and fast (stride 4, the SDNN).

Both are built from the weights of a :class:`~geonav.ml.model.ReferenceCNN` and equal the patch network
applied to cut-out windows up to float32 rounding.

**Fast** (the natural stride ``S = s*s = 4``): conv1 and conv2 keep their stride 2, the 100-unit layer
becomes an ``n x n`` convolution (``n = 5``) over conv2's maps and the output layer a 1 x 1 convolution.

**Dense** (stride 1): conv1 at stride 1 and conv2 with dilation 2 are evaluated once per pixel; the
100-unit layer - 94 % of the work - would be a 5 x 5 convolution with dilation 4, a shape CPU kernels
run poorly. Instead conv2's output is split into its ``S x S = 16`` stride-4 phases (a pure re-indexing)
and the 100-unit layer runs as *one undilated* convolution over a batch of 16 phase maps, which oneDNN
evaluates as a large, cache-blocked GEMM; the 16 outputs interleave back into the dense map.

Scale factors of the scaled tanh ``1.7159 tanh(2x/3)`` are folded into the weights, so each
activation is a bare in-place ``tanh``. Every call evaluates one compute tile of a fixed shape; the
results therefore never depend on how a raster is cut into blocks.

**Precision** (:mod:`geonav.ml.precision`): ``fp32`` is the exact reference. ``bf16`` runs conv2 and the
100-unit layer (99 % of the multiply-adds) with bfloat16 inputs and weights on the matrix units
(oneDNN, channels-last), and everything else in float32: normalisation, conv1, every ``tanh`` (torch's
bf16 ``tanh`` is scalar code, ~50x slower than float32's, and was the bottleneck of a plain bf16 pass),
and the output layer (100 -> K, 1 x 1) with its ``tanh``, so the probabilities are float32 sums of
bf16 products. The layer outputs are converted to float32 once, right before their ``tanh``.
"""
from __future__ import annotations

import hashlib
import json

import numpy as np
import torch
import torch.nn.functional as F

from geonav.errors import InputError, ModelFileError
from geonav.ml.model import TANH_A, TANH_S, ReferenceCNN

__all__ = ["TileNet", "bundle_fingerprint", "DEFAULT_TILE_PX", "default_tile_px"]

#: compute tile side in output pixels, per mode (dense: 128 x 128 input pixels; fast: 64 x 64 outputs = 256 x 256 px),
#: in fp32; see :func:`default_tile_px` for bf16
DEFAULT_TILE_PX = {"dense": 128, "fast": 64}


def default_tile_px(mode: str, precision: str = "fp32") -> int:
    """The compute tile side chosen by measurement for ``mode`` and ``precision``.

    Measured on whole blocks (2 cores, AMX): dense 128 in both precisions (64: +25 %, 256: +5-10 %);
    fast 64 in fp32 (128 and 256 the same within noise) and 128 in bf16 (64: +15 %: its small matrix
    products leave the matrix units idle). Output bytes depend on the tile, so it is in the cache key.

    >>> default_tile_px("fast", "bf16"), default_tile_px("fast"), default_tile_px("dense", "bf16")
    (128, 64, 128)
    """
    if mode == "fast" and precision == "bf16":
        return 128
    return DEFAULT_TILE_PX.get(mode, 128)


class TileNet:
    """The reference CNN as a fully convolutional network over fixed-size tiles.

    Parameters
    ----------
    net : ReferenceCNN
        The patch network whose weights are used (not modified).
    mode : {"dense", "fast"}
    tile_px : int
        Output tile side; a multiple of 4. The input tile side is ``tile_input_px``.
    device : torch.device or str
    precision : {"fp32", "bf16"}
        What runs (already resolved, see :func:`geonav.ml.precision.resolve_precision`).

    Raises
    ------
    ModelFileError
        If the architecture's patch size does not match its layers exactly, or its stride is not 2.
    """

    def __init__(self, net: ReferenceCNN, *, mode: str, tile_px: int, device: torch.device | str = "cpu",
                 precision: str = "fp32") -> None:
        arch = net.arch
        k, s, n = arch.kernel_px, arch.stride, arch.conv2_out_px
        self.step_px = s * s
        exact_p = (n - 1) * self.step_px + (k - 1) * s + k
        if s != 2 or arch.patch_px != exact_p:
            raise ModelFileError(f"network with patch {arch.patch_px} px, kernel {k}, stride {s} cannot be "
                                 f"evaluated densely (needs stride 2 and patch {exact_p} px)")
        if mode not in ("dense", "fast"):
            raise InputError(f"mode {mode!r} is unknown; use dense or fast")
        if precision not in ("fp32", "bf16"):
            raise InputError(f"precision {precision!r} is unknown here; use fp32 or bf16")
        if tile_px % self.step_px:
            raise InputError(f"tile of {tile_px} px must be a multiple of {self.step_px}")
        self.mode, self.tile_px, self.k, self.s, self.n = mode, tile_px, k, s, n
        self.patch_px = arch.patch_px
        self.n_classes = arch.n_classes
        self.in_channels = arch.in_channels
        self.device = torch.device(device)
        a, g = TANH_A, TANH_S
        with torch.no_grad():
            sd = {name: p.detach().to(torch.float32).cpu().clone() for name, p in net.state_dict().items()}
            # layer l computes tanh(g * (W_l (a * t_{l-1}) + b_l)) with t the bare tanh of the layer below
            w1, b1 = sd["conv1.weight"] * g, sd["conv1.bias"] * g
            w2, b2 = sd["conv2.weight"] * (g * a), sd["conv2.bias"] * g
            w3 = sd["fc1.weight"].reshape(arch.hidden, arch.conv2_maps, n, n) * (g * a)
            b3 = sd["fc1.bias"] * g
            w4 = sd["fc2.weight"].reshape(arch.n_classes, arch.hidden, 1, 1) * (g * a)
            b4 = sd["fc2.bias"] * g
        cl = torch.channels_last
        dev = self.device
        self.precision = precision
        self._w = [w.to(dev).contiguous(memory_format=cl) for w in (w1, w2, w3, w4)]
        self._b = [b.to(dev).contiguous() for b in (b1, b2, b3, b4)]
        if precision == "bf16":  # conv2 and the 100-unit layer on bf16 matrix units; the rest stays fp32
            bf = torch.bfloat16
            self._w[1] = self._w[1].to(bf).contiguous(memory_format=cl)
            self._w[2] = self._w[2].to(bf).contiguous(memory_format=cl)
            self._b[1] = self._b[1].to(bf)
            self._b[2] = self._b[2].to(bf)

    @property
    def tile_input_px(self) -> int:
        """Input side of one tile: ``step * (tile - 1) + P`` (fast) or ``tile + P - 1`` (dense)."""
        st = 1 if self.mode == "dense" else self.step_px
        return st * (self.tile_px - 1) + self.patch_px

    def __call__(self, x: np.ndarray, *, mean: np.ndarray | None = None,
                 inv_std: np.ndarray | None = None, valid: np.ndarray | None = None) -> np.ndarray:
        """Raw network outputs of one tile.

        Parameters
        ----------
        x : ndarray, shape (C, tile_input_px, tile_input_px), any real dtype
            Input pixels; normalised here as ``(x - mean) * inv_std`` when those are given.
        mean, inv_std : ndarray, shape (C,), optional
            Per-channel normalisation.
        valid : ndarray of bool, optional
            Ignored: every output whose window touches an invalid pixel is masked by the caller.

        Returns
        -------
        ndarray, float32, shape (K, tile_px, tile_px)
            Raw outputs (about -1.7..1.7) for the windows whose top-left input pixel is ``(step*i, step*j)``
            (fast) or ``(i, j)`` (dense), i.e. centred ``P//2`` pixels further.
        """
        t_in = self.tile_input_px
        if x.shape != (self.in_channels, t_in, t_in):
            raise InputError(f"tile input has shape {x.shape}, expected {(self.in_channels, t_in, t_in)}")
        with torch.inference_mode():
            # copy=True: normalised in place below, never in the caller's (float32) array
            xt = torch.from_numpy(np.ascontiguousarray(x)).to(self.device, torch.float32, copy=True)
            if mean is not None:
                xt = xt.sub_(torch.from_numpy(np.asarray(mean, np.float32)).to(self.device).view(-1, 1, 1))
                xt = xt.mul_(torch.from_numpy(np.asarray(inv_std, np.float32)).to(self.device).view(-1, 1, 1))
            xt = xt[None].contiguous(memory_format=torch.channels_last)
            out = self._dense(xt) if self.mode == "dense" else self._fast(xt)
            return out.mul_(TANH_A).cpu().numpy()

    # --- the two evaluations ------------------------------------------------------------------
    def _fast(self, x: torch.Tensor) -> torch.Tensor:
        (w1, w2, w3, w4), (b1, b2, b3, b4) = self._w, self._b
        lo = w2.dtype  # float32, or bfloat16 for conv2 and the 100-unit layer
        h = _tanh32(F.conv2d(x, w1, b1, stride=self.s))
        h = _tanh32(F.conv2d(_to(h, lo), w2, b2, stride=self.s))
        h = _tanh32(F.conv2d(_to(h, lo), w3, b3))
        return _tanh32(F.conv2d(h, w4, b4))[0].contiguous()

    def _dense(self, x: torch.Tensor) -> torch.Tensor:
        (w1, w2, w3, w4), (b1, b2, b3, b4) = self._w, self._b
        lo = w2.dtype
        S, T = self.step_px, self.tile_px
        h = _tanh32(F.conv2d(x, w1, b1))
        h = _tanh32(F.conv2d(_to(h, lo), w2, b2, dilation=self.s))  # (1, 50, T + (n-1)S, same), channels-last
        c, side = h.shape[1], h.shape[2] // S                        # side = T/S + n - 1
        # stride-S phases: phase (a, b) holds conv2 outputs at rows a + S*i, cols b + S*j. One copy on the
        # channels-last (NHWC) storage, re-indexing and rounding to bf16 at once: NHWC (side, S, side, S, c)
        # -> (S, S, side, side, c), i.e. S*S channels-last images
        v = h.permute(0, 2, 3, 1).reshape(side, S, side, S, c).permute(1, 3, 0, 2, 4)
        ph = torch.empty((S * S, side, side, c), dtype=lo, device=h.device)
        ph.view(S, S, side, side, c).copy_(v)
        h = _tanh32(F.conv2d(ph.permute(0, 3, 1, 2), w3, b3))        # (S*S, 100, T/S, T/S)
        h = _tanh32(F.conv2d(h, w4, b4))                            # (S*S, K, T/S, T/S)
        k = h.shape[1]
        # interleave: dense (r, c) = phase (r % S, c % S) at (r // S, c // S)
        return h.reshape(S, S, k, T // S, T // S).permute(2, 3, 0, 4, 1).reshape(k, T, T).contiguous()


def _nhwc(h: torch.Tensor) -> torch.Tensor | None:
    """The contiguous NHWC view of a channels-last 4-D tensor (None otherwise)."""
    if h.dim() == 4 and h.is_contiguous(memory_format=torch.channels_last):
        return h.permute(0, 2, 3, 1)
    return None


def _tanh32(h: torch.Tensor) -> torch.Tensor:
    """``tanh`` in float32 (in place when ``h`` already is float32): a bf16 layer output is widened once.

    Runs on the channels-last storage as one contiguous NHWC tensor: torch's element-wise kernels on
    the 4-D channels-last view took 3x as long (measured, same values bit for bit)."""
    v = _nhwc(h)
    if v is None:
        return h.tanh_() if h.dtype == torch.float32 else h.float().tanh_()
    return (v.tanh_() if h.dtype == torch.float32 else v.float().tanh_()).permute(0, 3, 1, 2)


def _to(h: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``h`` in ``dtype``, keeping channels-last (converted as one contiguous NHWC tensor)."""
    if h.dtype == dtype:
        return h
    v = _nhwc(h)
    return h.to(dtype) if v is None else v.to(dtype).permute(0, 3, 1, 2)


def bundle_fingerprint(bundle) -> str:
    """A hex digest identifying everything that determines a model's probabilities.

    Covers the weights (bit-exact), architecture, class names, method, bands, normalisation and
    calibration tables.
    """
    h = hashlib.sha256(b"lrnav-model-v1")
    for name, p in sorted(bundle.net.state_dict().items()):
        h.update(name.encode())
        h.update(p.detach().to(torch.float32).cpu().contiguous().numpy().tobytes())
    cal = bundle.calibration
    cal_d = cal.to_dict() if cal is not None and hasattr(cal, "to_dict") else repr(cal)
    meta = {"arch": bundle.net.arch.to_dict(), "classes": list(bundle.class_names), "method": bundle.method,
            "bands": list(bundle.bands), "calibration": cal_d}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    h.update(np.asarray(bundle.mean, dtype=np.float64).tobytes())
    h.update(np.asarray(bundle.std, dtype=np.float64).tobytes())
    return h.hexdigest()
