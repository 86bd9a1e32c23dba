"""Chips: square cut-outs of image + per-pixel class for training the context network (pure numpy).

A **chip** is ``S x S`` pixels of an image (band-first) with one label per pixel:

* the class index ``0 .. K-1`` where exactly one class covers the pixel (Method B's rule, per pixel);
* the background class (index ``K``, last) where no class covers it and a background is named, else
  :data:`IGNORE` (a valid pixel without a label: not in the loss, not in the metrics);
* :data:`IGNORE` where several classes cover it (over-specified labels);
* :data:`NODATA` where the image has no data (it enters the network as the mean colour).

Chips lie on a grid of ``S``-pixel steps from the image's top-left corner; chips at the right and
bottom edges reach past the image and are padded with :data:`NODATA`. A chip belongs to the split
region (train / test, or whole calibration images, :mod:`geonav.core.splits`) that holds most of its
labelled pixels; pixels of other regions are blanked (pixel 0, label :data:`NODATA`), so **no two splits
ever share a pixel**, not even as context. Calibration chips (unless whole images are) and validation
chips (for early stopping) are then drawn whole from each area's training chips.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geonav.errors import InputError

__all__ = ["IGNORE", "NODATA", "VALIDATION", "CHIP_SPLITS", "ChipPlan", "class_index", "plan_chips", "cut_chip",
           "assign_validation"]

IGNORE = 254
NODATA = 255
#: split code of validation chips (train 0, test 1, calibration 2 as in :mod:`geonav.core.splits`)
VALIDATION = 3
CHIP_SPLITS = ("train", "test", "calibration", "validation")


def class_index(masks: np.ndarray, valid: np.ndarray, *, background: bool) -> np.ndarray:
    """Per-pixel labels ``(H, W)`` uint8 from class masks ``(K, H, W)`` (see the module docstring).

    Examples
    --------
    >>> m = np.array([[[1, 0, 1, 0]], [[0, 0, 1, 1]]], bool)        # two classes, one row of 4 pixels
    >>> class_index(m, np.array([[True, True, True, False]]), background=True).tolist()
    [[0, 2, 254, 255]]
    >>> class_index(m, np.ones((1, 4), bool), background=False).tolist()
    [[0, 254, 254, 1]]
    """
    masks = np.asarray(masks, dtype=bool)
    k = masks.shape[0]
    if k > IGNORE - 1:
        raise InputError(f"{k} classes are more than a chip label can hold ({IGNORE - 1})")
    n = masks.sum(axis=0, dtype=np.int32)
    out = np.full(masks.shape[1:], k if background else IGNORE, dtype=np.uint8)
    one = n == 1
    if one.any():
        out[one] = np.argmax(masks, axis=0).astype(np.uint8)[one]
    out[n > 1] = IGNORE
    out[~np.asarray(valid, dtype=bool)] = NODATA
    return out


@dataclass(frozen=True)
class ChipPlan:
    """Where the chips of one image lie: top-left ``rows``, ``cols`` and the ``split`` of each."""

    rows: np.ndarray
    cols: np.ndarray
    split: np.ndarray
    labelled: np.ndarray  # labelled pixels in each chip (its own region)

    def __len__(self) -> int:
        return int(self.rows.size)


def plan_chips(labels: np.ndarray, region: np.ndarray, *, chip_px: int, min_labelled: float = 0.05) -> ChipPlan:
    """The chips worth keeping on an ``S``-pixel grid, with the region each belongs to.

    Parameters
    ----------
    labels : ndarray uint8, shape (H, W)
        From :func:`class_index`.
    region : ndarray int8, shape (H, W)
        Split region per pixel (:func:`geonav.core.splits.split_regions`).
    chip_px : int
        Chip side S.
    min_labelled : float
        Least share of the chip's pixels that must be labelled (in its region) for it to be kept.

    Returns
    -------
    ChipPlan

    Examples
    --------
    >>> lab = np.zeros((6, 9), np.uint8); reg = np.zeros((6, 9), np.int8); reg[:, 4:] = 1
    >>> p = plan_chips(lab, reg, chip_px=4)
    >>> p.rows.tolist(), p.cols.tolist(), p.split.tolist(), p.labelled.tolist()
    ([0, 0, 0, 4, 4, 4], [0, 4, 8, 0, 4, 8], [0, 1, 1, 0, 1, 1], [16, 16, 4, 8, 8, 2])
    """
    if chip_px < 1:
        raise InputError(f"chip side {chip_px} px must be positive")
    h, w = labels.shape
    lab_ok = labels < IGNORE
    rows, cols, split, count = [], [], [], []
    for r in range(0, h, chip_px):
        for c in range(0, w, chip_px):
            ok = lab_ok[r:r + chip_px, c:c + chip_px]
            reg = region[r:r + chip_px, c:c + chip_px]
            codes = reg[ok & (reg >= 0)]
            if codes.size == 0:
                continue
            best = np.bincount(codes.astype(np.int64), minlength=3)
            code = int(np.argmax(best))
            if best[code] < min_labelled * chip_px * chip_px:
                continue
            rows.append(r)
            cols.append(c)
            split.append(code)
            count.append(int(best[code]))
    return ChipPlan(np.asarray(rows, np.int32), np.asarray(cols, np.int32), np.asarray(split, np.int8),
                    np.asarray(count, np.int64))


def cut_chip(pixels: np.ndarray, labels: np.ndarray, region: np.ndarray, row: int, col: int, chip_px: int,
             split: int) -> tuple[np.ndarray, np.ndarray]:
    """One chip's ``(pixels (C, S, S), labels (S, S))``; outside the image and outside the chip's region:
    pixel 0, label :data:`NODATA`.

    Examples
    --------
    >>> px = np.arange(12, dtype=np.uint8).reshape(1, 3, 4); lab = np.zeros((3, 4), np.uint8)
    >>> reg = np.zeros((3, 4), np.int8); reg[:, 3] = 1
    >>> p, l = cut_chip(px, lab, reg, 1, 2, 3, 0)
    >>> p[0].tolist(), l.tolist()
    ([[6, 0, 0], [10, 0, 0], [0, 0, 0]], [[0, 255, 255], [0, 255, 255], [255, 255, 255]])
    """
    c_, h, w = pixels.shape
    out_p = np.zeros((c_, chip_px, chip_px), dtype=pixels.dtype)
    out_l = np.full((chip_px, chip_px), NODATA, dtype=np.uint8)
    hh, ww = min(chip_px, h - row), min(chip_px, w - col)
    src_l = labels[row:row + hh, col:col + ww]
    keep = (region[row:row + hh, col:col + ww] == split) & (src_l != NODATA)
    out_l[:hh, :ww] = np.where(keep, src_l, NODATA)
    out_p[:, :hh, :ww] = np.where(keep[None], pixels[:, row:row + hh, col:col + ww], 0)
    return out_p, out_l


def assign_validation(split: np.ndarray, area: np.ndarray, *, share: float, rng: np.random.Generator,
                      code: int = VALIDATION) -> np.ndarray:
    """Turn a seeded ``share`` of each area's training chips (at least one where it has two) into ``code``
    chips (:data:`VALIDATION` by default; the calibration split is drawn the same way).

    Examples
    --------
    >>> s = assign_validation(np.zeros(10, np.int8), np.zeros(10, int), share=0.2, rng=np.random.default_rng(0))
    >>> int((s == VALIDATION).sum()), int((s == 0).sum())
    (2, 8)
    """
    if not 0.0 <= share < 1.0:
        raise InputError(f"`validation_share` {share} must lie in [0, 1), e.g. 0.15", param="validation_share")
    out = np.array(split, dtype=np.int8, copy=True)
    for a in np.unique(area):
        idx = np.flatnonzero((out == 0) & (area == a))
        if idx.size < 2 or share == 0:
            continue
        n = max(1, int(round(share * idx.size)))
        out[rng.choice(idx, size=min(n, idx.size - 1), replace=False)] = code
    return out
