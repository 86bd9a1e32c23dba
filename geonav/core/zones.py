"""Exclusion and safety zones on a cost grid (pure shapely / numpy; no file I/O).

Rules, chosen to be conservative for a robot:

* **Exclusion** (minefields, lakes, cliffs): a pixel is blocked if *any part* of its closed square touches
  an exclusion polygon, boundary contact included (stricter than GDAL's ``all_touched``).
* **Safety** (travel only inside): a pixel is allowed only if its whole square lies inside the union of
  the safety polygons; a pixel that sticks out, however little, is blocked. So every route vertex (a
  pixel centre) and every route segment stays inside the safety zones.
* **Soft margin** ``margin_m``: within ``margin_m`` metres of a blocked exclusion pixel the cost is
  multiplied by ``1 + margin_gain * (1 - d / margin_m)`` (double at the edge with the default gain 1,
  falling linearly to ×1 at ``margin_m``); ``d`` is the Euclidean distance transform in metres between
  pixel centres (``scipy.ndimage``, per-axis ground pixel size, the mean ``dx`` of the window), counting
  zones up to ``margin_m`` beyond the window, in bounded memory (:func:`window_margin_factor`).

Pixels are tested exactly with shapely, tile by tile: a tile wholly inside or wholly outside a polygon is
decided at once, only tiles on a boundary are tested pixel by pixel.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import shapely

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

log = logging.getLogger(__name__)

__all__ = ["ZoneMasks", "rasterize_zones", "apply_zones", "margin_factor", "window_margin_factor", "touched_pixels",
           "covered_pixels"]

_TILE = 32


@dataclass(frozen=True)
class ZoneMasks:
    """Boolean ``(H, W)`` masks on a grid: ``excluded`` (touches an exclusion polygon) and
    ``outside_safety`` (not wholly inside the safety union; all False when no safety zones were given)."""

    excluded: np.ndarray
    outside_safety: np.ndarray
    has_exclusion: bool = False
    has_safety: bool = False

    @property
    def blocked(self) -> np.ndarray:
        return self.excluded | self.outside_safety


def rasterize_zones(grid: RasterGrid, *, exclude: Sequence | None = None,
                    safety: Sequence | None = None) -> ZoneMasks:
    """Rasterise exclusion and safety polygons (already in ``grid.crs``) onto ``grid``.

    Parameters
    ----------
    grid : RasterGrid
        The cost grid (or a window of it).
    exclude, safety : sequence of shapely geometries, optional
        Polygons in the grid's CRS. Non-polygonal parts are ignored.

    Returns
    -------
    ZoneMasks
    """
    shape = grid.shape
    excluded = np.zeros(shape, dtype=bool)
    outside = np.zeros(shape, dtype=bool)
    ex = _union(exclude)
    sa = _union(safety)
    if ex is not None:
        excluded = touched_pixels(ex, grid)
    if sa is not None:
        outside = ~covered_pixels(sa, grid)
    return ZoneMasks(excluded, outside, ex is not None, sa is not None)


def apply_zones(cost: np.ndarray, zones: ZoneMasks, *, grid: RasterGrid, margin_m: float = 0.0,
                margin_gain: float = 1.0) -> np.ndarray:
    """Cost with zone pixels made impassable (``inf``) and the optional soft margin applied.

    Parameters
    ----------
    cost : ndarray, shape (H, W), float
        Cost per metre on ``grid``.
    zones : ZoneMasks
        From :func:`rasterize_zones` on the same grid.
    margin_m : float
        Width in metres of the soft margin around exclusion zones (0: none).
    margin_gain : float
        Cost multiplier added at the zone edge (``1 + margin_gain`` there).

    Returns
    -------
    ndarray of float32, shape (H, W)
    """
    if cost.shape != zones.excluded.shape:
        raise InputError(f"cost grid {cost.shape} and zone masks {zones.excluded.shape} differ in shape")
    if margin_m < 0 or not np.isfinite(margin_m):
        raise InputError(f"`margin_m` {margin_m!r}; use a distance in metres >= 0")
    if margin_gain < 0:
        raise InputError(f"margin gain {margin_gain!r}; use a number >= 0")
    out = np.array(cost, dtype=np.float32, copy=True)
    if margin_m > 0:
        out *= margin_factor(zones.excluded, grid, margin_m, margin_gain)
    out[zones.blocked] = np.inf
    return out


def margin_factor(excluded: np.ndarray, grid: RasterGrid, margin_m: float, margin_gain: float = 1.0) -> np.ndarray:
    """Cost multiplier ``1 + margin_gain * (1 - d / margin_m)`` within ``margin_m`` of excluded pixels.

    Parameters
    ----------
    excluded : ndarray of bool, shape (H, W)
    grid : RasterGrid
        Grid of ``excluded`` (pixel size in metres for the distance transform).

    Returns
    -------
    ndarray of float32, shape (H, W) — 1 where no exclusion is nearer than ``margin_m``.
    """
    fac = np.ones(excluded.shape, dtype=np.float32)
    if margin_m <= 0 or not excluded.any():
        return fac
    from scipy.ndimage import distance_transform_edt
    dx, dy = grid.step_lengths_m()
    d = distance_transform_edt(~excluded, sampling=(float(np.mean(dy)), float(np.mean(dx))))
    near = d < margin_m
    fac[near] = (1.0 + margin_gain * (1.0 - d[near] / margin_m)).astype(np.float32)
    return fac


def touched_pixels(geom, grid: RasterGrid) -> np.ndarray:
    """``(H, W)`` bool: pixels whose closed square intersects ``geom`` (boundary contact counts)."""
    return _classify(geom, grid, shapely.intersects, shapely.contains_properly)


def covered_pixels(geom, grid: RasterGrid) -> np.ndarray:
    """``(H, W)`` bool: pixels whose whole square lies inside ``geom`` (covered, boundary included)."""
    return _classify(geom, grid, shapely.covers, shapely.covers)


def _classify(geom, grid: RasterGrid, pixel_test, tile_inside) -> np.ndarray:
    H, W = grid.shape
    out = np.zeros((H, W), dtype=bool)
    shapely.prepare(geom)
    t = grid.transform
    # tiles of _TILE x _TILE pixels
    tr0 = np.arange(0, H, _TILE)
    tc0 = np.arange(0, W, _TILE)
    R0, C0 = np.meshgrid(tr0, tc0, indexing="ij")
    R1 = np.minimum(R0 + _TILE, H)
    C1 = np.minimum(C0 + _TILE, W)
    tiles = _boxes(t, R0.ravel(), C0.ravel(), R1.ravel(), C1.ravel())
    hit = shapely.intersects(geom, tiles)
    inside = np.zeros(tiles.shape, dtype=bool)
    inside[hit] = tile_inside(geom, tiles[hit])
    for i in np.flatnonzero(inside):
        out[R0.flat[i]:R1.flat[i], C0.flat[i]:C1.flat[i]] = True
    for i in np.flatnonzero(hit & ~inside):
        r0, c0, r1, c1 = R0.flat[i], C0.flat[i], R1.flat[i], C1.flat[i]
        rr, cc = np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij")
        boxes = _boxes(t, rr.ravel(), cc.ravel(), rr.ravel() + 1, cc.ravel() + 1)
        out[r0:r1, c0:c1] = pixel_test(geom, boxes).reshape(rr.shape)
    return out


def _boxes(t, r0, c0, r1, c1) -> np.ndarray:
    x0 = t.c + t.a * c0
    x1 = t.c + t.a * c1
    y0 = t.f + t.e * r0
    y1 = t.f + t.e * r1
    return shapely.box(np.minimum(x0, x1), np.minimum(y0, y1), np.maximum(x0, x1), np.maximum(y0, y1))


def _union(geoms):
    if geoms is None:
        return None
    arr = np.asarray(list(geoms), dtype=object)
    if arr.size == 0:
        return None
    arr = arr[~(shapely.is_missing(arr) | shapely.is_empty(arr))]
    polys = shapely.get_parts(arr)
    polys = polys[np.isin(shapely.get_type_id(polys), [3, 6])]
    if polys.size == 0:
        return None
    return shapely.union_all(shapely.make_valid(polys))


#: pixels of the margin's search region above which the distance transform runs on a coarser grid
MARGIN_MAX_PX = 16_000_000


def window_margin_factor(grid: RasterGrid, window: Window, exclude: Sequence | None, margin_m: float,
                         margin_gain: float = 1.0, *, max_px: int = MARGIN_MAX_PX) -> np.ndarray:
    """Soft-margin multiplier on ``window`` of ``grid``, counting exclusion zones up to ``margin_m``
    outside the window too, in bounded memory.

    The zones are rasterised on the window grown by the margin (in pixels of the smallest ground step)
    and the Euclidean distance transform runs there. When that region exceeds ``max_px`` pixels (a
    margin of kilometres on a metre grid), the region is rasterised on a grid ``s`` times coarser
    (``s`` the smallest factor that fits ``max_px``) and each window pixel takes the distance of its
    coarse pixel: distances then err by at most ``s`` pixel diagonals (always under ``margin_m / 1000``
    for margins that need it), and memory stays at ``max_px`` pixels (~16 bytes each) whatever the margin.

    Returns
    -------
    ndarray of float32, shape (window.height, window.width)
    """
    import math
    if margin_m <= 0 or exclude is None or len(exclude) == 0:
        return np.ones((window.height, window.width), dtype=np.float32)
    dx, dy = grid.step_lengths_m(window)
    step = float(min(dx.min(), dy.min()))
    pad = int(math.ceil(margin_m / step)) + 1
    big = window.grow(pad)
    s = max(1, int(math.ceil(math.sqrt(big.height * big.width / max_px))))
    if s == 1:
        sub = grid.window_grid(big)
        zb = rasterize_zones(sub, exclude=exclude)
        fac = margin_factor(zb.excluded, sub, margin_m, margin_gain)
        return fac[pad:pad + window.height, pad:pad + window.width]
    zb = rasterize_zones(_cover_grid(grid.window_grid(big), s), exclude=exclude)
    fac_c = margin_factor(zb.excluded, _cover_grid(grid.window_grid(big), s), margin_m, margin_gain)
    rr = (np.arange(window.height) + pad) // s
    cc = (np.arange(window.width) + pad) // s
    log.info("soft margin of %g m over %dx%d px: distance transform on a %dx coarser grid", margin_m,
             big.height, big.width, s)
    return fac_c[np.ix_(rr, cc)]


def _cover_grid(grid: RasterGrid, s: int) -> RasterGrid:
    """The grid whose pixel (i, j) is the s x s block of ``grid``'s pixels starting at (i*s, j*s)."""
    from affine import Affine
    t = grid.transform * Affine.scale(s)
    return RasterGrid(-(-grid.height // s), -(-grid.width // s), t, grid.crs)
