"""Block-by-block classification (geonav.pipeline.classify): exactness, georeferencing, nodata, outputs."""
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import rasterio

from classify_helpers import CLASSES, make_bundle, patch_probs, read_all, smooth_image, write_image
from geonav.config import CostProfile
from geonav.core.cost import UINT8_SCALE, cost_from_probability, quantize_probability
from geonav.pipeline.classify import BlockEngine, classify_image

PROFILE = CostProfile(weights={"building": 30, "road": -30, "grass": -20, "debris": 20})


@pytest.fixture(scope="module")
def bundle():
    return make_bundle(0)


@pytest.fixture(scope="module")
def engines(bundle):
    return {"dense": BlockEngine(bundle, mode="dense", device="cpu", tile_px=32),
            "fast": BlockEngine(bundle, mode="fast", device="cpu", tile_px=8)}


@pytest.fixture
def image(tmp_path):
    data = smooth_image(100, 120, seed=5)
    return write_image(tmp_path / "img.tif", data), data


def test_dense_equals_patch_network_at_sampled_pixels(tmp_path, bundle, engines, image):
    path, data = image
    classify_image(bundle, path, tmp_path / "p.tif", block_px=64, engine=engines["dense"])
    probs, prof, desc, transform, crs = read_all(tmp_path / "p.tif")
    assert desc == CLASSES and prof["dtype"] == "float32" and probs.shape == (4, 100, 120)
    rng = np.random.default_rng(0)
    rows = np.concatenate([rng.integers(14, 86, 40), [14, 85, 14, 85]])
    cols = np.concatenate([rng.integers(14, 106, 40), [14, 105, 105, 14]])
    want = patch_probs(bundle, data, rows, cols)
    np.testing.assert_allclose(probs[:, rows, cols].T, want, rtol=0, atol=1e-5)
    assert want.std() > 0.05
    # the 14-pixel border is nodata, everything inside is valid
    inner = np.zeros((100, 120), dtype=bool)
    inner[14:86, 14:106] = True
    assert np.isnan(probs[:, ~inner]).all() and np.isfinite(probs[:, inner]).all()
    with rasterio.open(path) as src:
        assert transform == src.transform and crs == src.crs


def test_fast_equals_dense_at_window_centres_and_is_georeferenced_there(tmp_path, bundle, engines, image):
    path, _ = image
    classify_image(bundle, path, tmp_path / "d.tif", block_px=64, engine=engines["dense"])
    classify_image(bundle, path, tmp_path / "f.tif", mode="fast", block_px=16, engine=engines["fast"])
    dense, *_ = read_all(tmp_path / "d.tif")
    with rasterio.open(tmp_path / "f.tif") as f, rasterio.open(tmp_path / "d.tif") as d:
        fast = f.read()
        assert f.res == (4 * d.res[0], 4 * d.res[1])
        i, j = np.meshgrid(np.arange(f.height), np.arange(f.width), indexing="ij")
        x, y = f.xy(i.ravel(), j.ravel())  # pixel centres
        r, c = rasterio.transform.rowcol(d.transform, np.array(x), np.array(y))
    r, c = np.asarray(r).reshape(i.shape), np.asarray(c).reshape(i.shape)
    assert (r == 4 * i + 14).all() and (c == 4 * j + 14).all()
    inside = (r < 100 - 14) & (c < 120 - 14)
    assert inside.sum() > 300 and not inside.all()
    np.testing.assert_allclose(fast[:, inside], dense[:, r[inside], c[inside]], rtol=0, atol=1e-5)
    assert np.isnan(fast[:, ~inside]).all()


@pytest.mark.parametrize("mode,blocks", [("dense", (32, 96, 4096)), ("fast", (8, 16, 4096))])
def test_block_size_does_not_change_a_byte(tmp_path, bundle, engines, image, mode, blocks):
    path, _ = image
    outs = []
    for b in blocks:  # one folder per run, same names: the cost file records its probabilities' file name
        d = tmp_path / f"b{b}"
        d.mkdir()
        res = classify_image(bundle, path, d / "p.tif", mode=mode, block_px=b, engine=engines[mode],
                             cost_path=d / "c.tif", cost_profile=PROFILE)
        outs.append(((d / "p.tif").read_bytes(), (d / "c.tif").read_bytes(), res.n_blocks))
    assert outs[0][2] > outs[1][2] > outs[2][2] == 1
    assert all(o[:2] == outs[0][:2] for o in outs)
    a, prof, desc, t, crs = read_all(tmp_path / f"b{blocks[0]}" / "p.tif")
    b, prof2, desc2, t2, crs2 = read_all(tmp_path / f"b{blocks[-1]}" / "p.tif")
    assert np.array_equal(a, b, equal_nan=True) and desc == desc2 == CLASSES and t == t2 and crs == crs2


def test_default_tiles_block_128_vs_512_vs_whole(tmp_path, bundle):
    data = smooth_image(150, 270, seed=9)
    path = write_image(tmp_path / "img.tif", data)
    engine = BlockEngine(bundle, mode="dense", device="cpu")
    assert engine.geometry.tile_px == 128
    files = []
    for b in (128, 512, 100000):
        classify_image(bundle, path, tmp_path / f"p{b}.tif", block_px=b, engine=engine)
        files.append((tmp_path / f"p{b}.tif").read_bytes())
    assert files[0] == files[1] == files[2]


def test_input_nodata_propagates_to_every_window_touching_it(tmp_path, bundle, engines):
    data = smooth_image(100, 120, seed=6)
    data[:, 50, 60] = 255          # one nodata pixel
    data[:, 90:, :30] = 255        # a nodata corner
    path = write_image(tmp_path / "nd.tif", data, nodata=255)
    classify_image(bundle, path, tmp_path / "p.tif", block_px=32, engine=engines["dense"],
                   cost_path=tmp_path / "c.tif", cost_profile=PROFILE)
    probs, *_ = read_all(tmp_path / "p.tif")
    cost, cprof, *_ = read_all(tmp_path / "c.tif")
    bad = np.zeros((100, 120), dtype=bool)
    bad[:14], bad[-14:], bad[:, :14], bad[:, -14:] = True, True, True, True
    bad[50 - 14:50 + 15, 60 - 14:60 + 15] = True
    bad[90 - 14:, :30 + 14] = True
    assert (np.isnan(probs).all(axis=0) == bad).all() and (np.isnan(probs).any(axis=0) == bad).all()
    assert (np.isnan(cost[0]) == bad).all() and np.isnan(cprof["nodata"])


def test_outputs_are_cogs_with_cost_style_and_quicklook(tmp_path, bundle, engines, image):
    path, _ = image
    res = classify_image(bundle, path, tmp_path / "p.tif", block_px=64, engine=engines["dense"],
                         cost_path=tmp_path / "cost.tif", cost_profile=PROFILE)
    for f in ("p.tif", "cost.tif"):
        with rasterio.open(tmp_path / f) as ds:
            st = ds.tags(ns="IMAGE_STRUCTURE")
            # float32: no predictor (measured: the float predictor cost 0.2 s of CPU per 100 MB for 8 % of size)
            assert st["LAYOUT"] == "COG" and st["COMPRESSION"] == "ZSTD" and st.get("PREDICTOR", "1") == "1"
            assert ds.profile["tiled"]
    probs, *_ = read_all(tmp_path / "p.tif")
    cost, _, cdesc, *_ = read_all(tmp_path / "cost.tif")
    assert cdesc == ("cost_per_m",)
    want = cost_from_probability(probs, np.array([30, -30, -20, 20]), 30.0, 1.0)
    assert np.array_equal(cost[0], want, equal_nan=True)
    root = ET.parse(res.qml_path).getroot()
    ramp = root.find("./pipe/rasterrenderer")
    assert ramp.get("type") == "singlebandpseudocolor"
    items = root.findall(".//colorrampshader/item")
    assert items[0].get("color") == "#000000" and items[-1].get("color") == "#ffffff"
    assert float(items[0].get("value")) == pytest.approx(np.nanmin(cost), rel=1e-5)
    assert float(items[-1].get("value")) == pytest.approx(np.nanmax(cost), rel=1e-5)
    assert res.qml_path == str(tmp_path / "cost.qml") and (tmp_path / "cost.png").read_bytes()[:4] == b"\x89PNG"


def test_uint8_probabilities_with_scale(tmp_path, bundle, engines, image):
    path, _ = image
    classify_image(bundle, path, tmp_path / "f.tif", block_px=64, engine=engines["dense"])
    classify_image(bundle, path, tmp_path / "q.tif", block_px=64, engine=engines["dense"], dtype="uint8")
    f, *_ = read_all(tmp_path / "f.tif")
    with rasterio.open(tmp_path / "q.tif") as ds:
        q = ds.read()
        assert ds.dtypes[0] == "uint8" and ds.nodata == 255 and ds.descriptions == CLASSES
        assert ds.scales == (pytest.approx(UINT8_SCALE),) * 4 and ds.offsets == (0.0,) * 4
    assert np.array_equal(q, quantize_probability(f))


def test_block_task_is_picklable_and_recomputes_its_block(tmp_path, bundle, engines, image):
    """What a Dask runner or the planner's on-demand classification does with one block."""
    import pickle

    from geonav.core.blocks import ModeGeometry
    from geonav.grid import RasterGrid
    from geonav.io.rasters import open_raster
    from geonav.pipeline.classify import plan_tasks

    path, _ = image
    classify_image(bundle, path, tmp_path / "p.tif", block_px=64, engine=engines["dense"])
    probs, *_ = read_all(tmp_path / "p.tif")
    with open_raster(path) as src:
        grid = src.grid
        out, tasks = plan_tasks(grid, engines["dense"].geometry, block_px=64, image_path=path, bands=(1, 2, 3))
        task = pickle.loads(pickle.dumps(tasks[3]))
        assert task == tasks[3] and isinstance(task.geometry, ModeGeometry) and isinstance(out, RasterGrid)
        block = engines["dense"].compute(task, *task.read(src.dataset))
    assert np.array_equal(block, probs[(slice(None),) + task.window.slices], equal_nan=True)
