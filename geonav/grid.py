"""The one georeferencing object: :class:`RasterGrid`.

Pixel space is ``(row, col)``; world space is ``(x, y)`` in the grid's CRS. Never pass
``(transform, crs, shape)`` tuples around: pass a grid.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from affine import Affine
from pyproj import CRS, Geod, Transformer

from geonav.errors import InputError, UnsupportedGeoreference

__all__ = ["RasterGrid", "Window", "GroundSteps", "ground_steps", "ground_scale"]


@dataclass(frozen=True, slots=True)  # slots: 10^5 of them in a batch plan
class Window:
    """A rectangular pixel window: ``row_off, col_off, height, width`` (pixels), frozen.

    Examples
    --------
    >>> w = Window(10, 20, 5, 8)
    >>> w.slices
    (slice(10, 15, None), slice(20, 28, None))
    >>> w.grow(2)
    Window(row_off=8, col_off=18, height=9, width=12)
    >>> w.intersection(Window(0, 0, 12, 24))
    Window(row_off=10, col_off=20, height=2, width=4)
    """

    row_off: int
    col_off: int
    height: int
    width: int

    def __post_init__(self) -> None:
        if self.height < 0 or self.width < 0:
            raise InputError(f"window size must be non-negative, got {self.height}x{self.width}")

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(row_slice, col_slice)`` for indexing a ``(..., H, W)`` array."""
        return (slice(self.row_off, self.row_off + self.height),
                slice(self.col_off, self.col_off + self.width))

    def to_rasterio(self):
        from rasterio.windows import Window as RioWindow  # local: core stays free of file I/O
        return RioWindow(self.col_off, self.row_off, self.width, self.height)

    def grow(self, halo_px: int) -> "Window":
        """This window grown by ``halo_px`` on every side (may extend past the raster)."""
        return Window(self.row_off - halo_px, self.col_off - halo_px,
                      self.height + 2 * halo_px, self.width + 2 * halo_px)

    def intersection(self, other: "Window") -> "Window":
        r0 = max(self.row_off, other.row_off)
        c0 = max(self.col_off, other.col_off)
        r1 = min(self.row_off + self.height, other.row_off + other.height)
        c1 = min(self.col_off + self.width, other.col_off + other.width)
        return Window(r0, c0, max(0, r1 - r0), max(0, c1 - c0))


@dataclass(frozen=True)
class RasterGrid:
    """A raster's grid: size, north-up affine transform and CRS.

    Parameters
    ----------
    height, width : int
        Size in pixels.
    transform : affine.Affine
        Pixel-corner to world transform; must be north-up (no rotation or shear).
    crs : pyproj.CRS
        Coordinate reference system of the world coordinates.

    Examples
    --------
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> grid = RasterGrid(100, 200, Affine(0.5, 0, 300000.0, 0, -0.5, 5000000.0), CRS.from_epsg(32619))
    >>> tuple(float(v) for v in grid.xy(0, 0))    # centre of the top-left pixel (x, y)
    (300000.25, 4999999.75)
    >>> [int(v) for v in grid.rowcol(300010.0, 4999990.0)]
    [20, 20]
    >>> grid.window_grid(Window(10, 10, 20, 30)).shape
    (20, 30)
    """

    height: int
    width: int
    transform: Affine
    crs: CRS

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise InputError(f"grid size must be positive, got {self.height}x{self.width}")
        t = self.transform
        if t.b != 0 or t.d != 0:
            raise UnsupportedGeoreference(
                "raster is rotated or sheared (transform has rotation terms); "
                "warp it north-up first, e.g. gdalwarp -r bilinear in.tif out.tif")
        if t.a == 0 or t.e == 0:
            raise UnsupportedGeoreference("raster transform has zero pixel size; fix its georeference")
        if not isinstance(self.crs, CRS):
            object.__setattr__(self, "crs", CRS.from_user_input(self.crs))

    # --- shape and windows -------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def res(self) -> tuple[float, float]:
        """Pixel size ``(x_res, y_res)`` in CRS units, both positive."""
        return (abs(self.transform.a), abs(self.transform.e))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(left, bottom, right, top)`` in CRS units."""
        x0, y0 = self.transform @ (0, 0)
        x1, y1 = self.transform @ (self.width, self.height)
        return (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))

    def full_window(self) -> Window:
        return Window(0, 0, self.height, self.width)

    def window_grid(self, window: Window) -> "RasterGrid":
        """The grid of a sub-window (which may extend past this grid)."""
        t = self.transform @ Affine.translation(window.col_off, window.row_off)
        return RasterGrid(window.height, window.width, t, self.crs)

    def decimated(self, step_px: int, offset_px: float = 0.0) -> "RasterGrid":
        """A coarser grid whose pixel ``(i, j)`` is centred on this grid's pixel
        ``(offset_px + i*step_px, offset_px + j*step_px)`` centre."""
        h = (self.height - 1 - int(offset_px)) // step_px + 1 if self.height > offset_px else 0
        w = (self.width - 1 - int(offset_px)) // step_px + 1 if self.width > offset_px else 0
        centre0 = offset_px + 0.5 - step_px / 2.0
        t = self.transform @ Affine.translation(centre0, centre0) @ Affine.scale(step_px)
        return RasterGrid(max(h, 1), max(w, 1), t, self.crs)

    # --- coordinates ---------------------------------------------------------------------------
    def xy(self, row, col):
        """World coordinates of pixel centres; vectorised over arrays."""
        row = np.asarray(row, dtype=np.float64) + 0.5
        col = np.asarray(col, dtype=np.float64) + 0.5
        t = self.transform
        return (t.a * col + t.b * row + t.c, t.d * col + t.e * row + t.f)

    def rowcol(self, x, y):
        """Pixel ``(row, col)`` (integer, floor) containing world points; vectorised."""
        inv = ~self.transform
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        col = inv.a * x + inv.b * y + inv.c
        row = inv.d * x + inv.e * y + inv.f
        return np.floor(row).astype(np.int64), np.floor(col).astype(np.int64)

    def contains_rowcol(self, row, col):
        row = np.asarray(row)
        col = np.asarray(col)
        return (row >= 0) & (row < self.height) & (col >= 0) & (col < self.width)

    def transformer_to(self, crs) -> Transformer:
        return Transformer.from_crs(self.crs, CRS.from_user_input(crs), always_xy=True)

    def transformer_from(self, crs) -> Transformer:
        return Transformer.from_crs(CRS.from_user_input(crs), self.crs, always_xy=True)

    # --- ground metres ----------------------------------------------------------------------------
    @property
    def is_geographic(self) -> bool:
        return self.crs.is_geographic

    def step_lengths_m(self, window: Window | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Ground length in metres of one pixel step, per row (true ground metres in any CRS).

        Parameters
        ----------
        window : Window, optional
            Rows and columns to measure (default: the whole grid). Rows may lie past the grid.

        Returns
        -------
        dx_m, dy_m : ndarray, shape (window.height,)
            Ground (ellipsoidal, :class:`pyproj.Geod`) length of a one-pixel step along a row (east-west in
            a north-up grid) and along a column, centred on the row's pixel centres and averaged over the
            window's columns. Geographic grids (degrees), Web Mercator (scale ``1/cos φ``), UTM and any
            other projection alike: projected metres are never taken for ground metres. See
            :func:`ground_steps` for how the average over columns is taken and its error bound.
        """
        steps = ground_steps(self, self.full_window() if window is None else window)
        return steps.dx_m.copy(), steps.dy_m.copy()

    def search_step_lengths_m(self) -> tuple[np.ndarray, np.ndarray]:
        """The per-row step lengths the router searches with: :meth:`step_lengths_m` of the whole grid,
        each replaced by its mean where its rows differ by less than :data:`SEARCH_STEP_TOLERANCE`
        (relative; 1 cm per km).

        Rows whose lengths differ only in the 7th digit (a conformal projection's scale factor across a
        tile) break the exact ties of uniform ground: the exact search then finds ever so slightly
        cheaper paths over and over and expanded a 1 Mpx Massachusetts state-plane raster 50 times per
        pixel (57.8 M expansions against 0.3 M with one length). The routes' lengths, costs and times
        are measured with the exact geodesic step lengths either way (:meth:`segment_lengths_m`); only
        the search's choice between paths within 1e-5 of each other is affected.

        Examples
        --------
        >>> import rasterio.transform
        >>> g = RasterGrid(100, 100, rasterio.transform.from_origin(230000, 900000, 1, 1), "EPSG:26986")
        >>> dx, dy = g.step_lengths_m()
        >>> bool(dx.max() > dx.min()), bool(np.ptp(g.search_step_lengths_m()[0]) == 0)
        (True, True)
        """
        dx, dy = self.step_lengths_m()
        for a in (dx, dy):
            lo, hi = float(a.min()), float(a.max())
            if hi - lo <= SEARCH_STEP_TOLERANCE * lo:
                a[:] = float(a.mean())
        return dx, dy

    def segment_lengths_m(self, rows, cols) -> np.ndarray:
        """Ground (geodesic) length in metres between consecutive pixel centres ``(rows[i], cols[i])``.

        Returns an array of shape ``(n - 1,)``; the sum is what :meth:`pyproj.Geod.line_length` gives for the
        polyline through those pixel centres.
        """
        x, y = self.xy(rows, cols)
        lon, lat = _to_geodetic(self.crs)(np.atleast_1d(x), np.atleast_1d(y))
        if lon.size < 2:
            return np.zeros(0)
        _, _, d = _geod(self.crs).inv(lon[:-1], lat[:-1], lon[1:], lat[1:])
        d = np.asarray(d, dtype=np.float64)
        if not np.all(np.isfinite(d)):
            raise UnsupportedGeoreference(f"cannot measure ground distances on this grid ({self!r}): "
                                          "pixel centres fall outside the projection's valid area")
        return d

    def pixel_area_m2(self) -> float:
        """Mean ground pixel area in square metres."""
        dx, dy = self.step_lengths_m()
        return float(np.mean(dx * dy))

    def same_as(self, other: "RasterGrid", *, tol: float = 1e-9) -> bool:
        """True if both grids have the same size, transform (within ``tol`` pixels) and CRS."""
        if self.shape != other.shape or self.crs != other.crs:
            return False
        a = np.array(self.transform[:6]); b = np.array(other.transform[:6])
        return bool(np.allclose(a, b, rtol=0, atol=tol * max(self.res)))

    def __repr__(self) -> str:
        epsg = self.crs.to_epsg()
        crs = f"EPSG:{epsg}" if epsg else self.crs.name
        return f"RasterGrid({self.height}x{self.width}, res={self.res}, crs={crs})"


@dataclass(frozen=True)
class GroundSteps:
    """Per-row ground step lengths of a window, and how much they vary along the row.

    dx_m, dy_m : ndarray, shape (h,) — mean ground length of a one-pixel step along / across the row.
    spread : float — the largest ``(max - min) / mean`` of a step length along any row of the window: the
    relative error bound of using one length per row (0 for geographic and Web Mercator grids, whose scale
    depends on the row only).
    """

    dx_m: np.ndarray
    dy_m: np.ndarray
    spread: float


#: columns sampled per row to average the scale along a row; rows measured exactly up to this many,
#: beyond it on evenly spaced rows with linear interpolation in between (the scale is smooth).
_COL_SAMPLES = 9
#: Relative spread of the per-row step lengths below which the router searches with one length (1 cm per km)
SEARCH_STEP_TOLERANCE = 1e-5
_ROW_SAMPLES = 8193


def ground_steps(grid: RasterGrid, window: Window) -> GroundSteps:
    """Ground step lengths of ``window``'s rows (see :meth:`RasterGrid.step_lengths_m`).

    Each step is measured by the geodesic (on the CRS's ellipsoid) between the two points half a pixel
    either side of a pixel centre, at up to 9 columns spread evenly across the window; the row's length is
    their mean. Where the scale varies along a row (a transverse Mercator zone away from its central
    meridian, or any projection whose scale depends on x), a step's true length differs from the row's
    mean by at most ``spread`` (returned): the route search's metric, and so the choice of route, is
    within that factor of the true ground metric; reported lengths are measured exactly anyway
    (:meth:`RasterGrid.segment_lengths_m`). In a UTM zone ``spread`` is about ``x·w / R²`` for a window
    ``w`` wide at ``x`` from the central meridian: 0.006 % for 10 km at 300 km.
    """
    return _ground_steps_cached(grid.height, grid.width, tuple(grid.transform)[:6], grid.crs.to_wkt(),
                                window.row_off, window.col_off, window.height, window.width)


@lru_cache(maxsize=64)
def _ground_steps_cached(H, W, t6, wkt, r0, c0, h, w) -> GroundSteps:
    crs = CRS.from_wkt(wkt)
    t = Affine(*t6)
    xres, yres = abs(t.a), abs(t.e)
    h = max(int(h), 1)
    if h <= _ROW_SAMPLES:
        rows = np.arange(h, dtype=np.float64)
    else:
        rows = np.linspace(0, h - 1, _ROW_SAMPLES)
    ncol = min(max(int(w), 1), _COL_SAMPLES)
    cols = np.linspace(0, max(int(w), 1) - 1, ncol) if ncol > 1 else np.zeros(1)
    R, C = np.meshgrid(rows + r0 + 0.5, cols + c0 + 0.5, indexing="ij")
    x = t.a * C + t.c
    y = t.e * R + t.f
    to_ll = _to_geodetic(crs)
    geod = _geod(crs)
    lat_lim = 89.999999

    def dist(xa, ya, xb, yb):
        la, pa = to_ll(xa.ravel(), ya.ravel())
        lb, pb = to_ll(xb.ravel(), yb.ravel())
        if crs.is_geographic:
            pa, pb = np.clip(pa, -lat_lim, lat_lim), np.clip(pb, -lat_lim, lat_lim)
        _, _, d = geod.inv(la, pa, lb, pb)
        return np.asarray(d, dtype=np.float64).reshape(xa.shape)

    dx = dist(x - xres / 2, y, x + xres / 2, y)
    dy = dist(x, y - yres / 2, x, y + yres / 2)
    if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(dy)) and np.all(dx > 0) and np.all(dy > 0)):
        raise UnsupportedGeoreference(
            f"cannot measure ground distances on this raster (CRS {crs.name}): some pixels fall outside the "
            "projection's valid area; reproject it, e.g. gdalwarp -t_srs EPSG:4326 in.tif out.tif")
    mx, my = dx.mean(axis=1), dy.mean(axis=1)
    spread = float(max(np.max((dx.max(axis=1) - dx.min(axis=1)) / mx),
                       np.max((dy.max(axis=1) - dy.min(axis=1)) / my)))
    if rows.size != h:
        full = np.arange(h, dtype=np.float64)
        mx, my = np.interp(full, rows, mx), np.interp(full, rows, my)
    mx.flags.writeable = False
    my.flags.writeable = False
    return GroundSteps(mx, my, spread)


def ground_scale(crs, x, y, *, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground metres per CRS unit along x and along y at points ``(x, y)`` of ``crs`` (vectorised).

    The inverse of the projection's point scale factor (for a conformal projection both are
    ``1 / k``, ``k`` from :meth:`pyproj.Proj.get_factors`; for a geographic CRS, metres per degree).
    Measured as the geodesic across ``±step/2`` (default: 1 m, or 1e-5 degree) on the CRS's ellipsoid.

    Raises
    ------
    UnsupportedGeoreference
        A point lies outside the projection's valid area.
    """
    crs = CRS.from_user_input(crs)
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    y = np.atleast_1d(np.asarray(y, dtype=np.float64))
    h = float(step) if step is not None else (1e-5 if crs.is_geographic else 1.0 / _unit_m(crs))
    to_ll = _to_geodetic(crs)
    geod = _geod(crs)
    out = []
    for (xa, ya, xb, yb) in ((x - h / 2, y, x + h / 2, y), (x, y - h / 2, x, y + h / 2)):
        la, pa = to_ll(xa, ya)
        lb, pb = to_ll(xb, yb)
        _, _, d = geod.inv(la, pa, lb, pb)
        out.append(np.asarray(d, dtype=np.float64) / h)
    if not all(np.all(np.isfinite(o) & (o > 0)) for o in out):
        raise UnsupportedGeoreference(f"cannot measure ground distances at some points of {crs.name}: "
                                      "they lie outside the projection's valid area")
    return out[0], out[1]


def _unit_m(crs: CRS) -> float:
    try:
        factor = crs.axis_info[0].unit_conversion_factor
        return float(factor) if factor and np.isfinite(factor) else 1.0
    except (IndexError, AttributeError):
        return 1.0


@lru_cache(maxsize=32)
def _geod_of(wkt: str) -> Geod:
    crs = CRS.from_wkt(wkt)
    geod = crs.get_geod()
    return geod if geod is not None else Geod(ellps="WGS84")


def _geod(crs: CRS) -> Geod:
    return _geod_of(crs.to_wkt())


@lru_cache(maxsize=32)
def _to_geodetic_of(wkt: str):
    crs = CRS.from_wkt(wkt)
    if crs.is_geographic:
        base = crs
    else:
        base = crs.geodetic_crs or CRS.from_epsg(4326)
    tr = Transformer.from_crs(crs, base, always_xy=True)

    def f(x, y):
        lon, lat = tr.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return np.asarray(lon, np.float64), np.asarray(lat, np.float64)

    return f


def _to_geodetic(crs: CRS):
    """``f(x, y) -> (lon, lat)`` in degrees on the CRS's own geodetic datum."""
    return _to_geodetic_of(crs.to_wkt())
