"""Where to cut training patches: Method A (presence) and Method B (centre pixel) rules, and sampling.

Candidates are all centres whose ``P x P`` patch lies fully inside the image. Every rule is a count
over the patch footprint, taken for all candidates at once by running box sums (equivalent to
summed-area tables, :func:`geonav.core.splits.window_sums`): no Python loop over patches or pixels.

Each candidate is kept or discarded for the first reason that applies, in this order:

``split_gap``
    the footprint crosses a train / test / calibration boundary (:mod:`geonav.core.splits`);
``nodata``
    more than ``max_nodata_share`` of the footprint is image nodata;
``unlabelled``
    Method A with ``unlabelled_max_share``: more than that share of the footprint is unlabelled;
    Method B: the centre pixel has no class (unless a background class is asked for);
``ambiguous`` (A)
    some class covers ``1 .. min_pixels - 1`` pixels of the patch;
``overspecified`` (B)
    two or more classes cover the centre pixel.

Method A keeps, per candidate, a presence flag per class (covers ``>= min_pixels`` pixels);
Method B keeps the centre's class index (``K`` = the background class when asked for).
Selection (:mod:`geonav.core.selection`) then draws the requested number of
patches with a :class:`numpy.random.Generator` passed in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geonav.core.splits import GAP, footprint_split, window_sums
from geonav.errors import InputError

__all__ = ["Candidates", "REASONS_A", "REASONS_B", "check_patch_px", "candidates_method_a",
           "candidates_method_b"]

REASONS_A: tuple[str, ...] = ("split_gap", "nodata", "unlabelled", "ambiguous")
REASONS_B: tuple[str, ...] = ("split_gap", "nodata", "unlabelled", "overspecified")


@dataclass
class Candidates:
    """The eligible patch centres of one image, after the rules.

    Attributes
    ----------
    image_id : int
    rows, cols : ndarray of int32, shape (n,)
        Centre pixel of each eligible patch, row-major order.
    split : ndarray of int8, shape (n,)
        0 train, 1 test, 2 calibration.
    labels : ndarray
        Method A: ``(n, K)`` bool presence flags. Method B: ``(n,)`` int16 class index.
    n_candidates : int
        Centres whose patch lies fully inside the image.
    discarded : dict of str to int
        Candidates discarded per reason (see module docstring), in reason order.
    """

    image_id: int
    rows: np.ndarray
    cols: np.ndarray
    split: np.ndarray
    labels: np.ndarray
    n_candidates: int
    discarded: dict[str, int] = field(default_factory=dict)

    @property
    def n_eligible(self) -> int:
        return int(self.rows.size)


def check_patch_px(patch_px: int) -> int:
    """Validate the patch edge ``P`` (odd, at least 5).

    Raises
    ------
    InputError
        ``P`` even or smaller than 5.
    """
    p = int(patch_px)
    if p != patch_px or p < 5 or p % 2 == 0:
        raise InputError(f"`patch_px` {patch_px} is not usable: the patch edge must be an odd number of pixels >= 5 "
                         "(the centre pixel needs a centre), e.g. `patch_px` 29")
    return p


def _check_inputs(masks: np.ndarray, valid: np.ndarray, region: np.ndarray, patch_px: int) -> None:
    if masks.ndim != 3:
        raise InputError(f"masks must be (K, H, W), got shape {masks.shape}")
    h, w = masks.shape[1:]
    if valid.shape != (h, w) or region.shape != (h, w):
        raise InputError(f"masks {masks.shape[1:]}, validity {valid.shape} and split regions {region.shape} differ in size")
    if h < patch_px or w < patch_px:
        raise InputError(f"the image is {h}x{w} px, smaller than one {patch_px}x{patch_px} patch; "
                         "use a smaller `patch_px` or a larger image")


class _Cascade:
    """Applies discard reasons in order over the (H-P+1, W-P+1) candidate grid."""

    def __init__(self, shape: tuple[int, int], reasons: tuple[str, ...]) -> None:
        self.keep = np.ones(shape, dtype=bool)
        self.discarded = {r: 0 for r in reasons}

    def drop(self, reason: str, bad: np.ndarray) -> None:
        hit = bad & self.keep
        self.discarded[reason] += int(np.count_nonzero(hit))
        self.keep &= ~hit


def _common(masks: np.ndarray, valid: np.ndarray, region: np.ndarray, patch_px: int,
            max_nodata_share: float, reasons: tuple[str, ...]) -> tuple[_Cascade, np.ndarray]:
    p = check_patch_px(patch_px)
    _check_inputs(masks, valid, region, p)
    if not 0.0 <= max_nodata_share < 1.0:
        raise InputError(f"`max_nodata` {max_nodata_share} must lie in [0, 1), e.g. 0 (no nodata pixel at all)")
    split = footprint_split(region, p)
    cascade = _Cascade(split.shape, reasons)
    cascade.drop("split_gap", split == GAP)
    limit = int(np.floor(max_nodata_share * p * p))
    cascade.drop("nodata", window_sums(~np.asarray(valid, dtype=bool), p) > limit)
    return cascade, split


def _finish(cascade: _Cascade, split: np.ndarray, labels: np.ndarray, patch_px: int, image_id: int) -> Candidates:
    half = patch_px // 2
    flat = np.flatnonzero(cascade.keep)
    top, left = np.divmod(flat, split.shape[1])
    lab = labels.reshape(-1, labels.shape[2])[flat] if labels.ndim == 3 else labels.reshape(-1)[flat]
    return Candidates(image_id=int(image_id), rows=(top + half).astype(np.int32), cols=(left + half).astype(np.int32),
                      split=split.reshape(-1)[flat].astype(np.int8), labels=np.ascontiguousarray(lab),
                      n_candidates=int(split.size), discarded=cascade.discarded)


def candidates_method_a(masks: np.ndarray, valid: np.ndarray, region: np.ndarray, *, patch_px: int = 29,
                        min_pixels: int = 100, labelled: np.ndarray | None = None,
                        unlabelled_max_share: float | None = None, max_nodata_share: float = 0.0,
                        image_id: int = 0) -> Candidates:
    """Method A (presence) rules for every candidate patch of one image.

    Parameters
    ----------
    masks : ndarray of bool, shape (K, H, W)
        One mask per class (a pixel may be in several).
    valid : ndarray of bool, shape (H, W)
        Image validity (False = nodata).
    region : ndarray of int8, shape (H, W)
        Split regions from :func:`geonav.core.splits.split_regions`.
    patch_px : int
        Patch edge ``P`` (odd, >= 5).
    min_pixels : int
        A class is present if it covers at least this many pixels of the patch, absent if none;
        anything in between makes the patch ambiguous (discarded). ``1 <= min_pixels <= P*P``.
    labelled : ndarray of bool, shape (H, W), optional
        Pixels whose label is known; default: pixels covered by any class.
    unlabelled_max_share : float or None
        None: unlabelled means absent (fully labelled scenes). A share in ``[0, 1)``: discard
        patches where more than this share of pixels is unlabelled (partial labels).
    max_nodata_share : float
        Largest tolerated share of nodata pixels in a patch (default 0: none).
    image_id : int

    Returns
    -------
    Candidates
        ``labels`` is ``(n, K)`` bool: True where the class is present.

    Raises
    ------
    InputError
        Bad ``patch_px`` or ``min_pixels``, shapes that differ, image smaller than a patch.
    """
    p = check_patch_px(patch_px)
    if not 1 <= int(min_pixels) <= p * p:
        raise InputError(f"`min_pixels` {min_pixels} must lie in 1..{p * p} (the pixels of a {p}x{p} patch), e.g. 100")
    cascade, split = _common(masks, valid, region, p, max_nodata_share, REASONS_A)
    if unlabelled_max_share is not None:
        if not 0.0 <= unlabelled_max_share < 1.0:
            raise InputError(f"`unlabelled` discard:{unlabelled_max_share * 100:g} must be a percentage in [0, 100), e.g. discard:20")
        known = masks.any(axis=0) if labelled is None else labelled.astype(bool)
        cascade.drop("unlabelled", window_sums(~known, p) > int(np.floor(unlabelled_max_share * p * p)))
    present = np.empty(split.shape + (masks.shape[0],), dtype=bool)  # (H', W', K): rows gather contiguously
    ambiguous = np.zeros(split.shape, dtype=bool)
    for k in range(masks.shape[0]):
        counts = window_sums(masks[k], p)
        present[..., k] = counts >= min_pixels
        ambiguous |= (counts > 0) & (counts < min_pixels)
    cascade.drop("ambiguous", ambiguous)
    return _finish(cascade, split, present, p, image_id)


def candidates_method_b(masks: np.ndarray, valid: np.ndarray, region: np.ndarray, *, patch_px: int = 29,
                        background: bool = False, max_nodata_share: float = 0.0,
                        image_id: int = 0) -> Candidates:
    """Method B (centre pixel) rules for every candidate patch of one image.

    Parameters
    ----------
    masks : ndarray of bool, shape (K, H, W)
    valid, region, patch_px, max_nodata_share, image_id
        As for :func:`candidates_method_a`.
    background : bool
        If True, a centre with no class becomes class ``K`` (the background class) instead of being
        discarded as unlabelled.

    Returns
    -------
    Candidates
        ``labels`` is ``(n,)`` int16: the centre's class index (``K`` = background).

    Raises
    ------
    InputError
        Bad ``patch_px``, shapes that differ, image smaller than a patch.
    """
    p = check_patch_px(patch_px)
    cascade, split = _common(masks, valid, region, p, max_nodata_share, REASONS_B)
    half = p // 2
    h, w = masks.shape[1:]
    centre = masks[:, half:h - half, half:w - half].astype(bool, copy=False)
    n_at_centre = centre.sum(axis=0, dtype=np.int16)
    if not background:
        cascade.drop("unlabelled", n_at_centre == 0)
    cascade.drop("overspecified", n_at_centre >= 2)
    cls = np.where(n_at_centre == 0, masks.shape[0], np.argmax(centre, axis=0)).astype(np.int16)
    return _finish(cascade, split, cls, p, image_id)
