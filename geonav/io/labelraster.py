"""Label rasters: a class raster or a 0/255 mask on an image's grid, with a value map (``255=building``).

Datasets such as Inria's aerial labelling set ship their labels as a raster beside the image, not as
polygons. :func:`read_label_raster` reads band 1 of such a raster as class masks on the image's grid:
the value map (``classes``, ``"255=building"`` or ``"1=forest,2=water"``) names the classes; every other
value is unlabelled (no class), the raster's nodata is invalid. The raster must lie on the image's own
grid (same size, transform and CRS). When the image is resampled to a GSD (``target``), the labels are
resampled with it through GDAL: ``mode`` (the most frequent value) when the pixels grow, ``nearest``
when they shrink, so no value that is not in the raster appears.

(A masks GeoTIFF written by ``lrnav-geo rasterize`` is recognised by its last band, described
``labelled``, and read by :func:`geonav.io.maskfile.read_masks_tif` instead.)
"""
from __future__ import annotations

import os

import numpy as np
import rasterio

from geonav.core.masks import LabelMasks
from geonav.errors import InputError
from geonav.grid import RasterGrid

__all__ = ["read_label_raster", "is_label_raster"]


def is_label_raster(path: str | os.PathLike) -> bool:
    """True for a raster that is not a masks GeoTIFF of ``rasterize`` (no ``labelled`` last band)."""
    from geonav.io.maskfile import LABELLED_BAND
    try:
        with rasterio.open(path) as ds:
            return not (ds.count >= 2 and ds.descriptions[-1] == LABELLED_BAND)
    except rasterio.errors.RasterioIOError:
        return False


def read_label_raster(path: str | os.PathLike, image_grid: RasterGrid, classes, *,
                      target: RasterGrid | None = None, image: str = "the image") -> LabelMasks:
    """Class masks from a label raster (see the module docstring).

    Parameters
    ----------
    path : path-like
        The label raster (band 1 is read).
    image_grid : RasterGrid
        The image's own (native) grid, which the raster must share.
    classes : str or sequence of (value, name)
        Value map, e.g. ``"255=building"``; several values may share a name.
    target : RasterGrid, optional
        The grid the image is read on (resampled to a GSD); default ``image_grid``.
    image : str
        The image's name, for messages.

    Returns
    -------
    LabelMasks
        On ``target``; ``valid`` False where the raster is nodata.

    Raises
    ------
    InputError
        No value map; a raster on another grid; a value of the map that no pixel holds.
    """
    from geonav.io.rasters import grid_of
    from geonav.io.vectors import parse_class_map
    path = os.fspath(path)
    pairs = parse_class_map(classes)
    if not pairs:
        raise InputError(f"{path} is a label raster: say what its values mean with `classes`, e.g. `classes` "
                         f"255=building (or 1=forest,2=water)", param="classes")
    try:
        values = [(float(v), n) for v, n in pairs]
    except ValueError:
        bad = next(v for v, _ in pairs if not _is_number(v))
        raise InputError(f"{path}: `classes` value {bad!r} is not a number; a label raster's value map is "
                         f"VALUE=NAME with numeric values, e.g. 255=building", param="classes") from None
    names = tuple(dict.fromkeys(n for _, n in values))
    with rasterio.open(path) as ds:
        grid = grid_of(ds, path=path)
        if not grid.same_as(image_grid):
            raise InputError(f"{path} ({grid!r}) is not on the grid of {image} ({image_grid!r}); a label raster "
                             f"must have the image's size, transform and CRS: warp it first, e.g. gdalwarp -r "
                             f"near -te ... -ts ... {os.path.basename(path)} labels_on_image.tif")
        nodata = ds.nodata
        native = ds.read(1)
        present = set(np.unique(native).tolist())
        missing = [v for v, _ in values if v not in present]
        if missing:
            raise InputError(f"{path}: no pixel holds the value(s) {', '.join(f'{v:g}' for v in missing)} of "
                             f"`classes`; its values are {', '.join(f'{v:g}' for v in sorted(present)[:12])}"
                             f"{' ...' if len(present) > 12 else ''}; fix the value map", param="classes")
        if target is None or target.same_as(grid):
            data = native
        else:
            data = _resampled(ds, grid, target)
    masks = np.zeros((len(names),) + data.shape, dtype=bool)
    for v, n in values:
        masks[names.index(n)] |= data == v
    valid = np.ones(data.shape, dtype=bool) if nodata is None else data != nodata
    masks &= valid[None]
    return LabelMasks(masks=masks, class_names=names, valid=valid)


def _resampled(ds, grid: RasterGrid, target: RasterGrid) -> np.ndarray:
    from rasterio.enums import Resampling
    from rasterio.vrt import WarpedVRT
    method = Resampling.mode if max(target.res) > max(grid.res) else Resampling.nearest
    crs = rasterio.crs.CRS.from_wkt(target.crs.to_wkt())
    with WarpedVRT(ds, crs=crs, transform=target.transform, width=target.width, height=target.height,
                   resampling=method) as vrt:
        return vrt.read(1)


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True
