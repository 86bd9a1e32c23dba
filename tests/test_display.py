"""Pixel sizes are shown in the CRS's unit with the metric size beside it (no "2.7e-06 m" for lon/lat)."""
import numpy as np
import pytest
from affine import Affine
from pyproj import CRS

from geonav.grid import RasterGrid
from geonav_cli.options import format_resolution


@pytest.mark.parametrize("epsg, res, expected", [
    (32633, 0.5, "0.5 m"),
    (2249, 1.0, "1 US ft (0.305 m)"),       # Massachusetts State Plane, US survey feet
    (2272, 2.0, "2 US ft (0.61 m)"),
])
def test_projected_units(epsg, res, expected):
    grid = RasterGrid(10, 10, Affine(res, 0, 1000.0, 0, -res, 1000.0), CRS.from_epsg(epsg))
    assert format_resolution(grid) == expected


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
