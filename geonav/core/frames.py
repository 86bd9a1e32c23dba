"""The robot's local metric map frame, poses along a route, and the maths of frames (pure pyproj / numpy).

**The map frame.** A Nav2 map lives in a local Cartesian frame in metres. lrnav-geo's frame is a projected
CRS in metres (the cost raster's own when it is one, else the UTM zone of the raster's centre) shifted
so that the map's lower-left corner is ``(0, 0)``::

    x = X - origin_x,   y = Y - origin_y        (X, Y: easting, northing in the frame's CRS)

so ``x`` points to grid east, ``y`` to grid north (ROS REP 103's ENU convention), and ``map.yaml``'s
``origin`` -- the lower-left corner of the lower-left pixel -- is ``[0, 0, 0]``. ``frame.json`` holds the
CRS and ``origin_x``, ``origin_y``, so a pose ``(x, y)`` goes back to coordinates with
:meth:`MapFrame.to_crs`.

**Yaw** is in radians, counter-clockwise from +x (grid east): 0 faces east, pi/2 north
(REP 103). Grid north differs from true north by the grid convergence (:func:`grid_convergence_deg`):
a compass heading ``h`` (radians clockwise from true north) is ``yaw = pi/2 - h + convergence``.

**Poses along a route** (:func:`path_poses`): points every ``spacing_m`` metres of arc length along each
leg, the leg's ends always included; each pose faces the next one (the last faces along the last segment).

>>> import numpy as np
>>> xy, yaw = path_poses(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 5.0)
>>> xy.tolist(), np.round(yaw, 4).tolist()
([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0], [10.0, 10.0]], [0.0, 0.0, 1.5708, 1.5708, 1.5708])
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from affine import Affine
from pyproj import CRS, Proj, Transformer

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["MapFrame", "covering_window", "crs_label", "utm_crs_for", "is_metric_projected", "choose_frame_crs",
           "metric_grid", "path_poses", "yaw_quaternion", "drop_collinear", "grid_convergence_deg", "FRAME_ID"]

FRAME_ID = "map"
_WGS84 = CRS.from_epsg(4326)


def utm_crs_for(lon: float, lat: float) -> CRS:
    """The WGS 84 / UTM zone CRS of a point: 6° zones from 180° W, with the exceptions of south-west Norway
    (zone 32 from 3° E between 56° and 64° N) and Svalbard (zones 31, 33, 35, 37 between 72° and 84° N).

    >>> utm_crs_for(-71.14, 42.30).to_epsg()
    32619
    >>> utm_crs_for(-71.14, -42.30).to_epsg()
    32719
    """
    lon = ((float(lon) + 180.0) % 360.0) - 180.0
    lat = float(lat)
    if not -80.0 <= lat <= 84.0:
        raise InputError(f"no UTM zone covers latitude {lat:g} (UTM stops at 84° N and 80° S); give a projected CRS "
                         "in metres with `crs` (e.g. a polar stereographic one)", param="crs")
    zone = min(int((lon + 180.0) // 6.0) + 1, 60)
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    if 72.0 <= lat <= 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return CRS.from_epsg((32600 if lat >= 0 else 32700) + zone)


def is_metric_projected(crs: CRS) -> bool:
    """A projected CRS whose two horizontal axes are in metres."""
    if not crs.is_projected:
        return False
    units = [a.unit_name for a in crs.axis_info[:2]]
    return len(units) == 2 and all(u in ("metre", "meter") for u in units)


def choose_frame_crs(grid: RasterGrid, crs: str | CRS | None = "auto") -> tuple[CRS, str]:
    """The frame's CRS and why: ``"auto"`` keeps a projected metric CRS of ``grid``, else the UTM zone of its
    centre; ``"utm"`` is always that UTM zone; anything else a CRS pyproj reads (projected, in metres).

    Returns
    -------
    crs : CRS
    reason : str
        ``"the cost raster's own"``, ``"UTM zone of the centre"`` or ``"given"``.
    """
    text = "auto" if crs is None else crs
    if isinstance(text, str) and text.strip().lower() in ("auto", "utm"):
        if text.strip().lower() == "auto" and is_metric_projected(grid.crs):
            return grid.crs, "the cost raster's own"
        lon, lat = _centre_lonlat(grid)
        return utm_crs_for(lon, lat), "UTM zone of the centre"
    try:
        target = CRS.from_user_input(text)
    except Exception:
        raise InputError(f"`crs` {text!r} is not a CRS pyproj understands; use auto, utm or e.g. EPSG:32619",
                         param="crs") from None
    if not is_metric_projected(target):
        raise InputError(f"`crs` {text!r} is {'geographic (degrees)' if target.is_geographic else 'not in metres'}; "
                         "a Nav2 map needs a projected CRS in metres, e.g. utm or EPSG:32619", param="crs")
    return target, "given"


def _centre_lonlat(grid: RasterGrid) -> tuple[float, float]:
    x, y = grid.xy((grid.height - 1) / 2.0, (grid.width - 1) / 2.0)
    lon, lat = Transformer.from_crs(grid.crs, _WGS84, always_xy=True).transform(float(x), float(y))
    return float(lon), float(lat)


def metric_grid(grid: RasterGrid, crs: CRS, resolution_m: float | None = None) -> tuple[RasterGrid, bool]:
    """The map's grid in ``crs``: square cells of ``resolution_m``, covering ``grid``.

    The source grid itself when it is already in ``crs`` with square cells of that size (no resampling);
    otherwise the source outline (densified, 64 points a side) transformed to ``crs``, its bounds snapped
    outward to multiples of the resolution. The default resolution is the finer of the source's two ground
    pixel sizes at its centre, rounded to the millimetre.

    Returns
    -------
    grid : RasterGrid
    resampled : bool
        False when the map is the source grid pixel for pixel.
    """
    xres, yres = grid.res
    same_crs = grid.crs == crs or (grid.crs.to_epsg() is not None and grid.crs.to_epsg() == crs.to_epsg())
    if resolution_m is None:
        if same_crs and math.isclose(xres, yres, rel_tol=1e-9):
            return grid, False
        dx, dy = grid.step_lengths_m()
        mid = len(dx) // 2
        resolution_m = max(round(min(float(dx[mid]), float(dy[mid])), 3), 0.001)
    if not (isinstance(resolution_m, (int, float)) and math.isfinite(resolution_m) and resolution_m > 0):
        raise InputError(f"`resolution_m` {resolution_m!r} must be a cell size in metres > 0, e.g. `resolution_m` 1",
                         param="resolution_m")
    res = float(resolution_m)
    if same_crs and math.isclose(xres, res, rel_tol=1e-9) and math.isclose(yres, res, rel_tol=1e-9):
        return grid, False
    n = 64
    t = np.linspace(0.0, 1.0, n + 1)
    rows = np.concatenate([np.zeros_like(t), t * grid.height, np.full_like(t, grid.height), t[::-1] * grid.height])
    cols = np.concatenate([t * grid.width, np.full_like(t, grid.width), t[::-1] * grid.width, np.zeros_like(t)])
    t_ = grid.transform
    xs, ys = t_.a * cols + t_.b * rows + t_.c, t_.d * cols + t_.e * rows + t_.f
    with np.errstate(invalid="ignore"):
        X, Y = Transformer.from_crs(grid.crs, crs, always_xy=True).transform(np.asarray(xs), np.asarray(ys))
    X, Y = np.asarray(X, dtype=np.float64), np.asarray(Y, dtype=np.float64)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise InputError(f"the cost raster's outline does not transform to {crs_label(crs)}; choose a CRS that covers "
                         "it with `crs`", param="crs")
    left, right = math.floor(X.min() / res) * res, math.ceil(X.max() / res) * res
    bottom, top = math.floor(Y.min() / res) * res, math.ceil(Y.max() / res) * res
    width, height = max(1, round((right - left) / res)), max(1, round((top - bottom) / res))
    return RasterGrid(height, width, Affine(res, 0.0, left, 0.0, -res, top), crs), True


def covering_window(dst_grid: RasterGrid, src_grid: RasterGrid, *, margin_px: int = 2) -> Window:
    """The window of ``src_grid`` that holds every source pixel a cell of ``dst_grid`` overlaps: the outline
    of ``dst_grid`` (densified, 16 points a side) transformed into the source CRS, plus ``margin_px``,
    clipped to the source (possibly empty)."""
    n = 16
    t = np.linspace(0.0, 1.0, n + 1)
    h, w = dst_grid.height, dst_grid.width
    rows = np.concatenate([np.zeros_like(t), t * h, np.full_like(t, h), t[::-1] * h])
    cols = np.concatenate([t * w, np.full_like(t, w), t[::-1] * w, np.zeros_like(t)])
    t_ = dst_grid.transform
    xs, ys = t_.a * cols + t_.b * rows + t_.c, t_.d * cols + t_.e * rows + t_.f
    with np.errstate(invalid="ignore"):
        X, Y = Transformer.from_crs(dst_grid.crs, src_grid.crs, always_xy=True).transform(np.asarray(xs), np.asarray(ys))
    X, Y = np.asarray(X, dtype=np.float64), np.asarray(Y, dtype=np.float64)
    ok = np.isfinite(X) & np.isfinite(Y)
    if not ok.any():
        return Window(0, 0, 0, 0)
    inv = ~src_grid.transform
    c = inv.a * X[ok] + inv.b * Y[ok] + inv.c
    r = inv.d * X[ok] + inv.e * Y[ok] + inv.f
    r0 = max(int(math.floor(np.min(r))) - margin_px, 0)
    c0 = max(int(math.floor(np.min(c))) - margin_px, 0)
    r1 = min(int(math.ceil(np.max(r))) + margin_px, src_grid.height)
    c1 = min(int(math.ceil(np.max(c))) + margin_px, src_grid.width)
    return Window(r0, c0, max(0, r1 - r0), max(0, c1 - c0))


@dataclass(frozen=True)
class MapFrame:
    """The local frame of an exported map: ``x = X - origin_x``, ``y = Y - origin_y`` in ``crs`` (metres).

    Parameters
    ----------
    crs : CRS
        Projected, metres.
    origin_x, origin_y : float
        The frame's ``(0, 0)`` in ``crs``: the lower-left corner of the map.
    resolution_m : float
    width, height : int
        The map's size in cells.
    """

    crs: CRS
    origin_x: float
    origin_y: float
    resolution_m: float
    width: int
    height: int

    @classmethod
    def of_grid(cls, grid: RasterGrid) -> "MapFrame":
        """The frame of a north-up metric grid with square cells (origin: its lower-left corner)."""
        left, bottom, _, _ = grid.bounds
        return cls(grid.crs, float(left), float(bottom), float(grid.res[0]), grid.width, grid.height)

    def to_local(self, X, Y) -> tuple[np.ndarray, np.ndarray]:
        """Frame coordinates ``(x, y)`` of points ``(X, Y)`` in :attr:`crs`."""
        return np.asarray(X, dtype=np.float64) - self.origin_x, np.asarray(Y, dtype=np.float64) - self.origin_y

    def to_crs(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(X, Y)`` in :attr:`crs` of frame coordinates ``(x, y)``."""
        return np.asarray(x, dtype=np.float64) + self.origin_x, np.asarray(y, dtype=np.float64) + self.origin_y

    def cell_of(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """OccupancyGrid cell ``(i, j)`` (column from the left, row from the bottom) holding frame points."""
        i = np.floor(np.asarray(x, dtype=np.float64) / self.resolution_m).astype(np.int64)
        j = np.floor(np.asarray(y, dtype=np.float64) / self.resolution_m).astype(np.int64)
        return i, j

    def as_dict(self) -> dict:
        lon, lat = Transformer.from_crs(self.crs, _WGS84, always_xy=True).transform(self.origin_x, self.origin_y)
        return {"frame_id": FRAME_ID, "crs": crs_label(self.crs), "crs_wkt": self.crs.to_wkt(),
                "origin_x": self.origin_x, "origin_y": self.origin_y,
                "origin_lon": round(float(lon), 9), "origin_lat": round(float(lat), 9),
                "resolution_m": self.resolution_m, "width": self.width, "height": self.height,
                "grid_convergence_deg": round(grid_convergence_deg(self.crs, float(lon), float(lat)), 6)}

    @classmethod
    def from_dict(cls, d: dict) -> "MapFrame":
        crs = CRS.from_user_input(d.get("crs_wkt") or d["crs"])
        return cls(crs, float(d["origin_x"]), float(d["origin_y"]), float(d["resolution_m"]), int(d["width"]),
                   int(d["height"]))


def grid_convergence_deg(crs: CRS, lon: float, lat: float) -> float:
    """Meridian convergence at a point: the angle in degrees from true north to the CRS's grid north,
    clockwise positive (PROJ's ``meridian_convergence``; +2.1° at 3° east of a UTM zone's central meridian at
    45° N). A true azimuth ``a`` (clockwise from true north) is the grid azimuth ``a - convergence``."""
    try:
        return float(Proj(crs).get_factors(lon, lat).meridian_convergence)
    except Exception:  # noqa: BLE001 - a projection PROJ cannot differentiate: report no convergence
        return float("nan")


def path_poses(xy: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses every ``spacing_m`` metres of arc length along a polyline, both ends included.

    Parameters
    ----------
    xy : ndarray, shape (n, 2)
        Vertices in a metric frame.
    spacing_m : float
        Arc length between poses; the last gap is shorter.

    Returns
    -------
    xy : ndarray, shape (m, 2)
        Points on the polyline.
    yaw : ndarray, shape (m,)
        Radians, counter-clockwise from +x: toward the next pose (the last pose keeps the previous one's
        heading; a single point faces +x).
    """
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise InputError(f"`spacing_m` {spacing_m!r} must be a distance in metres > 0, e.g. `spacing_m` 5",
                         param="spacing_m")
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(p) > 1:
        keep = np.ones(len(p), dtype=bool)
        keep[1:] = np.any(np.diff(p, axis=0) != 0, axis=1)
        p = p[keep]
    if len(p) == 1:
        return p.copy(), np.zeros(1)
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    n = int(math.floor(total / spacing_m + 1e-9))
    stations = np.arange(n + 1) * spacing_m
    if total - stations[-1] > 1e-6 * max(1.0, spacing_m):
        stations = np.append(stations, total)
    else:
        stations[-1] = total
    out = np.column_stack([np.interp(stations, s, p[:, 0]), np.interp(stations, s, p[:, 1])])
    d = np.diff(out, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    yaw = np.append(yaw, yaw[-1])
    return out, yaw


def yaw_quaternion(yaw) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` of rotations by ``yaw`` about +z (tf2's ``setRPY(0, 0, yaw)``)."""
    y = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(y / 2.0), np.zeros_like(y), np.zeros_like(y), np.sin(y / 2.0)], axis=-1)


def drop_collinear(xy: np.ndarray, tol_m: float = 0.001) -> np.ndarray:
    """Indices of the vertices to keep: repeated vertices, and vertices within ``tol_m`` of the segment from
    the last kept vertex to the next one, are dropped. Meant for the rounding noise of a grid route (straight
    runs of pixel centres and corners): its straight runs shrink to their ends, its corners stay.

    >>> drop_collinear(np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2.0]])).tolist()
    [0, 2, 4]
    """
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(p) <= 2:
        return np.arange(len(p))
    keep = [0]
    for i in range(1, len(p) - 1):
        a, b, c = p[keep[-1]], p[i], p[i + 1]
        if np.all(b == a):
            continue
        ac = c - a
        n = math.hypot(*ac)
        if n == 0:
            keep.append(i)
            continue
        # distance of b from the line a-c, and b between a and c
        dist = abs(ac[0] * (b[1] - a[1]) - ac[1] * (b[0] - a[0])) / n
        t = float(np.dot(b - a, ac)) / (n * n)
        if dist > tol_m or not (0.0 <= t <= 1.0):
            keep.append(i)
    if not np.all(p[-1] == p[keep[-1]]) or len(keep) == 1:
        keep.append(len(p) - 1)
    return np.asarray(keep)


def crs_label(crs: CRS) -> str:
    """``EPSG:n`` where the CRS has a code, else its name."""
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.name
