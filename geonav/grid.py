"""The one georeferencing object: :class:`RasterGrid`.

Pixel space is ``(row, col)``; world space is ``(x, y)`` in the grid's CRS. Never pass
``(transform, crs, shape)`` tuples around: pass a grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from affine import Affine
from pyproj import CRS, Geod, Transformer

from geonav.errors import InputError, UnsupportedGeoreference

__all__ = ["RasterGrid", "Window"]


@dataclass(frozen=True)
class Window:
    """A rectangular pixel window: ``row_off, col_off, height, width`` (pixels)."""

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

    # --- metric step lengths -------------------------------------------------------------------
    @property
    def is_geographic(self) -> bool:
        return self.crs.is_geographic

    def step_lengths_m(self) -> tuple[np.ndarray, np.ndarray]:
        """Length in metres of one pixel step, per row.

        Returns
        -------
        dx_m, dy_m : ndarray, shape (H,)
            East-west and north-south step length of a pixel in each row. For projected CRSs these are
            constant (pixel size times the axis unit's metres); for geographic CRSs they come from the
            ellipsoid (:class:`pyproj.Geod`) at each row's centre latitude.
        """
        xres, yres = self.res
        if not self.crs.is_geographic:
            unit = _linear_unit_m(self.crs)
            return (np.full(self.height, xres * unit), np.full(self.height, yres * unit))
        geod = Geod(ellps="WGS84") if self.crs.ellipsoid is None else Geod(
            a=self.crs.ellipsoid.semi_major_metre, rf=self.crs.ellipsoid.inverse_flattening or 1e12)
        rows = np.arange(self.height)
        lon, lat = self.xy(rows, np.zeros_like(rows))
        lat = np.clip(lat, -89.999, 89.999)
        _, _, dx = geod.inv(lon - xres / 2, lat, lon + xres / 2, lat)
        _, _, dy = geod.inv(lon, lat - yres / 2, lon, lat + yres / 2)
        return np.asarray(dx, dtype=np.float64), np.asarray(dy, dtype=np.float64)

    def pixel_area_m2(self) -> float:
        """Mean pixel area in square metres."""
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


def _linear_unit_m(crs: CRS) -> float:
    try:
        factor = crs.axis_info[0].unit_conversion_factor
        return float(factor) if factor and math.isfinite(factor) else 1.0
    except (IndexError, AttributeError):
        return 1.0
