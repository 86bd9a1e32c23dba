"""On-the-fly training augmentation: the 8 symmetries of the square, jitter and photometric changes.

For nadir imagery a quarter turn or a mirror image of a patch is as real as the patch itself, and the
centre pixel of an odd patch stays the centre, so neither Method A's presence targets nor Method B's
centre-pixel class change: the dihedral group is an exact augmentation. It is applied per batch as a
pixel permutation (see :class:`Augmenter`), seeded, with torch ops only.

**Photometric** augmentation (strength ``p``, 0 = off) imitates another sensor, date or processing
chain. Per pattern, on values mapped to about 0..1 (``u = x * a + b`` per band, from the model's value
range: ``a = std / (hi - lo)``, ``b = (mean - lo) / (hi - lo)``), in this order:
gamma ``u <- max(u, 0) ** exp(U(-p, p))``; per-band gain ``u_c <- u_c * U(1 - p/2, 1 + p/2)``;
saturation ``u <- g + U(1 - p, 1 + p) (u - g)`` with ``g`` the mean of the bands; contrast about the
pattern's mean ``m``: ``u <- m + U(1 - p, 1 + p) (u - m)``; brightness ``u <- u + U(-p/2, p/2)``; noise
``u <- u + N(0, (p/20)^2)`` per pixel; then back to normalised units. Without colour changes
(``photometric_colour=False``) the per-band gain and the saturation step are left out: every band then
changes alike, and no colour shift is introduced (a grey pixel stays grey up to the noise).
"""
from __future__ import annotations

import torch

from geonav.errors import InputError

__all__ = ["AUGMENTS", "Augmenter", "dihedral"]

AUGMENTS = ("dihedral", "none")
#: Offset of the augmentation generator's seed: augmentation draws never shift the permutations.
_AUG_SEED_OFFSET = 0x5EED


def dihedral(x: torch.Tensor, k: int) -> torch.Tensor:
    """One of the 8 symmetries of the square applied to a batch of patches.

    Parameters
    ----------
    x : Tensor, shape (N, C, P, P)
    k : int in 0..7
        ``k % 4`` quarter turns (counter-clockwise, rows x columns plane), then a left-right flip if
        ``k >= 4``. ``k = 0`` returns ``x`` itself.

    Returns
    -------
    Tensor, shape (N, C, P, P), contiguous. The centre pixel of an odd patch stays the centre.
    """
    if not 0 <= k < 8:
        raise InputError(f"dihedral transform index must be in 0..7, got {k}")
    if k == 0:
        return x
    y = torch.rot90(x, k % 4, dims=(2, 3)) if k % 4 else x
    if k >= 4:
        y = torch.flip(y, dims=(3,))
    return y.contiguous()


class Augmenter:
    """Random dihedral symmetry per pattern and brightness/contrast jitter (seeded, on the fly).

    The batch (a random sample of the split, by the epoch's permutation) is cut into 8 near-equal
    chunks; chunk ``j`` gets the symmetry ``(j + r) % 8`` with ``r`` drawn per batch, so every pattern
    gets a uniformly random one of the 8 symmetries each epoch and every batch holds all 8 alike. Each
    symmetry is a fixed permutation of the P*P pixels, applied as one ``index_select`` along the pixel
    axis per chunk (several times cheaper than torch's ``flip``/``rot90``: ~2 us per 29 px RGB pattern,
    2-3 % of a training step). The draws come from a generator of their own (``seed +
    _AUG_SEED_OFFSET``), so switching augmentation on or off leaves the initial weights, the
    permutations and the Hessian samples unchanged. Jitter acts on normalised inputs: ``x * c + b``
    with ``c ~ U(1 - j, 1 + j)`` and ``b ~ U(-j, j)`` per pattern (all bands alike).
    """

    def __init__(self, augment: str, *, jitter: float, seed: int, device: torch.device, patch_px: int,
                 photometric: float = 0.0, unit_affine: tuple | None = None,
                 photometric_colour: bool = True) -> None:
        if augment not in AUGMENTS:
            raise InputError(f"augmentation {augment!r} is unknown; use one of {', '.join(AUGMENTS)}")
        self.dihedral = augment == "dihedral"
        self.jitter = float(jitter)
        self.gen = torch.Generator().manual_seed(seed + _AUG_SEED_OFFSET)
        self.device = device
        self.photometric = float(photometric)
        self.photometric_colour = bool(photometric_colour)
        self._bank: torch.Tensor | None = None  # the noise bank, drawn at the first photometric batch
        self.active = self.dihedral or self.jitter > 0 or self.photometric > 0
        if unit_affine is None:  # standardised inputs: about -2..2 -> 0..1
            unit_affine = (0.25, 0.5)
        a, b = unit_affine
        self.unit_a = torch.as_tensor(a, dtype=torch.float32, device=device).reshape(1, -1, 1, 1)
        self.unit_b = torch.as_tensor(b, dtype=torch.float32, device=device).reshape(1, -1, 1, 1)
        pix = torch.arange(patch_px * patch_px).view(1, 1, patch_px, patch_px)
        self.tables = [dihedral(pix, k).flatten().to(device) for k in range(8)]

    def draw(self, n_batches: int, n_patterns: int) -> tuple[list[int] | None, torch.Tensor | None]:
        """Symmetry offset ``r`` per batch and jitter ``(2, N)`` (scale, offset) for one epoch."""
        offsets = jit = None
        if self.dihedral:
            offsets = torch.randint(8, (n_batches,), generator=self.gen).tolist()
        if self.jitter > 0:
            u = torch.rand((2, n_patterns), generator=self.gen) * (2 * self.jitter) - self.jitter
            u[0] += 1.0
            jit = u.to(self.device)
        return offsets, jit

    def apply(self, x: torch.Tensor, offset: int | None, jit: torch.Tensor | None, sl: slice) -> torch.Tensor:
        """Augment the batch ``x`` (B, C, P, P) holding the epoch's patterns ``sl``; returns a new tensor."""
        if offset is not None:
            b, c = x.shape[0], x.shape[1]
            flat = x.reshape(b, c, -1)
            out = torch.empty_like(flat)
            for j in range(8):
                lo, hi = (j * b) // 8, ((j + 1) * b) // 8
                if hi > lo:
                    torch.index_select(flat[lo:hi].reshape((hi - lo) * c, -1), 1, self.tables[(j + offset) % 8],
                                       out=out[lo:hi].view((hi - lo) * c, -1))
            x = out.view_as(x)
        if jit is not None:
            x = torch.addcmul(jit[1, sl].view(-1, 1, 1, 1), x, jit[0, sl].view(-1, 1, 1, 1))
        if self.photometric > 0:
            x = self._photometric(x)
        return x

    def _photometric(self, x: torch.Tensor) -> torch.Tensor:
        """Gamma, per-band gain, saturation, contrast, brightness and noise (module docstring)."""
        b, c = x.shape[0], x.shape[1]
        r = torch.rand((b, 4 + c), generator=self.gen).to(self.device) * 2 - 1  # U(-1, 1)
        return photometric_transform(x, r, self._noise(x.shape), self.photometric, self.unit_a, self.unit_b,
                                     colour=self.photometric_colour)

    def _noise(self, shape) -> torch.Tensor:
        """Standard normal noise of ``shape``: a random slice of a seeded bank of 2**20 draws.

        Drawing fresh normals was a fifth of the photometric step; a slice at a random offset keeps
        every pixel's noise N(0, 1) (the bank is 6x a batch of 64 RGB patterns, so two patterns of one
        batch never share noise) at a small fraction of the cost."""
        n = int(torch.Size(shape).numel())
        if self._bank is None or self._bank.numel() < 2 * n:
            self._bank = torch.randn(max(1 << 20, 2 * n), generator=self.gen).to(self.device)
        off = int(torch.randint(self._bank.numel() - n + 1, (1,), generator=self.gen))
        return self._bank[off:off + n].view(shape)


def photometric_transform(x: torch.Tensor, r: torch.Tensor, noise: torch.Tensor, p: float, unit_a: torch.Tensor,
                          unit_b: torch.Tensor, *, colour: bool = True) -> torch.Tensor:
    """The photometric change of the module docstring, for given draws (fused into few passes).

    Parameters
    ----------
    x : Tensor (B, C, P, P)
        Normalised patterns.
    r : Tensor (B, 4 + C)
        U(-1, 1) draws: gamma, saturation, contrast, brightness, then one gain per band.
    noise : Tensor (B, C, P, P)
        Standard normal draws.
    p : float
        Strength.
    unit_a, unit_b : Tensor (1, C, 1, 1)
        ``u = x * a + b`` maps normalised values to about 0..1.
    colour : bool
        Per-band gain and saturation on (default) or off.

    Saturation, contrast and brightness are affine in the gained values ``v`` and their band mean
    ``g``: ``u = c s v + c (1 - s) g + (1 - c) m + br`` with ``m`` the pattern mean of ``v`` (which
    saturation leaves unchanged), so after the gamma the whole chain is two multiply-adds per pixel.
    """
    b, c = x.shape[0], x.shape[1]
    col = lambda v: v.view(b, 1, 1, 1)  # noqa: E731
    v = torch.addcmul(unit_b, x, unit_a).clamp_min_(0).pow_(col(torch.exp(r[:, 0] * p)))
    if colour:
        v.mul_((1 + r[:, 4:] * (p / 2)).view(b, c, 1, 1))
    k = 1 + r[:, 2] * p
    m = v.mean((1, 2, 3))
    if colour and c >= 3:  # saturation on the first three bands: u = k s v + k (1 - s) g + ...
        s = 1 + r[:, 1] * p
        g = v[:, :3].mean(1, keepdim=True).mul_(col(k * (1 - s)))
        v[:, :3].mul_(col(k * s)).add_(g)
        if c > 3:
            v[:, 3:].mul_(col(k))
    else:
        v.mul_(col(k))
    v.add_(col((1 - k) * m + r[:, 3] * (p / 2)))
    v.add_(noise, alpha=p / 20)
    return v.sub_(unit_b).div_(unit_a)
