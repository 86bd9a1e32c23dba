"""The class-mask GeoTIFF written by ``lrnav-geo rasterize``, and reading it back.

File layout: the image's exact grid; one uint8 band per class in class order (1 = class present,
0 = absent), each band's description set to the class name; a last band described ``labelled``
(1 where any class covers the pixel). Pixels where the image has no data are :data:`MASK_NODATA` (255)
in every band. A Cloud-Optimized GeoTIFF (tiled, DEFLATE, overviews by nearest value), written atomically.

API: :func:`write_masks_tif` ``(path, label_masks, grid)``, :class:`MaskWriter` (the same, block by
block) and :func:`read_masks_tif` ``(path) -> (LabelMasks, RasterGrid)``.
"""
from __future__ import annotations

import os

import numpy as np
from rasterio.enums import Resampling

from geonav.core.masks import LabelMasks
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.geotiff import GeoTiffWriter

__all__ = ["MASK_NODATA", "LABELLED_BAND", "MaskWriter", "write_masks_tif", "read_masks_tif", "masks_to_bands",
           "check_mask_target"]

#: value of image-nodata pixels in every band of a mask file
MASK_NODATA = 255
#: description of the last band
LABELLED_BAND = "labelled"


def masks_to_bands(label_masks: LabelMasks) -> np.ndarray:
    """(K+1, H, W) uint8: class bands then ``labelled``; :data:`MASK_NODATA` where the image is invalid."""
    k = len(label_masks.class_names)
    bands = np.empty((k + 1,) + label_masks.shape, dtype=np.uint8)
    bands[:k] = label_masks.masks
    bands[k] = label_masks.labelled
    bands[:, ~label_masks.valid] = MASK_NODATA
    return bands


class MaskWriter:
    """Write a mask GeoTIFF block by block: ``with MaskWriter(path, grid, names) as w: w.write(masks, window)``.

    The file appears at ``path`` only when the ``with`` block ends without error (atomic).

    Raises
    ------
    InputError
        A class is named ``labelled``, the output folder does not exist, or a block does not match.
    """

    def __init__(self, path: str | os.PathLike, grid: RasterGrid, class_names, *, tags: dict | None = None,
                 data_px: int | None = None) -> None:
        check_mask_target(path, class_names)
        self.class_names = tuple(class_names)
        all_tags = {"LRNAV_CLASSES": ",".join(self.class_names), "LRNAV_KIND": "label-masks"}
        all_tags.update(tags or {})
        self._writer = GeoTiffWriter(path, grid, count=len(self.class_names) + 1, dtype="uint8",
                                     nodata=MASK_NODATA, band_names=list(self.class_names) + [LABELLED_BAND],
                                     tags=all_tags, cog=True, skip_empty=True, data_px=data_px,
                                     overview_resampling=Resampling.nearest)  # 0/1 classes: no blending

    def __enter__(self) -> "MaskWriter":
        self._writer.__enter__()
        return self

    def write(self, label_masks: LabelMasks, window: Window | None = None) -> None:
        """Write the masks of one block (``window`` default: the whole grid)."""
        if label_masks.class_names != self.class_names:
            raise InputError(f"block classes {label_masks.class_names} differ from the file's {self.class_names}")
        self._writer.write(masks_to_bands(label_masks), window)

    def __exit__(self, exc_type, exc, tb) -> bool:
        return self._writer.__exit__(exc_type, exc, tb)


def write_masks_tif(path: str | os.PathLike, label_masks: LabelMasks, grid: RasterGrid, *,
                    tags: dict | None = None) -> None:
    """Write ``label_masks`` as a mask GeoTIFF on ``grid`` (atomic; see the module docstring).

    Raises
    ------
    InputError
        The masks do not match the grid, or a class is named ``labelled``.
    """
    if label_masks.shape != grid.shape:
        raise InputError(f"masks {label_masks.shape} do not match the grid {grid.shape}")
    with MaskWriter(path, grid, label_masks.class_names, tags=tags) as w:
        w.write(label_masks)


def check_mask_target(path: str | os.PathLike, class_names) -> None:
    """Refuse early what :func:`write_masks_tif` would refuse late: a class named ``labelled``, a
    missing output folder.

    Raises
    ------
    InputError
    """
    if LABELLED_BAND in tuple(class_names):
        raise InputError(f"class name {LABELLED_BAND!r} is reserved for the last band of {os.fspath(path)}; "
                         f"rename that class")
    parent = os.path.dirname(os.path.abspath(os.fspath(path)))
    if not os.path.isdir(parent):
        raise InputError(f"{os.fspath(path)}: output folder {parent} does not exist; create it first")


def read_masks_tif(path: str | os.PathLike) -> tuple[LabelMasks, RasterGrid]:
    """Read a mask GeoTIFF written by :func:`write_masks_tif`.

    Class names come from the band descriptions; the last band must be ``labelled``. Pixels equal to
    :data:`MASK_NODATA` are invalid (``LabelMasks.valid`` False, no class).

    Raises
    ------
    RasterReadError, InputError
        Not readable, or not a mask file (no ``labelled`` last band, values other than 0/1/255).
    """
    from geonav.io.rasters import open_raster
    path = os.fspath(path)
    with open_raster(path) as src:
        desc = src.dataset.descriptions
        if src.dataset.count < 2 or desc[-1] != LABELLED_BAND:
            raise InputError(f"{path} is not a mask file from 'lrnav-geo rasterize' (its last band is not "
                             f"described {LABELLED_BAND!r}); rasterize the labels first")
        names = tuple(d or f"class{i + 1}" for i, d in enumerate(desc[:-1]))
        data = src.dataset.read()
        grid = src.grid
    bad = (data != 0) & (data != 1) & (data != MASK_NODATA)
    if bad.any():
        raise InputError(f"{path} holds values other than 0, 1 and {MASK_NODATA}; it is not a mask file")
    valid = ~(data == MASK_NODATA).any(axis=0)
    masks = (data[:-1] == 1) & valid[None]
    return LabelMasks(masks=masks, class_names=names, valid=valid), grid
