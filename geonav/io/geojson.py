"""Route files: RFC 7946 GeoJSON (EPSG:4326 lon/lat) and, optionally, a GeoPackage in the raster CRS.

The FeatureCollection holds one ``LineString`` per leg (``"leg": 1, 2, ...``, ``"name": "leg 1"``) and one for the
whole route (``"leg": 0``, ``"name": "route"``), vertices at pixel centres. Properties: ``length_m``, ``cost``, ``time_s``,
``energy_kj``, ``leg``, ``share_low_confidence``, ``share_high_cost`` (+ battery fields on the whole
route), and the risk report's when there is one (``expected_m_<class>``, ``hazard_p_max``,
``hazard_m_p10/p25/p50``, ``hazard_classes``: :mod:`geonav.core.risk`). A foreign member ``"lrnav"``
records the cost raster, its CRS, the connectivity and profile. Both files are written atomically; so
is the optional risk-points layer (:func:`write_risk_points`).
"""
from __future__ import annotations

import json
import logging
import os
import re
from typing import Any

import numpy as np
from pyproj import CRS, Transformer

from geonav.core.route import Route
from geonav.errors import InputError, VectorReadError
from geonav.grid import RasterGrid
from geonav.io.atomic import atomic_path

log = logging.getLogger(__name__)

__all__ = ["route_feature_collection", "write_route", "read_route", "RouteFile", "write_risk_points",
           "risk_points_path"]

_WGS84 = CRS.from_epsg(4326)


def route_feature_collection(route: Route, grid: RasterGrid, *, meta: dict | None = None) -> dict:
    """The route as a GeoJSON FeatureCollection dict (lon/lat, 9 decimals ≈ 0.1 mm)."""
    to_ll = Transformer.from_crs(grid.crs, _WGS84, always_xy=True)
    feats = []
    for lg in route.legs:
        feats.append(_feature(lg.rows, lg.cols, lg.properties(), grid, to_ll))
    feats.append(_feature(route.rows, route.cols, route.properties(), grid, to_ll))
    fc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
    if meta:
        fc["lrnav"] = meta
    return fc


def _feature(rows, cols, props, grid: RasterGrid, to_ll: Transformer) -> dict:
    x, y = grid.xy(rows, cols)
    lon, lat = to_ll.transform(x, y)
    coords = [[round(float(a), 9), round(float(b), 9)] for a, b in zip(lon, lat)]
    if len(coords) == 1:  # start == goal: a degenerate but valid LineString needs two positions
        coords = coords * 2
    return {"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": props}


def _dumps(fc: dict) -> str:
    """``json.dumps(fc, indent=1)``, except that each geometry's coordinates are one line: the same JSON
    values, written by the C encoder (an indented dump of a long route's vertices is the pure-Python
    encoder, one call per number: most of the time ``route`` spends writing its output)."""
    coords, feats = [], []
    for ft in fc.get("features", []):
        geom = ft.get("geometry") or {}
        if "coordinates" in geom:
            ft = {**ft, "geometry": {**geom, "coordinates": f"@@lrnav-coordinates-{len(coords)}@@"}}
            coords.append(json.dumps(geom["coordinates"]))
        feats.append(ft)
    text = json.dumps({**fc, "features": feats}, indent=1)
    return re.sub(r'"@@lrnav-coordinates-(\d+)@@"', lambda m: coords[int(m.group(1))], text)


def write_route(path: str | os.PathLike, route: Route, grid: RasterGrid, *, meta: dict | None = None,
                gpkg: str | os.PathLike | None = None) -> dict:
    """Write the route GeoJSON (and optionally a GeoPackage in the raster CRS); returns the dict written.

    The GeoJSON is RFC 7946: EPSG:4326 lon/lat, one LineString per leg plus the whole route, with
    ``length_m``, ``cost``, ``time_s``, ``energy_kj`` and the low-confidence / high-cost shares.

    Parameters
    ----------
    path : path-like
        The GeoJSON file (written atomically).
    route : Route
        From :func:`geonav.route_on_array` or :func:`geonav.route_on_raster`.
    grid : RasterGrid
        The grid the route's pixel rows and columns refer to.
    meta : dict, optional
        Recorded in the file's top-level ``lrnav`` member.
    gpkg : path-like, optional
        Also a GeoPackage in the grid's CRS.

    Raises
    ------
    InputError
        The output folder does not exist.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, route_on_array, write_route
    >>> grid = RasterGrid(20, 20, Affine(1.0, 0, 300000.0, 0, -1.0, 5000020.0), CRS.from_epsg(32619))
    >>> route = route_on_array(np.ones((20, 20), np.float32), grid, [grid.xy(0, 0), grid.xy(19, 19)])
    >>> fc = write_route(os.path.join(tempfile.mkdtemp(), "route.geojson"), route, grid)
    >>> fc["type"], [f["properties"]["name"] for f in fc["features"]]
    ('FeatureCollection', ['leg 1', 'route'])
    """
    fc = route_feature_collection(route, grid, meta=meta)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(_dumps(fc))
    if gpkg is not None:
        import geopandas as gpd
        import shapely
        lines, props = [], []
        for rows, cols, p in [(lg.rows, lg.cols, lg.properties()) for lg in route.legs] + \
                [(route.rows, route.cols, route.properties())]:
            x, y = grid.xy(rows, cols)
            xy = np.column_stack([x, y])
            lines.append(shapely.linestrings(xy if len(xy) > 1 else np.vstack([xy, xy])))
            props.append(dict(p))
        gdf = gpd.GeoDataFrame(props, geometry=lines, crs=grid.crs.to_wkt())
        with atomic_path(gpkg) as tmp:
            gdf.to_file(tmp, driver="GPKG", layer="route")
    return fc


def risk_points_path(route_path: str | os.PathLike) -> str:
    """Where a route's risk points go: ``route.geojson`` -> ``route_risk.geojson`` (its ``.qml`` beside it)."""
    stem, _ = os.path.splitext(os.fspath(route_path))
    return stem + "_risk.geojson"


def write_risk_points(path: str | os.PathLike, points, grid: RasterGrid, *, meta: dict | None = None) -> tuple[str, str]:
    """Write a route's risk points (:class:`geonav.core.risk.RiskPoint`) as RFC 7946 GeoJSON Points
    (EPSG:4326 lon/lat, the pixel centres) with ``rank``, ``hazard_p``, ``class``, ``leg``, ``along_m``,
    and a QGIS style beside it (``.qml``: circles graduated on ``hazard_p``, labelled). Atomic.

    Returns ``(geojson path, qml path)``.
    """
    from geonav.io.qml import write_risk_points_qml
    to_ll = Transformer.from_crs(grid.crs, _WGS84, always_xy=True)
    feats = []
    for p in points:
        x, y = grid.xy(p.row, p.col)
        lon, lat = to_ll.transform(x, y)
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(float(lon), 9),
                                                                                       round(float(lat), 9)]},
                      "properties": p.properties()})
    fc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
    if meta:
        fc["lrnav"] = meta
    path = os.fspath(path)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(fc, f, indent=1)
    return path, write_risk_points_qml(path)


class RouteFile:
    """A route read back: per-leg lon/lat vertex arrays and properties.

    ``crs`` is the CRS the file's coordinates were written in: EPSG:4326 (lon/lat) for RFC 7946 GeoJSON,
    or the CRS named by an old-style (2008) ``"crs"`` member, e.g. a route edited and saved in QGIS in a
    projected CRS; the vertices here are always lon/lat.
    """

    def __init__(self, path: str, legs: list[tuple[np.ndarray, dict]], whole: tuple[np.ndarray, dict] | None,
                 meta: dict, crs: CRS | None = None) -> None:
        self.path = path
        self.legs = legs
        self.whole = whole
        self.meta = meta
        self.crs = _WGS84 if crs is None else crs

    @property
    def planned_crs(self) -> CRS | None:
        """The CRS of the cost raster the route was planned on (``lrnav.raster_crs``), if recorded."""
        text = self.meta.get("raster_crs")
        if not text:
            return None
        try:
            return CRS.from_user_input(text)
        except Exception:  # noqa: BLE001 - a foreign or damaged member: unknown
            return None


def read_route(path: str | os.PathLike) -> RouteFile:
    """Read a route GeoJSON written by :func:`write_route` (or any LineString FeatureCollection).

    Raises
    ------
    VectorReadError
        Not a file, not JSON, or no LineString features.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise VectorReadError(f"{path}: no such route file; check the path (write one with lrnav-geo route)")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VectorReadError(f"{path}: not a GeoJSON file ({type(exc).__name__}); give a route written by lrnav-geo route") from None
    feats = data.get("features") if isinstance(data, dict) else None
    if not isinstance(feats, list):
        raise VectorReadError(f"{path}: not a GeoJSON FeatureCollection; give a route written by lrnav-geo route")
    src_crs = _crs_member(data.get("crs"), path)
    to_ll = None
    if src_crs is not None and not _is_lonlat(src_crs):
        to_ll = Transformer.from_crs(src_crs, _WGS84, always_xy=True)
    legs, whole = [], None
    for ft in feats:
        geom = (ft or {}).get("geometry") or {}
        if geom.get("type") != "LineString":
            continue
        xy = np.asarray(geom.get("coordinates"), dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] < 2:
            raise VectorReadError(f"{path}: a LineString has malformed coordinates")
        if to_ll is not None:
            lon, lat = to_ll.transform(xy[:, 0], xy[:, 1])
            xy = np.column_stack([lon, lat])
        props = dict(ft.get("properties") or {})
        if props.get("leg") in (0, "0", "all") or props.get("name") == "route":
            whole = (xy[:, :2], props)
        else:
            legs.append((xy[:, :2], props))
    if not legs and whole is not None:
        legs = [whole]
    if not legs:
        raise InputError(f"{path}: no LineString features; give a route written by lrnav-geo route")
    return RouteFile(path, legs, whole, dict(data.get("lrnav") or {}), src_crs)


def _crs_member(member, path: str) -> CRS | None:
    """The CRS of an old-style GeoJSON ``"crs"`` member (``{"type": "name", "properties": {"name": ...}}``)."""
    if member is None:
        return None
    name = (member.get("properties") or {}).get("name") if isinstance(member, dict) else None
    try:
        return CRS.from_user_input(name)
    except Exception:  # noqa: BLE001 - any unreadable member is the same user mistake
        raise VectorReadError(f"{path}: its \"crs\" member {member!r} names no CRS pyproj understands; save the "
                              "route as RFC 7946 GeoJSON (lon/lat, no crs member)") from None


def _is_lonlat(crs: CRS) -> bool:
    """WGS 84 lon/lat, whatever its axis order (``CRS84``, ``EPSG:4326``): GeoJSON writers put lon first."""
    return crs.equals(_WGS84, ignore_axis_order=True)
