"""Quicklook PNG of a training set: split regions and sampled patch centres over the images.

Train regions are tinted green, test red, calibration blue; the centre of each sampled patch is a
dot (train yellow, test white, calibration cyan). Several images are laid side by side, left to right in
``image_id`` order. Drawing goes through :func:`geonav.io.quicklook.save_quicklook`.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from geonav.io.datasetfile import TrainingSet
from geonav.io.quicklook import preview_step, save_quicklook

__all__ = ["SPLIT_COLORS", "CHIP_SPLIT_COLORS", "save_dataset_quicklook", "save_chips_quicklook"]

#: split code -> (region tint, centre dot) colours
SPLIT_COLORS = {0: ((40, 200, 40), (255, 255, 0)), 1: ((230, 40, 40), (255, 255, 255)), 2: ((40, 90, 240), (0, 255, 255))}
_GAP_PX = 6


def save_dataset_quicklook(path: str | os.PathLike, images: Sequence[np.ndarray], valid: Sequence[np.ndarray],
                           regions: Sequence[np.ndarray], ts: TrainingSet, *, max_side_px: int = 1200) -> None:
    """Write the quicklook PNG (atomically).

    Parameters
    ----------
    path : path-like
        Output ``.png``.
    images : sequence of ndarray, shape (C, H, W), any dtype (non-uint8 is stretched for display)
        The images, in ``image_id`` order (the first three bands are shown; one band is shown grey).
    valid : sequence of ndarray of bool, shape (H, W)
    regions : sequence of ndarray of int8, shape (H, W)
        Split region of each pixel (0 train, 1 test, 2 calibration).
    ts : TrainingSet
        Its ``rows``, ``cols``, ``image_id`` and ``split`` are drawn.
    max_side_px : int
        Each image is decimated so its longer side is at most this.
    """
    step = max(preview_step(im.shape[1], im.shape[2], max_side_px) for im in images)
    tiles = [np.ascontiguousarray(_rgb(im[:, ::step, ::step], v[::step, ::step])) for im, v in zip(images, valid)]
    height = max(t.shape[1] for t in tiles)
    width = sum(t.shape[2] for t in tiles) + _GAP_PX * (len(tiles) - 1)
    rgb = np.full((3, height, width), 255, dtype=np.uint8)
    invalid = np.zeros((height, width), dtype=bool)
    tint = {s: np.zeros((height, width), dtype=bool) for s in SPLIT_COLORS}
    dots = {s: np.zeros((height, width), dtype=bool) for s in SPLIT_COLORS}
    x0 = 0
    for i, tile in enumerate(tiles):
        h, w = tile.shape[1:]
        rgb[:, :h, x0:x0 + w] = tile
        invalid[:h, x0:x0 + w] = ~valid[i][::step, ::step]
        reg = regions[i][::step, ::step]
        for s in SPLIT_COLORS:
            tint[s][:h, x0:x0 + w] = reg == s
        sel = ts.image_id == i
        r = np.minimum(ts.rows[sel] // step, h - 1)
        c = np.minimum(ts.cols[sel] // step, w - 1) + x0
        for s in SPLIT_COLORS:
            m = ts.split[sel] == s
            dots[s][r[m], c[m]] = True
        x0 += w + _GAP_PX
    overlays = [(tint[s], SPLIT_COLORS[s][0], 0.25) for s in SPLIT_COLORS]
    overlays += [(_dilate(dots[s]), SPLIT_COLORS[s][1], 1.0) for s in SPLIT_COLORS]
    n = {s: int(np.count_nonzero(ts.split == s)) for s in SPLIT_COLORS}
    legend = [(f"train ({n[0]})", SPLIT_COLORS[0][0]), (f"test ({n[1]})", SPLIT_COLORS[1][0]),
              (f"calibration ({n[2]})", SPLIT_COLORS[2][0])]
    title = f"Method {ts.method}, {len(ts)} patches of {ts.patch_px} px, classes {', '.join(ts.class_names)}"
    save_quicklook(path, rgb, overlays, legend=legend, title=title, invalid=invalid)


def _rgb(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    image = image[:3] if image.shape[0] >= 3 else np.repeat(image[:1], 3, axis=0)
    if image.dtype != np.uint8:  # 12-bit, int16, reflectance: a percentile stretch for display
        from geonav.io.quicklook import stretch_to_uint8
        image = stretch_to_uint8(image, valid)
    return image


def _dilate(mask: np.ndarray) -> np.ndarray:
    """Grow each dot to a 3x3 square so it stays visible."""
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    grown = out.copy()
    grown[:, 1:] |= out[:, :-1]
    grown[:, :-1] |= out[:, 1:]
    return grown


#: chip split code -> tint (train, test, calibration, validation)
CHIP_SPLIT_COLORS = {0: (40, 200, 40), 1: (230, 40, 40), 2: (40, 90, 240), 3: (240, 170, 30)}


def save_chips_quicklook(path: str | os.PathLike, chips_path: str | os.PathLike, *, max_side_px: int = 1400) -> None:
    """Write a PNG of a chips set: every image rebuilt from its chips, each chip tinted by its split
    (train green, test red, calibration blue, validation orange), the first class's pixels in yellow,
    images side by side in file order (atomically).
    """
    from geonav.io.chipfile import read_chips
    cs = read_chips(chips_path)
    imgs = cs.meta["images"]
    s = cs.chip_px
    step = max(preview_step(im["height"], im["width"], max_side_px // max(1, min(len(imgs), 3))) for im in imgs)
    tiles = []
    for i, im in enumerate(imgs):
        h, w = -(-im["height"] // s) * s, -(-im["width"] // s) * s
        px = np.zeros((cs.pixels.shape[1], h, w), dtype=cs.pixels.dtype)
        lab = np.full((h, w), 255, np.uint8)
        split = np.full((h, w), -1, np.int8)
        for n in np.flatnonzero(cs.image_id == i):
            r, c = int(cs.rows[n]), int(cs.cols[n])
            px[:, r:r + s, c:c + s] = cs.pixels[n]
            lab[r:r + s, c:c + s] = cs.labels[n]
            split[r:r + s, c:c + s] = cs.split[n]
        tiles.append((px[:, ::step, ::step], lab[::step, ::step], split[::step, ::step]))
    height = max(t[0].shape[1] for t in tiles)
    width = sum(t[0].shape[2] for t in tiles) + _GAP_PX * (len(tiles) - 1)
    rgb = np.full((3, height, width), 255, dtype=np.uint8)
    invalid = np.zeros((height, width), dtype=bool)
    tint = {k: np.zeros((height, width), dtype=bool) for k in CHIP_SPLIT_COLORS}
    first = np.zeros((height, width), dtype=bool)
    x0 = 0
    for px, lab, split in tiles:
        h, w = lab.shape
        ok = lab != 255
        rgb[:, :h, x0:x0 + w] = _rgb(px, ok)
        invalid[:h, x0:x0 + w] = ~ok
        for k in CHIP_SPLIT_COLORS:
            tint[k][:h, x0:x0 + w] = split == k
        first[:h, x0:x0 + w] = lab == 0
        x0 += w + _GAP_PX
    overlays = [(tint[k], CHIP_SPLIT_COLORS[k], 0.22) for k in CHIP_SPLIT_COLORS]
    overlays.append((first, (255, 230, 0), 0.45))
    n = cs.meta["counts"]["chips"]
    legend = [(f"train ({n['train']})", CHIP_SPLIT_COLORS[0]), (f"validation ({n['validation']})", CHIP_SPLIT_COLORS[3]),
              (f"test ({n['test']})", CHIP_SPLIT_COLORS[1]), (f"calibration ({n['calibration']})", CHIP_SPLIT_COLORS[2]),
              (cs.class_names[0], (255, 230, 0))]
    title = (f"{len(cs)} chips of {s} px at {cs.meta['gsd_m']:.3g} m, {len(imgs)} image(s), "
             f"{len(cs.meta['areas'])} area(s), classes {', '.join(cs.class_names)}")
    save_quicklook(path, rgb, overlays, legend=legend, title=title, invalid=invalid)
