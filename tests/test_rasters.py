"""geonav.io.rasters: opening any GDAL raster, loud georeference checks, one validity mask, band choice."""
import numpy as np
import pytest
import rasterio
import rasterio.shutil
from affine import Affine
from rasterio.control import GroundControlPoint
from rasterio.enums import ColorInterp

from conftest import MA_IMAGE, NB1
from geonav.errors import InputError, MissingCRS, RasterReadError, UnsupportedGeoreference
from geonav.grid import Window
from geonav.io.rasters import open_raster, parse_bands, read_window


def _rgb(h=6, w=5, seed=0):
    return np.random.default_rng(seed).integers(1, 250, size=(3, h, w), dtype=np.uint8)


def test_real_tiles_open_with_their_grid():
    with open_raster(MA_IMAGE) as src:
        assert src.grid.crs.to_epsg() == 26986
        assert src.grid.shape == (901, 1182) and src.bands == (1, 2, 3)
        assert src.dataset.nodata == 255
    with open_raster(NB1) as src:
        assert src.grid.crs.to_epsg() == 2953 and src.grid.res == (0.5, 0.5)  # trust the transform, not "1m"
        data, valid = src.read()
        assert data.shape == (3, 341, 280) and valid.all()


def test_no_crs_is_refused_with_a_crs_hint_and_accepted_with_one(make_geotiff):
    p = make_geotiff(_rgb(), crs=None)
    with pytest.raises(MissingCRS, match=r"img.tif has no CRS; pass `crs` EPSG:xxxx"):
        with open_raster(p):
            pass
    with open_raster(p, crs="EPSG:32633") as src:
        assert src.grid.crs.to_epsg() == 32633 and src.grid.transform.c == 500000.0
    with pytest.raises(InputError, match="`crs` 'EPSG:nope'"):
        with open_raster(p, crs="EPSG:nope"):
            pass


def test_png_with_a_world_file_needs_crs(tmp_path):
    from PIL import Image
    p = tmp_path / "photo.png"
    Image.fromarray(np.moveaxis(_rgb(8, 10), 0, -1)).save(p)
    (tmp_path / "photo.pgw").write_text("0.5\n0\n0\n-0.5\n300000.25\n5000000.25\n")  # centre of the first pixel
    with pytest.raises(MissingCRS, match="`crs`"):
        with open_raster(p):
            pass
    with open_raster(p, crs="EPSG:32620") as src:
        assert src.grid.transform == Affine(0.5, 0, 300000.0, 0, -0.5, 5000000.5)
        assert src.grid.crs.to_epsg() == 32620
    (tmp_path / "photo.pgw").unlink()
    with pytest.raises(UnsupportedGeoreference, match=r"no geotransform \(no world file found\)"):
        with open_raster(p, crs="EPSG:32620"):
            pass


@pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")
def test_gcp_only_raster_is_refused_with_gdalwarp_hint(tmp_path):
    p = tmp_path / "gcps.tif"
    gcps = [GroundControlPoint(0, 0, 500000, 6000000), GroundControlPoint(0, 10, 500010, 6000000),
            GroundControlPoint(10, 0, 500000, 5999990), GroundControlPoint(10, 10, 500010, 5999990)]
    with rasterio.open(p, "w", driver="GTiff", height=10, width=10, count=1, dtype="uint8") as dst:
        dst.write(np.ones((1, 10, 10), np.uint8))
        dst.gcps = (gcps, "EPSG:32633")
    with pytest.raises(UnsupportedGeoreference, match=r"only by 4 GCPs.*gdalwarp"):
        with open_raster(p):
            pass


def test_rotated_raster_is_refused(make_geotiff):
    t = Affine.translation(500000, 6000000) @ Affine.rotation(15) @ Affine.scale(1, -1)
    p = make_geotiff(_rgb(), transform=t)
    with pytest.raises(UnsupportedGeoreference, match=r"rotated.*gdalwarp"):
        with open_raster(p):
            pass


def test_unopenable_and_missing_files(tmp_path):
    bad = tmp_path / "notes.tif"
    bad.write_text("this is not an image")
    with pytest.raises(RasterReadError, match=r"notes.tif: GDAL cannot open it"):
        with open_raster(bad):
            pass
    with pytest.raises(RasterReadError, match="no such file"):
        with open_raster(tmp_path / "missing.tif"):
            pass


def test_nodata_value_marks_pixels_invalid(make_geotiff):
    data = _rgb()
    data[:, 1, 2] = 255          # nodata in every band: invalid
    data[0, 3, 3] = 255          # a saturated red pixel, the other bands hold data: still valid
    p = make_geotiff(data, nodata=255)
    with open_raster(p) as src:
        _, valid = src.read()
    expected = np.ones((6, 5), bool)
    expected[1, 2] = False
    np.testing.assert_array_equal(valid, expected)


def test_internal_mask_marks_pixels_invalid(tmp_path):
    p = tmp_path / "masked.tif"
    mask = np.full((6, 5), 255, np.uint8)
    mask[:2, :] = 0
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True):
        with rasterio.open(p, "w", driver="GTiff", height=6, width=5, count=3, dtype="uint8",
                           crs="EPSG:32633", transform=Affine(1, 0, 0, 0, -1, 6)) as dst:
            dst.write(_rgb())
            dst.write_mask(mask)
    assert not (tmp_path / "masked.tif.msk").exists()
    with open_raster(p) as src:
        _, valid = src.read()
    np.testing.assert_array_equal(valid, mask > 0)


def test_alpha_band_is_the_mask_and_not_a_default_band(tmp_path):
    p = tmp_path / "rgba.tif"
    alpha = np.full((6, 5), 255, np.uint8)
    alpha[:, 0] = 0
    with rasterio.open(p, "w", driver="GTiff", height=6, width=5, count=4, dtype="uint8", photometric="RGB",
                       alpha="YES", crs="EPSG:32633", transform=Affine(1, 0, 0, 0, -1, 6)) as dst:
        dst.write(np.concatenate([_rgb(), alpha[None]]))
    with rasterio.open(p) as ds:
        assert ds.colorinterp[3] == ColorInterp.alpha
    with open_raster(p) as src:
        assert src.bands == (1, 2, 3)
        data, valid = src.read()
    assert data.shape == (3, 6, 5)
    np.testing.assert_array_equal(valid, alpha > 0)


def test_band_selection(make_geotiff):
    data = np.stack([np.full((4, 4), v, np.uint16) for v in (10, 20, 30, 40)])
    p = make_geotiff(data)
    with open_raster(p, bands="4,1") as src:
        assert src.bands == (4, 1)
        d, _ = src.read()
    assert d[:, 0, 0].tolist() == [40, 10]
    with open_raster(p, bands=[1, 2, 3, 4]) as src:
        assert src.count == 4
    with pytest.raises(InputError, match=r"has 4 band\(s\); band\(s\) \[5\] do not exist"):
        with open_raster(p, bands="1,5"):
            pass
    with pytest.raises(InputError, match="`bands` 'r,g,b'"):
        parse_bands("r,g,b")
    assert parse_bands(None) is None and parse_bands("1, 2,3") == (1, 2, 3)


def test_windows_boundless_and_strict(make_geotiff):
    data = _rgb(10, 12)
    p = make_geotiff(data)
    with open_raster(p) as src:
        full, _ = src.read()
        part, valid = src.read(Window(-2, 8, 5, 6))
        with pytest.raises(InputError, match="extends outside"):
            src.read(Window(-2, 8, 5, 6), boundless=False)
        np.testing.assert_array_equal(src.read(Window(2, 3, 4, 5))[0], full[:, 2:6, 3:8])
    np.testing.assert_array_equal(part[:, 2:, :4], full[:, :3, 8:12])
    assert valid[2:, :4].all() and not valid[:2].any() and not valid[:, 4:].any()
    assert not part[:, :2].any()


def test_vrt_opens_like_its_source(make_geotiff, tmp_path):
    p = make_geotiff(_rgb(), nodata=0)
    vrt = tmp_path / "img.vrt"
    rasterio.shutil.copy(p, vrt, driver="VRT")
    with open_raster(p) as a, open_raster(vrt) as b:
        assert a.grid.same_as(b.grid)
        np.testing.assert_array_equal(a.read()[0], b.read()[0])


def test_read_window_on_an_open_dataset(make_geotiff):
    p = make_geotiff(_rgb(), nodata=0)
    with rasterio.open(p) as ds:
        d, v = read_window(ds, Window(0, 0, 6, 5), bands=[2])
    assert d.shape == (1, 6, 5) and v.all()


@pytest.mark.parametrize("dtype,nodata", [("uint8", 255), ("int16", -9999), ("float32", float("nan")),
                                          ("uint8", 300.0)])
def test_validity_from_a_nodata_value_matches_gdals_mask(make_geotiff, dtype, nodata):
    """read_window computes nodata-value masks from the pixels (no second decode): GDAL's masks are the oracle."""
    import rasterio
    rng = np.random.default_rng(3)
    data = rng.integers(0, 4, (3, 40, 50)).astype(dtype)
    if dtype == "float32":
        data[rng.random(data.shape) < 0.3] = np.nan
    elif float(nodata).is_integer() and np.iinfo(dtype).min <= nodata <= np.iinfo(dtype).max:
        data[rng.random(data.shape) < 0.3] = nodata
    data[:, 5:9, 7:20] = data[0, 0, 0] if dtype != "float32" else np.nan
    if dtype != "float32" and nodata == 255:
        data[:, 5:9, 7:20] = 255
    path = make_geotiff(data, nodata=nodata if dtype != "uint8" or nodata == 255 else None,
                        tiled=True, blockxsize=16, blockysize=16)
    if nodata == 300.0:  # a nodata value a uint8 band cannot hold: no pixel matches it
        with rasterio.open(path, "r+") as ds:
            ds.nodata = 0
        nodata = 0
    with rasterio.open(path) as ds:
        # GDAL's masks, except that a NaN in any band is never data (issue 11: NaN would reach the CNN)
        finite = np.isfinite(ds.read()).all(axis=0) if dtype == "float32" else True
        want = ds.read_masks().astype(bool).any(axis=0) & finite
        for bands in ([1], [1, 2, 3], [3, 1]):
            win = Window(3, 4, 30, 40)
            _, valid = read_window(ds, win, bands=bands)
            oracle = ds.read_masks(bands, window=win.to_rasterio()).astype(bool).any(axis=0)
            if dtype == "float32":
                oracle &= np.isfinite(ds.read(bands, window=win.to_rasterio())).all(axis=0)
            assert np.array_equal(valid, oracle), (dtype, nodata, bands)
        _, valid = read_window(ds, Window(0, 0, 40, 50), bands=[1, 2, 3])
        assert np.array_equal(valid, want)
        assert not valid.all()
