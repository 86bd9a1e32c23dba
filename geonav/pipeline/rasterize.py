"""``rasterize``: vector labels -> per-class mask GeoTIFF on an image's grid (+ optional quicklook PNG).

Chains :func:`geonav.io.rasters.open_raster` (grid, validity), :func:`geonav.io.vectors.read_labels`
(labels in the raster CRS), :func:`geonav.core.masks.burn_labels` (masks, block by block, each block
burning only the polygons its STRtree query returns) and :class:`geonav.io.maskfile.MaskWriter` (atomic,
tiled, compressed output). Memory is bounded by the block size, not the image size.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from geonav.core.blocks import plan_blocks
from geonav.core.masks import burn_labels
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.maskfile import MaskWriter, check_mask_target
from geonav.io.quicklook import class_colors, preview_step, read_preview, save_quicklook
from geonav.io.rasters import RasterSource, open_raster
from geonav.io.vectors import read_labels

log = logging.getLogger(__name__)

__all__ = ["RasterizeSummary", "rasterize_labels", "image_validity", "QUICKLOOK_PX"]

ProgressFn = Callable[[float, float], None]

#: longer side of the quicklook PNG, in pixels
QUICKLOOK_PX = 1500


@dataclass(frozen=True)
class RasterizeSummary:
    """What :func:`rasterize_labels` wrote, and the pixel fractions it measured.

    ``fractions`` are fractions of *valid* image pixels: one entry per class in order, then
    ``unlabelled`` and ``overspecified``; ``pixels`` the matching pixel counts; ``polygons`` the number
    of label features per class whose envelope meets the image.
    """

    out_path: str
    grid: RasterGrid
    class_names: tuple[str, ...]
    polygons: tuple[int, ...]
    pixels: dict[str, int]
    fractions: dict[str, float]
    valid_pixels: int
    quicklook_path: str | None

    def table_rows(self) -> list[tuple[str, str, int, float]]:
        """Rows ``(name, polygons, pixels, fraction)`` for printing."""
        rows = [(n, str(p), self.pixels[n], self.fractions[n]) for n, p in zip(self.class_names, self.polygons)]
        rows.append(("unlabelled", "", self.pixels["unlabelled"], self.fractions["unlabelled"]))
        rows.append(("over-specified", "", self.pixels["overspecified"], self.fractions["overspecified"]))
        return rows


def image_validity(source: RasterSource, *, strip_px: int = 512) -> np.ndarray:
    """(H, W) bool validity of an open raster (nodata, masks, alpha), read in row strips."""
    grid = source.grid
    valid = np.empty(grid.shape, dtype=bool)
    for r0 in range(0, grid.height, strip_px):
        win = Window(r0, 0, min(strip_px, grid.height - r0), grid.width)
        _, v = source.read(win, boundless=False)
        valid[win.slices] = v
    return valid


def rasterize_labels(image_path: str | os.PathLike, out_path: str | os.PathLike, *,
                     labels_path: str | os.PathLike | None = None, class_field: str | None = None,
                     classes: str | Sequence[tuple[object, str]] | None = None,
                     label_files: Iterable[str | tuple[str, str]] = (), buffer_m: float | None = None,
                     buffer_field: str | None = None, labels_crs: str | None = None,
                     all_touched: bool = False, bands: str | Sequence[int] | None = None,
                     crs: str | None = None, quicklook_path: str | os.PathLike | None = None,
                     block_px: int = 1024, progress: ProgressFn | None = None) -> RasterizeSummary:
    """Burn vector labels onto the grid of ``image_path`` and write the mask GeoTIFF ``out_path``.

    Works block by block (memory bounded by ``block_px``, whatever the image size); the result is
    pixel-identical to burning the whole image at once.

    Parameters
    ----------
    image_path : path-like
        Any GDAL raster; its grid (CRS, transform, size) is the output grid, its nodata/mask/alpha the
        output's nodata (255 in every band).
    out_path : path-like
        Mask GeoTIFF: one uint8 band per class (band description = class name), last band ``labelled``.
    labels_path, class_field, classes, label_files, buffer_m, buffer_field, labels_crs
        See :func:`geonav.io.vectors.read_labels`.
    all_touched : bool
        Burn every pixel a polygon touches instead of pixel centres.
    bands : "1,2,3" or sequence of int, optional
        Bands whose validity counts (and shown in the quicklook).
    crs : CRS-like, optional
        CRS to assume for a raster without one.
    quicklook_path : path-like, optional
        Also write a PNG of the image with the masks coloured.
    block_px : int
        Block side in pixels.
    progress : callable(done, total), optional
        Called after each block.

    Returns
    -------
    RasterizeSummary

    Raises
    ------
    RasterReadError, MissingCRS, UnsupportedGeoreference, VectorReadError, ClassNameError, ExtentError,
    InputError
    """
    image_path = os.fspath(image_path)
    out_path = os.fspath(out_path)
    if os.path.abspath(out_path) == os.path.abspath(image_path):
        raise InputError(f"`out_path` {out_path} would overwrite the input image; choose another output name",
                         param="out_path")
    if block_px < 16:
        raise InputError(f"`block_px` {block_px} px is too small; use at least 16", param="block_px")
    check_mask_target(out_path, ())
    with open_raster(image_path, bands=bands, crs=crs) as src:
        grid = src.grid
        label_set = read_labels(grid, path=labels_path, class_field=class_field, classes=classes,
                                label_files=label_files, buffer_m=buffer_m, buffer_field=buffer_field,
                                labels_crs=labels_crs)
        k = len(label_set.class_names)
        step = preview_step(grid.height, grid.width, QUICKLOOK_PX) if quicklook_path is not None else 1
        block_px = max(step, block_px // step * step)  # blocks start on preview rows/cols
        preview = None
        if quicklook_path is not None:
            preview = np.zeros((k + 1, -(-grid.height // step), -(-grid.width // step)), dtype=bool)
        pixels = np.zeros(k + 2, dtype=np.int64)  # classes, unlabelled, overspecified
        n_valid = 0
        windows = [w for w, _ in plan_blocks(grid.height, grid.width, block_px=block_px)]
        # a sparse file's never-written blocks are nodata: not read, not burned, not written (they read
        # as nodata in the masks too); its temporaries are sized by its data
        from geonav.io.sparse import data_coverage
        cov = data_coverage(src.dataset)
        if not cov.full:
            n_all = len(windows)
            windows = [w for w in windows if cov.any_in(w)]
            log.info("%s: %d of %d blocks hold no data (a sparse file): skipped", image_path, n_all - len(windows),
                     n_all)
        tags = {"LRNAV_SOURCE_IMAGE": os.path.basename(image_path), "LRNAV_ALL_TOUCHED": str(bool(all_touched))}
        with MaskWriter(out_path, grid, label_set.class_names, tags=tags,
                        data_px=sum(w.height * w.width for w in windows)) as writer:
            for i, win in enumerate(windows):
                sub_grid = grid.window_grid(win)
                _, valid = src.read(win, boundless=False)
                masks = burn_labels(label_set.subset_bbox(sub_grid.bounds), sub_grid, all_touched=all_touched,
                                    valid=valid)
                writer.write(masks, win)
                over = masks.overspecified & valid
                pixels[:k] += masks.masks.reshape(k, -1).sum(axis=1)
                pixels[k] += int(masks.unlabelled.sum())
                pixels[k + 1] += int(over.sum())
                n_valid += int(valid.sum())
                if preview is not None:
                    r, c = win.row_off // step, win.col_off // step
                    m = masks.masks[:, ::step, ::step]
                    preview[:k, r:r + m.shape[1], c:c + m.shape[2]] = m
                    preview[k, r:r + m.shape[1], c:c + m.shape[2]] = over[::step, ::step]
                if progress is not None:
                    progress(i + 1, len(windows))
            if n_valid == 0:  # inside the writer: an all-nodata mask file is not left behind
                raise InputError(f"{image_path}: every pixel is nodata (nodata {src.dataset.nodata}), so no label "
                                 f"can be burned; check the image's nodata value (gdalinfo {image_path}) or its mask")
        log.info("wrote %s (%d classes + labelled, %s)", out_path, k, grid)
        if quicklook_path is not None:
            write_mask_quicklook(quicklook_path, src, label_set.class_names, preview[:k], preview[k],
                                 title=os.path.basename(out_path))
    names = label_set.class_names + ("unlabelled", "overspecified")
    denom = max(n_valid, 1)
    return RasterizeSummary(out_path=out_path, grid=grid, class_names=label_set.class_names,
                            polygons=label_set.subset_bbox(grid.bounds).counts, pixels={n: int(p) for n, p in zip(names, pixels)},
                            fractions={n: float(p) / denom for n, p in zip(names, pixels)}, valid_pixels=n_valid,
                            quicklook_path=os.fspath(quicklook_path) if quicklook_path is not None else None)


def write_mask_quicklook(path: str | os.PathLike, source: RasterSource, class_names: Sequence[str],
                         masks: np.ndarray, overspecified: np.ndarray, *, title: str | None = None) -> None:
    """PNG of the image with each class blended in its colour and over-specified pixels in magenta.

    ``masks`` (K, h, w) and ``overspecified`` (h, w) are on the preview grid of
    :func:`geonav.io.quicklook.read_preview` with ``max_side_px=QUICKLOOK_PX``.
    """
    rgb, valid, _ = read_preview(source, max_side_px=QUICKLOOK_PX)
    colors = class_colors(class_names)
    overlays = [(m, c, 0.45) for m, c in zip(masks, colors)]
    overlays.append((overspecified, (255, 0, 255), 0.7))
    legend = list(zip(class_names, colors)) + [("over-specified", (255, 0, 255))]
    save_quicklook(path, rgb, overlays, legend=legend, title=title, invalid=~valid)
