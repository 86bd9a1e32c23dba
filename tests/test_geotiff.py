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


def _gdal_average_overviews(tmp_path, data, grid, nodata, factors):
    """Oracle: GDAL's own average overviews of the same pixels."""
    from rasterio.enums import Resampling
    p = tmp_path / "oracle.tif"
    with rasterio.open(p, "w", driver="GTiff", height=grid.height, width=grid.width, count=data.shape[0],
                       dtype=data.dtype.name, nodata=nodata, crs=grid.crs.to_wkt(), transform=grid.transform) as ds:
        ds.write(data)
        ds.build_overviews(factors, Resampling.average)
    with rasterio.open(p) as ds:
        return [ds.read(out_shape=(data.shape[0], -(-grid.height // f), -(-grid.width // f))) for f in factors]


@pytest.mark.parametrize("dtype,nodata", [("float32", float("nan")), ("uint8", 255), ("float32", -9999.0)])
def test_cog_overviews_built_from_the_blocks_match_gdals(tmp_path, dtype, nodata):
    """Blocks on the coarsest overview grid: overviews are averaged from the blocks as written (no re-read);
    the first level equals GDAL's average of the same pixels, and the file is a COG."""
    grid = RasterGrid(1100, 1300, Affine(1, 0, 0, 0, -1, 1100), CRS.from_epsg(32620))
    rng = np.random.default_rng(4)
    data = rng.integers(0, 250, (2, 1100, 1300)).astype(dtype)
    data[:, rng.random((1100, 1300)) < 0.2] = nodata
    data[:, 100:300, 200:600] = nodata
    with GeoTiffWriter(tmp_path / "cog.tif", grid, count=2, dtype=dtype, nodata=nodata, geotiff_tile_px=512, cog=True) as w:
        assert w._block_ovr is not None
        for r in range(0, 1100, 512):
            for c in range(0, 1300, 512):
                win = Window(r, c, min(512, 1100 - r), min(512, 1300 - c))
                w.write(data[:, win.row_off:win.row_off + win.height, win.col_off:win.col_off + win.width], win)
        assert w._block_ovr is not None  # every block was on the grid: no GDAL overview pass
    with rasterio.open(tmp_path / "cog.tif") as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG" and ds.compression is not None
        factors = ds.overviews(1)
        assert factors == [2, 4, 8]
        np.testing.assert_array_equal(ds.read(), data)
        levels = [ds.read(out_shape=(2, -(-1100 // f), -(-1300 // f))) for f in factors]
    oracle = _gdal_average_overviews(tmp_path, data, grid, nodata, factors)
    np.testing.assert_allclose(levels[0].astype(float), oracle[0].astype(float), atol=1 if dtype == "uint8" else 1e-4)
    missing = (lambda v: np.isnan(v)) if np.isnan(nodata) else (lambda v: v == nodata)
    assert np.array_equal(missing(levels[0]), missing(oracle[0]))
    assert not np.isnan(levels[0]).any() or np.isnan(nodata)  # a numeric nodata stays numeric in the overviews
    assert sorted(os.listdir(tmp_path)) == ["cog.tif", "oracle.tif"]


def test_cog_overviews_fall_back_to_gdal_for_windows_off_the_grid(tmp_path):
    grid = RasterGrid(600, 700, Affine(1, 0, 0, 0, -1, 600), CRS.from_epsg(32620))
    data = np.random.default_rng(0).random((1, 600, 700)).astype(np.float32)
    with GeoTiffWriter(tmp_path / "cog.tif", grid, count=1, dtype="float32", nodata=float("nan"), cog=True) as w:
        w.write(data[:, :301], Window(0, 0, 301, 700))
        w.write(data[:, 301:], Window(301, 0, 299, 700))
        assert w._block_ovr is None
    with rasterio.open(tmp_path / "cog.tif") as ds:
        assert ds.overviews(1) == [2, 4] and ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        np.testing.assert_array_equal(ds.read(), data)
    assert sorted(os.listdir(tmp_path)) == ["cog.tif"]


def test_a_failure_while_averaging_blocks_leaves_no_temporary(tmp_path, monkeypatch):
    from geonav.io.overviews import BlockOverviews
    grid = RasterGrid(600, 700, Affine(1, 0, 0, 0, -1, 600), CRS.from_epsg(32620))
    monkeypatch.setattr(BlockOverviews, "add", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk (is )?full"):
        with GeoTiffWriter(tmp_path / "out.tif", grid, count=1, dtype="uint8", cog=True) as w:
            w.write(np.zeros((1, 600, 700), np.uint8))
    assert os.listdir(tmp_path) == []
