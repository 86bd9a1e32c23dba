import numpy as np
import pytest
from affine import Affine
from pyproj import CRS

from geonav.errors import UnsupportedGeoreference, InputError
from geonav.grid import RasterGrid, Window


def test_xy_rowcol_roundtrip():
    g = RasterGrid(10, 20, Affine(0.5, 0, 100, 0, -0.5, 200), CRS.from_epsg(32633))
    x, y = g.xy([0, 9], [0, 19])
    assert np.allclose(x, [100.25, 109.75]) and np.allclose(y, [199.75, 195.25])
    r, c = g.rowcol(x, y)
    assert list(r) == [0, 9] and list(c) == [0, 19]
    assert g.bounds == (100, 195, 110, 200)


def test_rotated_transform_refused():
    with pytest.raises(UnsupportedGeoreference, match="gdalwarp"):
        RasterGrid(10, 10, Affine(1, 0.1, 0, 0, -1, 0), CRS.from_epsg(32633))


def test_window_ops():
    w = Window(5, 5, 10, 10)
    assert w.grow(2) == Window(3, 3, 14, 14)
    assert w.intersection(Window(0, 0, 8, 100)) == Window(5, 5, 3, 10)
    with pytest.raises(InputError):
        Window(0, 0, -1, 2)


def test_geographic_step_lengths():
    g = RasterGrid(2, 2, Affine(0.001, 0, 10, 0, -0.001, 60.001), CRS.from_epsg(4326))
    dx, dy = g.step_lengths_m()
    # at 60N a degree of longitude is about half a degree of latitude
    assert np.allclose(dx / dy, 0.5, atol=0.01)
    assert 110 < dy[0] < 112


def test_decimated_grid_centres():
    g = RasterGrid(100, 100, Affine(1, 0, 0, 0, -1, 100), CRS.from_epsg(32633))
    d = g.decimated(4, offset_px=14)
    x, y = d.xy(0, 0)
    x0, y0 = g.xy(14, 14)
    assert np.isclose(x, x0) and np.isclose(y, y0)
    x, y = d.xy(2, 3)
    x1, y1 = g.xy(14 + 8, 14 + 12)
    assert np.isclose(x, x1) and np.isclose(y, y1)
