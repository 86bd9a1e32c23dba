"""Spatially disjoint train / test / calibration regions.

A split assigns every pixel of an image to one region: ``0`` train, ``1`` test, ``2`` calibration.
A patch belongs to a split only if its whole ``P x P`` footprint lies inside that split's region
(see :func:`footprint_split`), so a training patch never shares a pixel with a test or calibration
patch, and the centres of patches of different splits are at least ``P`` pixels apart.

Three kinds of split (:class:`SplitSpec`):

``halves`` / ``halves:tb`` / ``halves:lr``
    The thesis's split. The first half (top, or left with ``lr``) is for training, the second half
    for testing. The last ``calibration_share`` of the first half (the strip next to the test half)
    is held out for calibration.
``blocks:B``
    A checkerboard of ``B x B`` pixel blocks, each assigned by a seeded random draw: test with
    probability ``test_share``, otherwise calibration with probability ``calibration_share``,
    otherwise train.
``none``
    No test region: every pixel trains (a calibration share, and a chips set's validation chips, are still
    held out). For a model that is tested on other areas or images.
``areas``
    Whole areas per split, as ``images`` but drawing areas (each image belongs to one area, named per
    image pair or after its file): leave-one-area-out and cross-area tests.
``images``
    Whole images per split (needs two or more images). ``round(N * test_share)`` images (at least one)
    are drawn for testing; with three or more images, whole images are drawn for calibration too,
    otherwise the last ``calibration_share`` of the rows of each training image is held out.

"Calibration share" always means a share of what is *not* test.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numba
import numpy as np

from geonav.errors import InputError

__all__ = ["TRAIN", "TEST", "CALIBRATION", "SPLIT_NAMES", "SplitSpec", "split_regions",
           "assign_image_splits", "footprint_split", "window_sums", "window_sums_numpy"]

TRAIN, TEST, CALIBRATION = 0, 1, 2
#: split code -> name, in code order
SPLIT_NAMES: tuple[str, ...] = ("train", "test", "calibration")
GAP = -1  # candidate whose footprint crosses a region boundary


@dataclass(frozen=True)
class SplitSpec:
    """How to split images into disjoint regions.

    Parameters
    ----------
    kind : {"halves", "blocks", "images"}
    axis : {"tb", "lr"}
        For ``halves``: top/bottom (default) or left/right.
    split_block_px : int or None
        For ``blocks``: block edge in pixels.
    test_share : float
        Share of blocks or images drawn for testing (``halves`` always tests on the second half).
    calibration_share : float
        Share of the non-test part held out for calibration, in ``[0, 0.9]``.
    """

    kind: str
    axis: str = "tb"
    split_block_px: int | None = None
    test_share: float = 0.3
    calibration_share: float = 0.15

    def __post_init__(self) -> None:
        if self.kind not in ("halves", "blocks", "images", "areas", "none"):
            raise InputError(f"`split` {self.kind!r} is unknown; use halves, halves:lr, blocks:256, images, areas or none")
        if self.axis not in ("tb", "lr"):
            raise InputError(f"`split` halves:{self.axis} is unknown; use halves:tb (top/bottom) or halves:lr")
        if self.kind == "blocks" and (self.split_block_px is None or self.split_block_px < 1):
            raise InputError(f"`split` blocks:{self.split_block_px} needs a positive block size in pixels, e.g. blocks:256")
        if not 0.0 < self.test_share < 1.0:
            raise InputError(f"`test_share` {self.test_share} must lie strictly between 0 and 1, e.g. 0.3")
        if not 0.0 <= self.calibration_share <= 0.9:
            raise InputError(f"`calibration_share` {self.calibration_share} must lie in [0, 0.9], e.g. 0.15")

    @classmethod
    def parse(cls, text: str, *, test_share: float = 0.3, calibration_share: float = 0.15) -> "SplitSpec":
        """Parse ``halves``, ``halves:tb``, ``halves:lr``, ``blocks:B``, ``images`` or ``areas``.

        Raises
        ------
        InputError
            Unknown kind or bad block size.
        """
        t = text.strip().lower()
        if t in ("areas", "none"):
            return cls(t, test_share=test_share, calibration_share=calibration_share)
        m = re.fullmatch(r"(halves)(?::(tb|lr))?|(blocks):(\d+)|(images)", t)
        if m is None:
            raise InputError(f"`split` {text!r} is not understood; use halves, halves:lr, blocks:256, images, areas or none")
        if m.group(1):
            return cls("halves", axis=m.group(2) or "tb", test_share=test_share, calibration_share=calibration_share)
        if m.group(3):
            return cls("blocks", split_block_px=int(m.group(4)), test_share=test_share, calibration_share=calibration_share)
        return cls("images", test_share=test_share, calibration_share=calibration_share)

    def describe(self) -> dict:
        """A JSON-ready description (stored in the dataset metadata)."""
        return {"kind": self.kind, "axis": self.axis if self.kind == "halves" else None,
                "block_px": self.split_block_px,
                "test_share": {"halves": 0.5, "none": 0.0}.get(self.kind, self.test_share),
                "calibration_share": self.calibration_share}


def assign_image_splits(n_images: int, spec: SplitSpec, *, rng: np.random.Generator) -> np.ndarray:
    """Split code per image (or per area) for ``images`` / ``areas`` splits (``-1``: split internally, train +
    calibration strip).

    Returns
    -------
    ndarray of int8, shape (n_images,)
        ``TEST``, ``CALIBRATION``, or ``TRAIN`` per image. With fewer than three images and a non-zero
        calibration share, training images are marked ``-1``: :func:`split_regions` then holds out a
        calibration strip inside them.

    Raises
    ------
    InputError
        Fewer than two images.
    """
    if n_images < 2:
        what = "areas" if spec.kind == "areas" else "IMAGE/LABELS pairs"
        raise InputError(f"`split` {spec.kind} needs two or more {what} (got {n_images}); "
                         "add `pair` IMAGE2 LABELS2 (of another area) or use `split` halves")
    order = rng.permutation(n_images)
    n_test = int(min(n_images - 1, max(1, round(n_images * spec.test_share))))
    out = np.full(n_images, TRAIN, dtype=np.int8)
    out[order[:n_test]] = TEST
    rest = order[n_test:]
    if spec.calibration_share > 0:
        if len(rest) >= 3 or (len(rest) == 2 and round(len(rest) * spec.calibration_share) >= 1):
            n_cal = int(min(len(rest) - 1, max(1, round(len(rest) * spec.calibration_share))))
            out[rest[:n_cal]] = CALIBRATION
        else:
            out[rest] = -1
    return out


def split_regions(shape: tuple[int, int], spec: SplitSpec, *, rng: np.random.Generator,
                  image_split: int | None = None) -> np.ndarray:
    """Assign each pixel of an image to a split region.

    Parameters
    ----------
    shape : (H, W)
        Image size in pixels.
    spec : SplitSpec
    rng : numpy.random.Generator
        Used by ``blocks`` (one draw per block, row-major).
    image_split : int, optional
        For ``images``: this image's code from :func:`assign_image_splits`.

    Returns
    -------
    ndarray of int8, shape (H, W)
        ``0`` train, ``1`` test, ``2`` calibration.
    """
    h, w = shape
    region = np.zeros((h, w), dtype=np.int8)
    if spec.kind == "none":
        cal_start = h - int(round(h * spec.calibration_share))
        region[cal_start:] = CALIBRATION
    elif spec.kind == "halves":
        n = h if spec.axis == "tb" else w
        half = n // 2
        cal_start = half - int(round(half * spec.calibration_share))
        line = np.zeros(n, dtype=np.int8)
        line[cal_start:half] = CALIBRATION
        line[half:] = TEST
        region[:] = line[:, None] if spec.axis == "tb" else line[None, :]
    elif spec.kind == "blocks":
        b = int(spec.split_block_px)
        nby, nbx = -(-h // b), -(-w // b)
        u = rng.random((nby, nbx))
        codes = np.where(u < spec.test_share, TEST, TRAIN).astype(np.int8)
        v = rng.random((nby, nbx))
        codes[(codes == TRAIN) & (v < spec.calibration_share)] = CALIBRATION
        region[:] = np.repeat(np.repeat(codes, b, axis=0), b, axis=1)[:h, :w]
    else:
        if image_split is None:
            raise InputError(f"an {spec.kind} split needs each image's split; call assign_image_splits first")
        if image_split >= 0:
            region[:] = image_split
        else:
            cal_start = h - int(round(h * spec.calibration_share))
            region[cal_start:] = CALIBRATION
    return region


def window_sums(mask: np.ndarray, patch_px: int) -> np.ndarray:
    """Number of true pixels in every ``P x P`` window (a running box sum, O(H*W) whatever ``P``).

    Parameters
    ----------
    mask : ndarray of bool or uint8, shape (H, W)
    patch_px : int
        Window edge ``P``; ``P <= min(H, W)``.

    Returns
    -------
    ndarray of int32, shape (H - P + 1, W - P + 1)
        Element ``[i, j]`` counts the window whose top-left pixel is ``(i, j)``, i.e. centred on
        ``(i + P // 2, j + P // 2)``.

    Notes
    -----
    Equivalent to differencing a summed-area table, ``S[i+P, j+P] - S[i, j+P] - S[i+P, j] + S[i, j]``
    (see :func:`window_sums_numpy`), computed by a compiled kernel in one pass: per output row, the
    column sums over the ``P`` rows are updated by one added and one removed row, then slid across.
    """
    mask = np.ascontiguousarray(mask)
    if mask.dtype != np.bool_:
        mask = mask != 0
    p = int(patch_px)
    if not 1 <= p <= min(mask.shape):
        raise InputError(f"window {p} px does not fit a {mask.shape[0]}x{mask.shape[1]} mask")
    return _window_sums_kernel(mask.view(np.uint8), p)


def window_sums_numpy(mask: np.ndarray, patch_px: int) -> np.ndarray:
    """Reference implementation of :func:`window_sums` with a numpy summed-area table (slower)."""
    h, w = mask.shape
    p = int(patch_px)
    sat = np.zeros((h + 1, w + 1), dtype=np.int32)
    np.cumsum(mask, axis=0, dtype=np.int32, out=sat[1:, 1:])
    np.cumsum(sat[1:, 1:], axis=1, dtype=np.int32, out=sat[1:, 1:])
    return sat[p:, p:] - sat[:-p, p:] - sat[p:, :-p] + sat[:-p, :-p]


@numba.njit(cache=True, nogil=True)
def _window_sums_kernel(mask: np.ndarray, p: int) -> np.ndarray:  # pragma: no cover - compiled
    h, w = mask.shape
    oh, ow = h - p + 1, w - p + 1
    out = np.empty((oh, ow), dtype=np.int32)
    col = np.zeros(w, dtype=np.int32)
    for r in range(p):
        for c in range(w):
            col[c] += mask[r, c]
    for i in range(oh):
        if i > 0:
            for c in range(w):
                col[c] += mask[i + p - 1, c] - mask[i - 1, c]
        acc = 0
        for c in range(p):
            acc += col[c]
        out[i, 0] = acc
        for j in range(1, ow):
            acc += col[j + p - 1] - col[j - 1]
            out[i, j] = acc
    return out


def footprint_split(region: np.ndarray, patch_px: int) -> np.ndarray:
    """Split of every candidate patch: the region that holds its whole footprint, or ``-1``.

    Parameters
    ----------
    region : ndarray of int8, shape (H, W)
        From :func:`split_regions`.
    patch_px : int

    Returns
    -------
    ndarray of int8, shape (H - P + 1, W - P + 1)
        Indexed by top-left pixel like :func:`window_sums`; ``-1`` where the footprint crosses a
        boundary between regions.
    """
    full = patch_px * patch_px
    out = np.full((region.shape[0] - patch_px + 1, region.shape[1] - patch_px + 1), GAP, dtype=np.int8)
    for code in (TRAIN, TEST, CALIBRATION):
        inside = region == code
        if inside.any():
            out[window_sums(inside, patch_px) == full] = code
    return out
