"""Pixel sizes are shown in the CRS's unit with the metric size beside it (no "2.7e-06 m" for lon/lat)."""
import numpy as np
import pytest
from affine import Affine
from pyproj import CRS

from geonav.grid import RasterGrid
from geonav_cli.options import format_resolution


def test_metre_crs_prints_metres_only():
    grid = RasterGrid(10, 10, Affine(0.5, 0, 500000.0, 0, -0.5, 5000000.0), CRS.from_epsg(32633))
    assert format_resolution(grid) == "0.5 m"
    # the Massachusetts tile's x and y pixel sizes differ in the 13th digit: one size, as before
    ma = RasterGrid(10, 10, Affine(0.9990434927259951, 0, 0, 0, -0.99904349272604, 0), CRS.from_epsg(26986))
    assert format_resolution(ma) == "0.999043 m"


@pytest.mark.parametrize("epsg, res", [(2249, 1.0), (2272, 2.0)])  # State Plane MA / PA, US survey feet
def test_feet_crs_prints_feet_and_ground_metres(epsg, res):
    from pyproj import Proj, Transformer
    crs = CRS.from_epsg(epsg)
    x0, y0 = Transformer.from_crs(4326, crs, always_xy=True).transform(*crs.area_of_use.bounds[:2])
    x0, y0 = x0 + 100000.0, y0 + 100000.0                   # inside the zone
    grid = RasterGrid(10, 10, Affine(res, 0, x0, 0, -res, y0), crs)
    # oracle: the projection's scale factor along the parallel at the grid's centre (pyproj get_factors)
    lon, lat = Transformer.from_crs(crs, 4326, always_xy=True).transform(*grid.xy(5, 5))
    k = Proj(crs).get_factors(lon, lat).parallel_scale
    ground = res * 1200 / 3937 / k                           # one US survey foot = 1200/3937 m of the map
    assert format_resolution(grid) == f"{res:g} US ft ({ground:.3g} m)"
    assert 0.29 * res < ground < 0.32 * res


def test_lon_lat_shows_degrees_and_ground_metres():
    grid = RasterGrid(10, 10, Affine(2.7e-6, 0, -66.0, 0, -2.7e-6, 45.0), CRS.from_epsg(4326))
    text = format_resolution(grid)
    # oracle: pyproj.Geod along a parallel / a meridian at 45 N
    from pyproj import Geod
    g = Geod(ellps="WGS84")
    dx = g.inv(-66.0, 45.0, -66.0 + 2.7e-6, 45.0)[2]
    dy = g.inv(-66.0, 45.0, -66.0, 45.0 + 2.7e-6)[2]
    assert text == f"2.7e-06° ({dx:.3g} m x {dy:.3g} m)"
    assert " m," not in text and not text.startswith("2.7e-06 m")


def test_the_cli_prints_the_unit(run_cli, make_geotiff, tmp_path):
    import geopandas as gpd
    from shapely.geometry import box
    img = make_geotiff(np.full((3, 40, 40), 100, np.uint8), crs="EPSG:4326", res=1e-5, origin=(-66.0, 45.0))
    gpd.GeoDataFrame({"class": [1]}, geometry=[box(-66.0, 44.9998, -65.9998, 45.0)],
                     crs="EPSG:4326").to_file(tmp_path / "l.gpkg")
    code, out, err = run_cli("rasterize", img, tmp_path / "l.gpkg", "--class-field", "class", "--classes", "1=a",
                             "-o", tmp_path / "m.tif")
    assert code == 0, err
    assert "1e-05° (0.788 m x 1.11 m)" in out and "1e-05 m" not in out  # 1e-5° of longitude at 45.0 N
