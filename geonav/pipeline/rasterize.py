"""``rasterize``: vector labels -> per-class mask GeoTIFF on an image's grid (+ optional quicklook PNG).

Chains :func:`geonav.io.rasters.open_raster` (grid, validity), :func:`geonav.io.vectors.read_labels`
(labels in the raster CRS), :func:`geonav.core.masks.burn_labels` (masks) and
:func:`geonav.io.maskfile.write_masks_tif` (atomic, tiled, compressed output).
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np

from geonav.core.masks import LabelMasks, burn_labels
from geonav.grid import RasterGrid, Window
from geonav.io.maskfile import check_mask_target, write_masks_tif
from geonav.io.rasters import RasterSource, open_raster
from geonav.io.vectors import read_labels

log = logging.getLogger(__name__)

__all__ = ["RasterizeSummary", "rasterize_labels", "image_validity"]

ProgressFn = Callable[[float, float], None]


@dataclass(frozen=True)
class RasterizeSummary:
    """What :func:`rasterize_labels` wrote, and the pixel fractions it measured.

    ``fractions`` are fractions of *valid* image pixels: one entry per class in order, then
    ``unlabelled`` and ``overspecified``; ``pixels`` the matching pixel counts.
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
                     progress: ProgressFn | None = None) -> RasterizeSummary:
    """Burn vector labels onto the grid of ``image_path`` and write the mask GeoTIFF ``out_path``.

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
    progress : callable(done, total), optional
        Called after each class is burned.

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
        from geonav.errors import InputError
        raise InputError(f"-o {out_path} would overwrite the input image; choose another output name")
    check_mask_target(out_path, ())
    with open_raster(image_path, bands=bands, crs=crs) as src:
        grid = src.grid
        label_set = read_labels(grid, path=labels_path, class_field=class_field, classes=classes,
                                label_files=label_files, buffer_m=buffer_m, buffer_field=buffer_field,
                                labels_crs=labels_crs)
        check_mask_target(out_path, label_set.class_names)
        valid = image_validity(src)
        masks = burn_labels(label_set, grid, all_touched=all_touched, valid=valid, progress=progress)
        write_masks_tif(out_path, masks, grid, tags={"LRNAV_SOURCE_IMAGE": os.path.basename(image_path),
                                                     "LRNAV_ALL_TOUCHED": str(bool(all_touched))})
        log.info("wrote %s (%d classes + labelled, %s)", out_path, len(masks.class_names), grid)
        if quicklook_path is not None:
            write_mask_quicklook(quicklook_path, src, masks, title=os.path.basename(out_path))
    n_valid = int(valid.sum())
    fr = masks.fractions()
    pixels = {n: int(masks.masks[k].sum()) for k, n in enumerate(masks.class_names)}
    pixels["unlabelled"] = int(masks.unlabelled.sum())
    pixels["overspecified"] = int((masks.overspecified & masks.valid).sum())
    return RasterizeSummary(out_path=out_path, grid=grid, class_names=masks.class_names,
                            polygons=label_set.counts, pixels=pixels, fractions=fr, valid_pixels=n_valid,
                            quicklook_path=os.fspath(quicklook_path) if quicklook_path is not None else None)


def write_mask_quicklook(path: str | os.PathLike, source: RasterSource, masks: LabelMasks, *,
                         title: str | None = None, max_side_px: int = 1500) -> None:
    """PNG of the image with each class blended in its colour and over-specified pixels in magenta."""
    from geonav.io.quicklook import class_colors, read_preview, save_quicklook
    rgb, valid, step = read_preview(source, max_side_px=max_side_px)
    colors = class_colors(masks.class_names)
    overlays = [(m[::step, ::step], c, 0.45) for m, c in zip(masks.masks, colors)]
    over = masks.overspecified[::step, ::step]
    overlays.append((over, (255, 0, 255), 0.7))
    legend = list(zip(masks.class_names, colors)) + [("over-specified", (255, 0, 255))]
    save_quicklook(path, rgb, overlays, legend=legend, title=title, invalid=~valid)
