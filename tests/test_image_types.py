"""Any common image type (uint8, uint16, int16, float32 with NaN), value-range refusal, GSD, band files.

Real data: the Massachusetts tile (and variants made from it in code: x16 as uint16, x8-1000 as
int16, /255 as float32 reflectance with NaN nodata and no nodata tag), SpaceNet Atlanta at 0.5 m,
the WorldView Las Vegas band files. Oracles: the uint8 tile itself (patches and probabilities of a
variant are those of the tile, mapped), and GDAL's own warper (rasterio.warp.reproject) for GSD.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.warp import Resampling, reproject

from classify_helpers import make_bundle, read_all
from conftest import MA_IMAGE, MA_LABELS

from geonav.core.radiometry import ValueRangeError
from geonav.errors import InputError
from geonav.io.rasters import open_raster

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
if not DATA.exists():
    DATA = Path("/work/shared/data")
ATLANTA = DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_rgba.tif"
VEGAS = DATA / "worldview-vegas-bands"
R0, H, W = 240, 240, 280  # a crop of the Massachusetts tile, rows 240..480, with buildings in both halves

#: variant name -> (dtype, forward map of uint8 values, nodata tag or None)
VARIANTS = {
    "uint16": ("uint16", lambda x: x.astype(np.float64) * 16, 255 * 16),
    "int16": ("int16", lambda x: x.astype(np.float64) * 8 - 1000, 255 * 8 - 1000),
    "float32": ("float32", lambda x: x.astype(np.float64) / 255, None),  # NaN nodata, no tag
}


def _write(path, data, like, *, nodata):
    prof = dict(driver="GTiff", height=data.shape[1], width=data.shape[2], count=data.shape[0],
                dtype=data.dtype.name, crs=like.crs, transform=like.transform)
    if nodata is not None:
        prof["nodata"] = nodata
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(data)
        dst.colorinterp = like.colorinterp[:data.shape[0]]
    return path


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    """The uint8 crop and its variants: name -> path."""
    d = tmp_path_factory.mktemp("types")
    with rasterio.open(MA_IMAGE) as src:
        win = ((R0, R0 + H), (0, W))
        x = src.read(window=win)
        like = type("L", (), {"crs": src.crs, "transform": src.window_transform(win), "colorinterp": src.colorinterp})
    x[:, 200:230, 0:40] = 255  # a nodata hole (the tile's nodata value), to be carried by every variant
    hole = np.all(x == 255, axis=0)
    out = {"uint8": _write(d / "uint8.tif", x, like, nodata=255)}
    for name, (dtype, fwd, nodata) in VARIANTS.items():
        v = fwd(x)
        if nodata is None:
            v[:, hole] = np.nan
        out[name] = _write(d / f"{name}.tif", v.astype(dtype), like, nodata=nodata)
    # an untagged float image with a NaN block where the tile is valid: NaN must not count as data
    v = x.astype(np.float32)
    v[:, 40:80, 50:120] = np.nan
    out["nan-block"] = _write(d / "nanblock.tif", v, like, nodata=None)
    return out


def _build(path, **cfg):
    from geonav.core.splits import SplitSpec
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, build_dataset
    opts = ClassOptions(class_field="class", classes="1=building")
    conf = DatasetConfig(method="B", count=300, background="other", seed=3, split=SplitSpec("halves"), **cfg)
    return build_dataset([ImagePair(str(path), str(MA_LABELS))], opts, conf).training_set


@pytest.fixture(scope="module")
def sets(tiles):
    return {name: _build(p) for name, p in tiles.items() if name != "nan-block"}


def test_nan_without_nodata_tag_is_invalid(tiles):
    with open_raster(tiles["nan-block"]) as src:
        assert src.dataset.nodata is None
        pixels, valid = src.read()
    assert not valid[40:80, 50:120].any()
    assert valid[:40].all() or valid[:40].mean() > 0.99
    ts = _build(tiles["nan-block"])
    assert np.isfinite(ts.patches).all()  # no patch reaches into the NaN block (max_nodata 0)
    r, c = ts.rows, ts.cols
    assert not np.any((r > 40 - 15) & (r < 80 + 14) & (c > 50 - 15) & (c < 120 + 14))


@pytest.mark.parametrize("name", list(VARIANTS))
def test_dataset_keeps_the_image_type_and_equals_the_uint8_patches_mapped(sets, name):
    ref, ts = sets["uint8"], sets[name]
    dtype, fwd, _ = VARIANTS[name]
    assert ts.patches.dtype == np.dtype(dtype) and ts.dtype == dtype
    assert np.array_equal(ts.rows, ref.rows) and np.array_equal(ts.cols, ref.cols)
    assert np.array_equal(ts.targets, ref.targets) and np.array_equal(ts.split, ref.split)
    np.testing.assert_allclose(ts.patches.astype(np.float64), fwd(ref.patches), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ts.value_range, fwd(ref.value_range), rtol=1e-5, atol=1e-6)
    assert ref.dtype == "uint8" and 0 <= ref.value_range.min() and ref.value_range.max() <= 255


def _model(tmp_path, ts, name):
    from geonav.io.datasetfile import write_dataset
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.train import train_model
    write_dataset(tmp_path / f"{name}.npz", ts)
    res = train_model(tmp_path / f"{name}.npz", tmp_path / f"{name}.lrnav",
                      config=TrainConfig(epochs=1, seed=1, device="cpu", augment="none"))
    return res.bundle


def _probs(bundle, image, out, **kw):
    from geonav.pipeline.classify import classify_image
    classify_image(bundle, image, out, device="cpu", block_px=128, quicklook=False, **kw)
    return read_all(out)[0]


@pytest.fixture(scope="module")
def models(sets, tmp_path_factory):
    d = tmp_path_factory.mktemp("typemodels")
    return {name: _model(d, sets[name], name) for name in ("uint8", "uint16")}


def test_model_stores_normalisation_and_range_in_input_units(models, tmp_path):
    from geonav import load_model, save_model
    m8, m16 = models["uint8"], models["uint16"]
    np.testing.assert_allclose(m16.mean, 16 * m8.mean, rtol=1e-6)
    np.testing.assert_allclose(m16.std, 16 * m8.std, rtol=1e-6)
    np.testing.assert_allclose(m16.training_range, 16 * m8.training_range)
    save_model(tmp_path / "m.lrnav", m16)
    back = load_model(tmp_path / "m.lrnav")
    assert back.dtype == "uint16" and back.gsd_m == pytest.approx(0.99908, abs=1e-4)
    np.testing.assert_allclose(back.training_range, m16.training_range)
    assert back.band_names == ("red", "green", "blue")


@pytest.mark.parametrize("name, rescale", [("uint16", "0.0625"), ("int16", "-1000,1040"), ("float32", "255")])
def test_value_range_is_refused_and_rescale_gives_the_uint8_result(models, tiles, tmp_path, name, rescale):
    m8 = models["uint8"]
    ref = _probs(m8, tiles["uint8"], tmp_path / "ref.tif")
    with pytest.raises(ValueRangeError, match=r"band 1 holds values .*rescale"):
        _probs(m8, tiles[name], tmp_path / "bad.tif")
    assert not (tmp_path / "bad.tif").exists()
    got = _probs(m8, tiles[name], tmp_path / "ok.tif", rescale=rescale)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got, ref, atol=2e-5, equal_nan=True)


def test_a_uint16_model_refuses_an_8bit_image(models, tiles, tmp_path):
    with pytest.raises(ValueRangeError, match="far below"):
        _probs(models["uint16"], tiles["uint8"], tmp_path / "p.tif")
    got = _probs(models["uint16"], tiles["uint16"], tmp_path / "q.tif")
    assert np.isfinite(got).mean() > 0.5


def test_model_files_without_input_metadata_still_load_as_uint8(models, tmp_path):
    from geonav import load_model, save_model
    save_model(tmp_path / "new.lrnav", models["uint8"])
    data = (tmp_path / "new.lrnav").read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    doc = json.loads(header["__metadata__"]["lrnav"])
    del doc["input"]  # as written before image types were recorded
    header["__metadata__"]["lrnav"] = json.dumps(doc)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    (tmp_path / "old.lrnav").write_bytes(struct.pack("<Q", len(head)) + head + data[8 + n:])
    old = load_model(tmp_path / "old.lrnav")
    assert old.dtype == "uint8" and old.gsd_m is None and old.value_range is None
    np.testing.assert_array_equal(old.training_range, [[0, 255]] * 3)
    assert old.band_names == ("red", "green", "blue")  # from the training provenance


# --- GSD ------------------------------------------------------------------------------------------

def test_half_metre_image_by_a_one_metre_model_equals_gdal_resampling_first(tmp_path):
    from geonav.core.gsd import grid_at_gsd
    b1 = make_bundle(2, classes=("building", "other"))
    b1.gsd_m = 1.0
    b0 = make_bundle(2, classes=("building", "other"))  # the same weights, no GSD: reads images as they are
    got = _probs(b1, ATLANTA, tmp_path / "direct.tif")
    with rasterio.open(ATLANTA) as src:
        from geonav.io.rasters import grid_of
        target = grid_at_gsd(grid_of(src), 1.0)
        dst = np.zeros((3, target.height, target.width), dtype=np.uint8)
        reproject(src.read([1, 2, 3]), dst, src_transform=src.transform, src_crs=src.crs,
                  dst_transform=target.transform, dst_crs=src.crs, resampling=Resampling.average)
        prof = dict(driver="GTiff", height=target.height, width=target.width, count=3, dtype="uint8",
                    crs=src.crs, transform=target.transform)
    with rasterio.open(tmp_path / "warped.tif", "w", **prof) as out:
        out.write(dst)
    ref = _probs(b0, tmp_path / "warped.tif", tmp_path / "ref.tif")
    arr, prof_got, *_ = read_all(tmp_path / "direct.tif")
    assert got.shape == ref.shape == (2, target.height, target.width)
    assert prof_got["transform"].almost_equals(target.transform)
    both = np.isfinite(got) & np.isfinite(ref)
    assert both.mean() > 0.75  # all but the 14-px edge
    np.testing.assert_allclose(got[both], ref[both], atol=1e-5)
    with pytest.raises(InputError, match="GSD of 0.5 m .*trained at 1 m and resampling is switched off.*gdalwarp"):
        _probs(b1, ATLANTA, tmp_path / "no.tif", resample=False)


def test_dataset_gsd_resamples_with_gdal_before_cutting(tiles):
    ts = _build(tiles["uint8"], gsd_m=2.0)
    assert ts.gsd_m == 2.0
    im = ts.meta["images"][0]
    with rasterio.open(tiles["uint8"]) as src:
        x = src.read()
        from geonav.core.gsd import grid_at_gsd
        from geonav.io.rasters import grid_of
        target = grid_at_gsd(grid_of(src), 2.0)
        dst = np.zeros((3, target.height, target.width), dtype=np.uint8)
        reproject(x, dst, src_transform=src.transform, src_crs=src.crs, src_nodata=255, dst_nodata=255,
                  dst_transform=target.transform, dst_crs=src.crs, resampling=Resampling.average)
    assert (im["height"], im["width"]) == (target.height, target.width)
    from geonav.core.patches import cut_patches
    np.testing.assert_array_equal(ts.patches, cut_patches(dst, ts.rows, ts.cols, 29))


# --- band files -----------------------------------------------------------------------------------

def test_band_files_stack_into_a_four_band_model_that_warns_on_another_order(tmp_path, run_cli):
    files = [VEGAS / f"WV03_Las_Vegas_{b}.tif" for b in "RGBN"]
    code, out, err = run_cli("stack", *files, "-o", tmp_path / "rgbn.vrt")
    assert code == 0, err
    assert "4 bands (red, green, blue, nir)" in out
    with open_raster(tmp_path / "rgbn.vrt") as src:
        px, valid = src.read()
    for i, f in enumerate(files):
        with rasterio.open(f) as ds:
            np.testing.assert_array_equal(px[i], ds.read(1))
    code, out, err = run_cli("dataset", tmp_path / "rgbn.vrt", "--label",
                             f"target={VEGAS / 'WV03_Las_Vegas_polygons.gpkg'}", "--method", "B", "--background",
                             "other", "--count", "400", "--split", "blocks:64", "-o", tmp_path / "v.npz",
                             "--no-quicklook")
    assert code == 0, err
    code, out, err = run_cli("train", tmp_path / "v.npz", "-o", tmp_path / "v.lrnav", "--epochs", "1",
                             "--device", "cpu")
    assert code == 0, err
    from geonav import load_model
    m = load_model(tmp_path / "v.lrnav")
    assert m.net.arch.in_channels == 4 and m.band_names == ("red", "green", "blue", "nir")
    assert run_cli("stack", *[files[i] for i in (2, 1, 0, 3)], "-o", tmp_path / "bgrn.vrt")[0] == 0
    from geonav.pipeline.classify import prepare_input
    assert prepare_input(m, tmp_path / "rgbn.vrt").notes == ()
    notes = prepare_input(m, tmp_path / "bgrn.vrt").notes
    assert len(notes) == 1 and "blue, green, red, nir but the model was trained on red, green, blue, nir" in notes[0]


def test_band_files_on_different_grids_or_with_several_bands_are_refused(tmp_path, make_geotiff):
    from geonav.io.bandstack import stack_bands
    other = make_geotiff(np.zeros((1, 50, 60), np.uint8), crs="EPSG:26911", name="other.tif")
    with pytest.raises(InputError, match="not on the grid of"):
        stack_bands([VEGAS / "WV03_Las_Vegas_R.tif", other], tmp_path / "x.vrt")
    with pytest.raises(InputError, match="has 3 bands; band files must hold one band each"):
        stack_bands([VEGAS / "WV03_Las_Vegas_R.tif", MA_IMAGE], tmp_path / "x.vrt")
    assert not (tmp_path / "x.vrt").exists()


def test_gsd_is_in_ground_metres_web_mercator_against_pyproj_factors():
    from affine import Affine
    from pyproj import CRS, Proj
    from geonav.core.gsd import grid_at_gsd, ground_pixel_size_m
    from geonav.grid import RasterGrid
    g = RasterGrid(200, 200, Affine(4.77, 0, 0.0, 0, -4.77, 4579425.0), CRS.from_epsg(3857))  # about 38 deg N
    x, y = g.xy(100, 100)
    from pyproj import Transformer
    lon, lat = Transformer.from_crs(3857, 4326, always_xy=True).transform(x, y)
    k = Proj("EPSG:3857").get_factors(lon, lat).parallel_scale  # pyproj's (spherical) point scale factor
    from geonav.core.gsd import ground_gsd_m
    gx, gy = ground_pixel_size_m(g)  # geodesics on the ellipsoid: within 0.3 % of each other
    assert abs(gx / gy - 1) < 5e-3 and ground_gsd_m(g) == pytest.approx(4.77 / k, rel=2e-3)  # the 3.76 m
    one = grid_at_gsd(g, 1.0)  # 1 ground metre: about 1.27 projected metres here
    assert one.res[0] == pytest.approx(k, rel=5e-3) and one.transform.c == g.transform.c
    assert one.width * one.res[0] >= g.width * g.res[0] > (one.width - 1) * one.res[0]
