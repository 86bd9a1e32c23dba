"""Resampling an in-memory grid onto another through GDAL's warper (no file is opened).

Here rather than in ``core`` because it calls GDAL (rasterio), which only ``geonav/io`` imports.
"""
from __future__ import annotations

import numpy as np

from geonav.grid import RasterGrid

__all__ = ["resample_max"]


def resample_max(src: np.ndarray, src_grid: RasterGrid, dst_grid: RasterGrid, *, fill: int) -> np.ndarray:
    """``src`` (uint8 on ``src_grid``) on ``dst_grid``: each cell takes the largest value of the source pixels it
    overlaps (GDAL ``max`` resampling, exact transformation: no approximation error); cells outside the source
    keep ``fill``.

    Parameters
    ----------
    src : ndarray of uint8, shape (h, w)
    src_grid, dst_grid : RasterGrid
    fill : int
        Value of destination cells that no source pixel covers.

    Returns
    -------
    ndarray of uint8, shape ``dst_grid.shape``
    """
    from rasterio.crs import CRS as RioCRS
    from rasterio.warp import Resampling, reproject

    s = np.ascontiguousarray(src, dtype=np.uint8)
    if s.shape != src_grid.shape:
        raise ValueError(f"resample_max: source {s.shape} does not match its grid {src_grid.shape}")
    dst = np.full(dst_grid.shape, fill, dtype=np.uint8)
    reproject(s, dst, src_transform=src_grid.transform, src_crs=RioCRS.from_wkt(src_grid.crs.to_wkt()),
              dst_transform=dst_grid.transform, dst_crs=RioCRS.from_wkt(dst_grid.crs.to_wkt()),
              resampling=Resampling.max, init_dest_nodata=False, src_nodata=None, dst_nodata=None,
              tolerance=0.0)
    return dst
