"""The public API (``from geonav import ...``): array functions agree byte for byte with the file pipeline."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import rasterio

import geonav
from classify_helpers import CLASSES, make_bundle, smooth_image, write_image
from geonav import (Probabilities, RasterGrid, classify_array, classify_image, cost_from_probabilities,
                    load_profile, open_raster, route_on_array, route_on_raster, write_route)
from geonav.config import CostProfile
from geonav.errors import ConfigError, GeonavError, InputError
from geonav.pipeline.classify import BlockEngine

PROFILE = CostProfile(weights={"building": 30, "road": -30, "grass": -20, "debris": 20}, c_unknown=30, c_min=1)


@pytest.fixture(scope="module")
def bundle():
    return make_bundle(3)


def test_every_public_name_resolves():
    for name in geonav.__all__:
        assert getattr(geonav, name).__doc__, name
    with pytest.raises(AttributeError):
        geonav.no_such_name  # noqa: B018


def test_import_geonav_is_light():
    code = ("import sys, geonav; from geonav import RasterGrid, open_raster, load_profile; "
            "print(sorted(m for m in ('torch', 'dask', 'geonav_cli', 'tqdm') if m in sys.modules))")  # rasterio itself imports click
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert json.loads(out.replace("'", '"')) == []


@pytest.mark.parametrize("mode, nodata", [("dense", None), ("fast", None), ("dense", 0)])
def test_classify_array_is_exactly_the_bytes_classify_image_writes(tmp_path, bundle, mode, nodata):
    data = smooth_image(90, 110, seed=11)
    if nodata is not None:
        data[:, 40:47, 50:60] = 0  # a nodata hole
    path = write_image(tmp_path / "img.tif", data, nodata=nodata)
    engine = BlockEngine(bundle, mode=mode, device="cpu", tile_px=16 if mode == "dense" else 8)
    res = classify_image(bundle, path, tmp_path / "p.tif", mode=mode, block_px=48, engine=engine,
                         cost_path=tmp_path / "c.tif", cost_profile=PROFILE)
    with open_raster(path) as src:  # the validity the file pipeline sees (nodata value, masks)
        pixels, valid = src.read(src.grid.full_window(), boundless=False)
    probs = classify_array(bundle, pixels, valid, mode=mode, block_px=1000, engine=engine)
    with rasterio.open(tmp_path / "p.tif") as ds:
        written = ds.read()
    with rasterio.open(tmp_path / "c.tif") as ds:
        cost_written = ds.read(1)
    assert isinstance(probs, Probabilities) and probs.class_names == CLASSES
    assert probs.values.dtype == np.float32 and probs.shape == written.shape == (4,) + res.grid.shape
    assert probs.values.tobytes() == written.tobytes()
    assert cost_from_probabilities(probs, PROFILE).tobytes() == cost_written.tobytes()
    if nodata is not None:
        assert np.isnan(probs["building"][43, 55])


def test_classify_array_refuses_what_does_not_fit(bundle):
    with pytest.raises(InputError) as exc:
        classify_array(bundle, np.zeros((4, 40, 40), np.uint8), device="cpu")
    assert exc.value.param == "pixels"
    with pytest.raises(InputError, match="smaller than"):
        classify_array(bundle, np.zeros((3, 20, 40), np.uint8), device="cpu")
    with pytest.raises(InputError) as exc:
        classify_array(bundle, np.zeros((3, 40, 40), np.uint8), np.zeros((40, 40), bool), device="cpu")
    assert exc.value.param == "valid"
    with pytest.raises(InputError) as exc:
        classify_array(bundle, np.zeros((3, 40, 40), np.uint8), mode="sparse", device="cpu")
    with pytest.raises(ConfigError):  # the profile must weigh exactly the classes
        cost_from_probabilities(Probabilities(np.zeros((2, 1, 1), np.float32), ("a", "b")), PROFILE)
    with pytest.raises(InputError) as exc:
        cost_from_probabilities(np.zeros((4, 1, 1), np.float32), PROFILE)
    assert exc.value.param == "class_names"


def test_route_on_array_equals_route_on_raster(tmp_path):
    rng = np.random.default_rng(4)
    cost = (1 + 20 * rng.random((60, 80))).astype(np.float32)
    cost[10:50, 38:42] = np.nan  # a wall with gaps at the top and bottom
    from affine import Affine
    from pyproj import CRS
    from shapely.geometry import box
    grid = RasterGrid(60, 80, Affine(2.0, 0, 300000.0, 0, -2.0, 5000120.0), CRS.from_epsg(32619))
    with rasterio.open(tmp_path / "cost.tif", "w", driver="GTiff", height=60, width=80, count=1, dtype="float32",
                       crs="EPSG:32619", transform=grid.transform, nodata=float("nan")) as ds:
        ds.write(cost[None])
    zone = box(300060.0, 5000040.0, 300070.0, 5000060.0)
    import geopandas as gpd
    gpd.GeoDataFrame(geometry=[zone], crs="EPSG:32619").to_file(tmp_path / "zone.gpkg")
    pts = [grid.xy(30, 5), grid.xy(5, 60), grid.xy(55, 75)]
    pts = [(float(x), float(y)) for x, y in pts]
    on_array = route_on_array(cost, grid, pts, exclude=[zone], margin_m=6, connectivity=16)
    summary = route_on_raster(tmp_path / "cost.tif", start=pts[0], via=[pts[1]], goal=pts[2], crs="EPSG:32619",
                              exclude=[tmp_path / "zone.gpkg"], margin_m=6, connectivity=16)
    assert len(on_array.legs) == 2
    for a, b in zip(on_array.legs, summary.route.legs):
        assert np.array_equal(a.rows, b.rows) and np.array_equal(a.cols, b.cols)
        assert a.length_m == b.length_m and a.cost == b.cost
    write_route(tmp_path / "r.geojson", on_array, grid)
    doc = json.loads((tmp_path / "r.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == 3


def test_route_on_array_names_parameters():
    from affine import Affine
    from pyproj import CRS
    grid = RasterGrid(10, 10, Affine(1.0, 0, 0, 0, -1.0, 10), CRS.from_epsg(32633))
    with pytest.raises(InputError) as exc:
        route_on_array(np.ones((10, 10)), grid, [(0.5, 9.5), (9.5, 0.5)], connectivity=4)
    assert exc.value.param == "connectivity" and "`connectivity`" in str(exc.value)
    with pytest.raises(InputError) as exc:
        route_on_array(np.ones((9, 10)), grid, [(0.5, 9.5), (9.5, 0.5)])
    assert exc.value.param == "cost"
    with pytest.raises(GeonavError, match="outside the cost raster"):
        route_on_array(np.ones((10, 10)), grid, [(0.5, 9.5), (50.0, 0.5)])


def test_load_profile_names_the_parameter(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_profile(tmp_path / "missing.toml")
    assert exc.value.param == "profile"


# --- classify_array on any image type (issue 11): the checks and normalisation classify_image applies ---

def _crop_file(path, dtype, scale=1):
    """A real 80x90 crop of the Massachusetts tile (as uint8, or x16 as uint16) as a GeoTIFF; its pixels."""
    from conftest import MA_IMAGE
    from geonav import Window
    with open_raster(MA_IMAGE) as src:
        px, _ = src.read(Window(300, 250, 80, 90))
        grid = src.grid.window_grid(Window(300, 250, 80, 90))
    px = px.astype(dtype) * scale
    with rasterio.open(path, "w", driver="GTiff", height=80, width=90, count=3, dtype=dtype, crs=grid.crs.to_wkt(),
                       transform=grid.transform) as dst:
        dst.write(px)
    with open_raster(path) as src:  # pixels and validity as the file pipeline sees them
        return path, *src.read(src.grid.full_window(), boundless=False)


def test_classify_array_refuses_a_value_range_and_rescales_like_classify_image(tmp_path):
    from geonav.core.radiometry import ValueRangeError
    b = make_bundle(3)  # an 8-bit model (0..255 training range)
    _, px8, valid8 = _crop_file(tmp_path / "u8.tif", "uint8")
    path16, px16, valid16 = _crop_file(tmp_path / "u16.tif", "uint16", 16)
    with pytest.raises(ValueRangeError, match=r"^pixels: band 1 holds values .* far wider than the 0\.\.255 .*`rescale`") as exc:
        classify_array(b, px16, valid16, device="cpu")
    assert exc.value.param == "rescale"
    ref = classify_array(b, px8, valid8, device="cpu")
    got = classify_array(b, px16, valid16, device="cpu", rescale=0.0625)  # the x16 undone: the uint8 result
    assert np.isfinite(ref.values).mean() > 0.4
    np.testing.assert_allclose(got.values, ref.values, atol=2e-5, equal_nan=True)
    engine = BlockEngine(b, mode="dense", device="cpu")
    classify_image(b, path16, tmp_path / "p.tif", engine=engine, rescale="auto", quicklook=False)
    with rasterio.open(tmp_path / "p.tif") as ds:
        written = ds.read()
    assert classify_array(b, px16, valid16, engine=engine, rescale="auto").values.tobytes() == written.tobytes()


def test_classify_array_of_a_per_image_model_is_the_bytes_classify_image_writes(tmp_path):
    b = make_bundle(5)
    b.normalisation, b.mean, b.std = "per-image", np.zeros(3), np.ones(3)
    path, px, valid = _crop_file(tmp_path / "u16.tif", "uint16", 16)  # any range: standardised by its own stats
    engine = BlockEngine(b, mode="fast", device="cpu")
    classify_image(b, path, tmp_path / "p.tif", mode="fast", engine=engine, quicklook=False)
    with rasterio.open(tmp_path / "p.tif") as ds:
        written = ds.read()
    got = classify_array(b, px, valid, mode="fast", engine=engine)
    assert got.values.tobytes() == written.tobytes() and np.isfinite(written).any()
    x = px.astype(np.float64)  # oracle: numpy's statistics of all valid pixels
    np.testing.assert_allclose(engine.mean, [x[i][valid].mean() for i in range(3)], rtol=1e-6)
    np.testing.assert_allclose(1 / engine.inv_std, [x[i][valid].std() for i in range(3)], rtol=1e-5)


def test_classify_array_refuses_pixels_at_another_gsd_when_told_theirs():
    b = make_bundle(3)
    b.gsd_m = 1.0
    px = smooth_image(40, 40, seed=2)
    with pytest.raises(InputError, match=r"GSD of 0\.5 m but the model was trained at 1 m.*gsd_m=1") as exc:
        classify_array(b, px, gsd_m=0.5, device="cpu")
    assert exc.value.param == "gsd_m"
    assert classify_array(b, px, gsd_m=1.01, device="cpu").shape == (4, 40, 40)  # within 2 %
