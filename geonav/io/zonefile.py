"""Reading exclusion and safety zones from any vector file (any CRS) into a raster's CRS.

Uses the label reader's helpers (:func:`geonav.io.vectors.read_layer`, reprojection with pyproj, ESRI
WKT recognised). Polygons are kept; lines and points are buffered by ``buffer_m`` metres (total width)
when given, else refused: a zone must have an area.
"""
from __future__ import annotations

import logging
import os

import numpy as np
import shapely

from geonav.errors import ExtentError, InputError
from geonav.grid import RasterGrid
from geonav.io.vectors import _to_grid_polygons, read_layer

log = logging.getLogger(__name__)

__all__ = ["read_zones", "read_zone_polygons"]


def read_zones(path: str | os.PathLike, grid: RasterGrid, *, kind: str = "exclusion",
               zones_crs=None, buffer_m: float | None = None) -> np.ndarray:
    """Zone polygons of a vector file, in ``grid.crs``.

    Parameters
    ----------
    path : path-like
        Any vector file OGR reads (GeoPackage, Shapefile, GeoJSON, KML, ...), first layer.
    grid : RasterGrid
        The cost raster's grid (target CRS; extent check).
    kind : str
        ``"exclusion"`` or ``"safety"`` (used in messages only).
    zones_crs : CRS-like, optional
        CRS to assume when the file has none.
    buffer_m : float, optional
        Width in metres for line and point zones.

    Returns
    -------
    ndarray of shapely geometries (object), shape (n,)

    Raises
    ------
    VectorReadError, MissingCRS
        Unreadable file, no CRS.
    InputError
        No polygon in the file, or lines/points without ``buffer_m``.
    ExtentError
        The zones do not overlap the raster (a safety file that misses the raster would block everything).
    """
    path = os.fspath(path)
    polys = read_zone_polygons(path, grid.crs, kind=kind, zones_crs=zones_crs, buffer_m=buffer_m)
    b = shapely.total_bounds(polys)
    gb = grid.bounds
    if not (b[0] < gb[2] and b[2] > gb[0] and b[1] < gb[3] and b[3] > gb[1]):
        raise ExtentError(f"{path}: the {kind} zones {tuple(round(float(v), 1) for v in b)} do not overlap the cost "
                          f"raster {tuple(round(v, 1) for v in gb)} (both in the raster CRS); check the file and its CRS")
    log.info("%s: %d %s polygon(s)", path, polys.size, kind)
    return polys


def read_zone_polygons(path: str | os.PathLike, crs, *, kind: str = "exclusion", zones_crs=None,
                       buffer_m: float | None = None) -> np.ndarray:
    """Zone polygons of a vector file in ``crs`` (no extent check; see :func:`read_zones`).

    Raises
    ------
    VectorReadError, MissingCRS, InputError
        As :func:`read_zones`.
    """
    from affine import Affine
    from pyproj import CRS

    path = os.fspath(path)
    target = RasterGrid(1, 1, Affine.identity(), CRS.from_user_input(crs))  # only its CRS is used
    geoms, _attrs, src_crs, _fields = read_layer(path, columns=[], labels_crs=zones_crs, crs_param="zones_crs")
    if geoms.size == 0:
        raise InputError(f"{path}: the {kind} zone file holds no features; give a file with polygons")
    widths = np.full(geoms.shape, np.nan if buffer_m is None else float(buffer_m))
    try:
        polys = _to_grid_polygons(geoms, widths, src_crs, target, path)
    except InputError:
        raise InputError(f"{path}: {kind} zones must be polygons; it holds lines or points "
                         "(buffer them first, e.g. in QGIS: Vector > Geoprocessing > Buffer)") from None
    polys = shapely.get_parts(polys)
    polys = polys[np.isin(shapely.get_type_id(polys), [3, 6]) & ~shapely.is_empty(polys)]
    if polys.size == 0:
        raise InputError(f"{path}: no {kind} polygons in the file; give a file with polygons")
    return polys
