"""Ground sample distance (GSD): the size of a pixel on the ground, in metres, and grids at a given GSD.

GSD means *ground* metres. In a projected CRS a pixel of ``res`` map units covers
``res * unit_m / k`` metres on the ground, with ``k`` the projection's point scale factor at the
grid's centre (e.g. Web Mercator at 38 deg N: k = 1.269, so a 4.77 m pixel is 3.76 m on the ground);
in a geographic CRS it is measured on the ellipsoid. Both come from
:meth:`geonav.grid.RasterGrid.step_lengths_m` (geodesic step lengths). A grid is described by one GSD: the mean of its
east-west and north-south ground pixel sizes at its centre.

:func:`grid_at_gsd` gives the grid of an image resampled to a GSD *aligned with the image*: the same
CRS and top-left corner, square-on-the-ground pixels of the new size, and enough rows and columns to
cover the whole image (the last row/column may reach past its edge; those pixels are nodata).
"""
from __future__ import annotations

import math

from affine import Affine

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["ground_pixel_size_m", "ground_gsd_m", "grid_at_gsd", "same_gsd", "GSD_TOLERANCE"]

#: relative GSD difference below which two GSDs count as equal (no resampling)
GSD_TOLERANCE = 0.02


def ground_pixel_size_m(grid: RasterGrid) -> tuple[float, float]:
    """East-west and north-south ground size of a pixel at the grid's centre, in metres.

    From :meth:`geonav.grid.RasterGrid.step_lengths_m` (ground metres in any CRS, #15) over the
    central pixel.
    """
    win = Window(grid.height // 2, grid.width // 2, 1, 1)
    dx, dy = grid.step_lengths_m(win)
    return float(dx[0]), float(dy[0])


def ground_gsd_m(grid: RasterGrid) -> float:
    """The grid's GSD in ground metres (mean of the two ground pixel sizes at its centre)."""
    gx, gy = ground_pixel_size_m(grid)
    return 0.5 * (gx + gy)


def same_gsd(a_m: float, b_m: float, *, tol: float = GSD_TOLERANCE) -> bool:
    """True when two GSDs differ by less than ``tol`` (relative)."""
    return abs(a_m / b_m - 1.0) <= tol


def grid_at_gsd(grid: RasterGrid, gsd_m: float) -> RasterGrid:
    """The image's grid resampled to ``gsd_m`` ground metres, aligned with the image (module docstring).

    Raises
    ------
    InputError
        If ``gsd_m`` is not positive or gives a grid of less than one pixel.
    """
    if not (gsd_m > 0 and math.isfinite(gsd_m)):
        raise InputError(f"`gsd_m` {gsd_m!r} must be a positive number of metres per pixel, e.g. 1.0")
    gx, gy = ground_pixel_size_m(grid)
    rx, ry = grid.res
    nx, ny = rx * gsd_m / gx, ry * gsd_m / gy  # new pixel size in map units
    width = int(math.ceil(grid.width * rx / nx - 1e-9))
    height = int(math.ceil(grid.height * ry / ny - 1e-9))
    if width < 1 or height < 1:
        raise InputError(f"`gsd_m` {gsd_m} m leaves less than one pixel of the {grid.width}x{grid.height} image")
    t = grid.transform
    sx = math.copysign(nx, t.a)
    sy = math.copysign(ny, t.e)
    return RasterGrid(height, width, Affine(sx, 0.0, t.c, 0.0, sy, t.f), grid.crs)
