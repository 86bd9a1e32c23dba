"""geonav.io.geotiff: tiled, compressed GeoTIFFs / COGs; failures at any stage leave nothing behind."""
import os

import numpy as np
import pytest
import rasterio
from affine import Affine
from pyproj import CRS

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.geotiff import GeoTiffWriter, write_geotiff

GRID = RasterGrid(40, 50, Affine(2.0, 0, 300000.0, 0, -2.0, 5000000.0), CRS.from_epsg(32620))


def test_window_by_window_write_with_names_tags_and_nodata(tmp_path):
    p = tmp_path / "out.tif"
    data = np.arange(2 * 40 * 50, dtype=np.float32).reshape(2, 40, 50)
    with GeoTiffWriter(p, GRID, count=2, dtype="float32", nodata=-1.0, band_names=["a", "b"],
                       tags={"K": 1}, geotiff_tile_px=16) as w:
        assert not p.exists()  # nothing at the target until the block ends
        w.write(data[:, :20], Window(0, 0, 20, 50))
        w.write(data[:, 20:], Window(20, 0, 20, 50))
    with rasterio.open(p) as ds:
        np.testing.assert_array_equal(ds.read(), data)
        assert ds.descriptions == ("a", "b") and ds.nodata == -1.0 and ds.tags()["K"] == "1"
        assert ds.transform == GRID.transform and CRS.from_user_input(ds.crs.to_wkt()).to_epsg() == 32620
        assert ds.profile["tiled"] and ds.block_shapes[0] == (16, 16) and ds.profile["compress"] == "deflate"
    assert sorted(os.listdir(tmp_path)) == ["out.tif"]


def test_overviews_and_cog(tmp_path):
    grid = RasterGrid(600, 700, Affine(1, 0, 0, 0, -1, 600), CRS.from_epsg(32620))
    data = np.random.default_rng(0).integers(0, 255, (1, 600, 700), dtype=np.uint8)
    write_geotiff(tmp_path / "cog.tif", data, grid, cog=True)
    with rasterio.open(tmp_path / "cog.tif") as ds:
        assert ds.overviews(1) and ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        np.testing.assert_array_equal(ds.read(), data)
    assert sorted(os.listdir(tmp_path)) == ["cog.tif"]


@pytest.mark.parametrize("stage", ["write", "overviews", "cog"])
def test_a_failure_at_any_stage_leaves_no_file_and_no_temporary(tmp_path, monkeypatch, stage):
    grid = RasterGrid(600, 700, Affine(1, 0, 0, 0, -1, 600), CRS.from_epsg(32620))
    p = tmp_path / "out.tif"
    if stage == "overviews":
        monkeypatch.setattr(rasterio.io.DatasetWriter, "build_overviews",
                            lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    if stage == "cog":
        monkeypatch.setattr(rasterio.shutil, "copy", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises((OSError, KeyboardInterrupt)):
        with GeoTiffWriter(p, grid, count=1, dtype="uint8", overviews=True, cog=(stage == "cog")) as w:
            w.write(np.zeros((1, 600, 700), np.uint8))
            if stage == "write":
                raise KeyboardInterrupt
    assert os.listdir(tmp_path) == []


def test_refusals(tmp_path):
    with pytest.raises(InputError, match="band names"):
        GeoTiffWriter(tmp_path / "x.tif", GRID, count=2, dtype="uint8", band_names=["a"])
    with pytest.raises(InputError, match="writing 3 bands into a 1-band file"):
        with GeoTiffWriter(tmp_path / "x.tif", GRID, count=1, dtype="uint8") as w:
            w.write(np.zeros((3, 40, 50), np.uint8))
    assert os.listdir(tmp_path) == []
