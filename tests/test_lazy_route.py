"""``route --model``: exact against classify-everything-then-route on real imagery; cache shared; resume; refusals."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from pyproj import Transformer
from rasterio.windows import Window as RioWindow

from classify_helpers import make_bundle, write_x16_copy
from conftest import MA_IMAGE, SAMPLES
from geonav.core.calibration import Calibration
from geonav.errors import ConfigError, ExtentError, ModelFileError

PROFILE = SAMPLES / "demo" / "mission.toml"
H, W = 384, 512  # a crop of the Massachusetts tile: 3 x 4 processing blocks of 128 px


def _bundle(seed: int = 3, **kw):
    b = make_bundle(seed, **{"classes": ("building", "other"), **kw})
    g = np.linspace(-1.7159, 1.7159, 9)
    b.calibration = Calibration(grid=g, table=np.stack([np.linspace(0.02, 0.97, 9), np.linspace(0.04, 0.95, 9)]),
                                prior=np.full(2, 0.5), exclusive=True)
    return b


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The crop, a model, the fully classified cost raster (classify --cost, cache on) and helpers."""
    from geonav.pipeline.classify import BlockEngine, classify_image
    from geonav.io.profiles import load_profile

    d = tmp_path_factory.mktemp("lazy")
    img = d / "crop.tif"
    with rasterio.open(MA_IMAGE) as ds:
        prof = ds.profile
        data = ds.read(window=RioWindow(300, 200, W, H))
        prof.update(width=W, height=H, transform=ds.window_transform(RioWindow(300, 200, W, H)))
    with rasterio.open(img, "w", **prof) as dst:
        dst.write(data)
    bundle = _bundle()
    engine = BlockEngine(bundle, mode="dense")
    cache = d / "cache_classify"
    res = classify_image(bundle, img, d / "probs.tif", cost_path=d / "cost.tif", cost_profile=load_profile(PROFILE).cost,
                         engine=engine, cache_dir=cache, block_px=128, quicklook=False)
    with rasterio.open(img) as ds:
        to_ll = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True)
        xy = lambda r, c: ds.xy(r, c)  # noqa: E731
        crs = ds.crs
    return dict(dir=d, img=img, bundle=bundle, engine=engine, cost=d / "cost.tif", cache=cache, classify=res,
                ll=lambda r, c: to_ll.transform(*xy(r, c)), xy=xy, crs=crs)


def _without_hazards(tmp_path):
    """The demo profile without its ``[cost.hazards]`` (for comparisons that are not about hazards: the
    fast mode's and a per-image model's probabilities put the test's goal on a building p >= 0.8)."""
    text = re.sub(r"\[cost\.hazards\]\n(?:[^\[\n].*\n)*", "", PROFILE.read_text(encoding="utf-8"))
    assert "[cost.hazards]" not in text
    (tmp_path / "mission.toml").write_text(text, encoding="utf-8")
    return tmp_path / "mission.toml"


def _pair(scene, ref, lazy):
    R, L = ref.route, lazy.route
    assert L.total("cost") == pytest.approx(R.total("cost"), rel=1e-9)
    assert np.array_equal(L.rows, R.rows) and np.array_equal(L.cols, R.cols)
    for a, b in zip(R.legs, L.legs):
        assert (b.length_m, b.time_s, b.energy_kj) == pytest.approx((a.length_m, a.time_s, a.energy_kj), rel=1e-9)


def _zones(scene):
    x0, y0 = scene["xy"](200, 250)
    pond = shapely.Point(x0, y0).buffer(40)
    sx, sy = scene["xy"](H // 2, W // 2)
    safe = shapely.box(sx - 240, sy - 180, sx + 240, sy + 180)
    d = scene["dir"]
    gpd.GeoDataFrame({"id": [1]}, geometry=[pond], crs=scene["crs"]).to_file(d / "pond.gpkg")
    gpd.GeoDataFrame({"id": [1]}, geometry=[safe], crs=scene["crs"]).to_file(d / "safe.gpkg")
    return d / "pond.gpkg", d / "safe.gpkg"


@pytest.mark.parametrize("case", ["plain", "via", "zones"])
def test_lazy_route_equals_classify_then_route(scene, case):
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster

    ll = scene["ll"]
    kw = dict(profile=PROFILE)
    if case == "plain":
        kw.update(start=ll(30, 30), goal=ll(350, 480))
    elif case == "via":
        kw.update(start=ll(360, 20), via=[ll(40, 250)], goal=ll(300, 490), connectivity=16)
    else:
        pond, safe = _zones(scene)
        kw.update(start=ll(120, 120), goal=ll(260, 400), exclude=[pond], safety=[safe], margin_m=10.0)
    ref = route_on_raster(scene["cost"], **kw)
    # the first case computes its blocks; the others reuse the blocks classify cached (same keys)
    cache = None if case == "plain" else scene["cache"]
    lazy = route_from_image(scene["bundle"], scene["img"], engine=scene["engine"], cache_dir=cache, **kw)
    _pair(scene, ref, lazy)
    n_known = lazy.blocks_classified + lazy.blocks_from_cache
    assert n_known == round(lazy.classified_share * lazy.stats.blocks_total) < lazy.stats.blocks_total
    if cache is None:
        assert lazy.blocks_classified > 0 and lazy.blocks_from_cache == 0
    else:
        assert lazy.blocks_classified == 0 and lazy.blocks_from_cache > 0


def test_killed_route_resumes_from_the_cache_and_classify_reuses_its_blocks(scene, tmp_path):
    from geonav.pipeline.classify import BlockEngine, classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.io.profiles import load_profile

    ll = scene["ll"]
    kw = dict(profile=PROFILE, start=ll(20, 480), goal=ll(360, 40))
    cache = tmp_path / "cache"

    class Killed(Exception):
        pass

    class Dying(BlockEngine):  # dies as its fourth block is finished (blocks of a round run together)
        def compute_iter(self, blocks):
            for item in super().compute_iter(blocks):
                if self.blocks_computed > 3:
                    raise Killed()
                yield item

    dying = Dying(scene["bundle"], mode="dense")
    with pytest.raises(Killed):
        route_from_image(scene["bundle"], scene["img"], engine=dying, cache_dir=cache, out=tmp_path / "r.geojson", **kw)
    assert not (tmp_path / "r.geojson").exists()
    again = route_from_image(scene["bundle"], scene["img"], engine=scene["engine"], cache_dir=cache,
                             out=tmp_path / "r.geojson", **kw)
    assert again.blocks_from_cache == 3
    whole = route_from_image(scene["bundle"], scene["img"], engine=scene["engine"], **kw)
    assert np.array_equal(again.route.rows, whole.route.rows)
    assert again.route.total("cost") == whole.route.total("cost")
    # the other way round: classify (same block size) reuses what route --model computed
    n = again.blocks_classified + again.blocks_from_cache
    res = classify_image(scene["bundle"], scene["img"], tmp_path / "p.tif", engine=scene["engine"], cache_dir=cache,
                         block_px=128, quicklook=False)
    assert res.cached_blocks == n and res.computed_blocks == res.n_blocks - n
    with rasterio.open(tmp_path / "p.tif") as a, rasterio.open(scene["dir"] / "probs.tif") as b:
        assert np.array_equal(a.read(), b.read(), equal_nan=True)
    meta = json.loads((tmp_path / "r.geojson").read_text())["lrnav"]["lazy"]
    assert meta["blocks_from_cache"] == 3 and 0 < meta["classified_share"] <= 1


def test_fast_mode_equals_classify_fast_then_route(scene, tmp_path):
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster
    from geonav.io.profiles import load_profile

    plain = _without_hazards(tmp_path)
    classify_image(scene["bundle"], scene["img"], tmp_path / "p.tif", mode="fast", cost_path=tmp_path / "c.tif",
                   cost_profile=load_profile(plain).cost, quicklook=False)
    kw = dict(profile=plain, start=scene["ll"](40, 40), goal=scene["ll"](340, 470))
    ref = route_on_raster(tmp_path / "c.tif", **kw)
    lazy = route_from_image(scene["bundle"], scene["img"], mode="fast", block_px=16, **kw)
    _pair(scene, ref, lazy)


def test_a_vrt_of_image_tiles_gives_the_same_route(scene, tmp_path):
    from geonav.pipeline.lazy_route import route_from_image

    if shutil.which("gdalbuildvrt") is None:
        pytest.skip("gdalbuildvrt (GDAL command-line tools) is not installed")
    with rasterio.open(scene["img"]) as ds:
        prof = ds.profile
        tiles = []
        for i, (r, c) in enumerate([(0, 0), (0, 256), (192, 0), (192, 256)]):
            win = RioWindow(c, r, 256, 192)
            prof.update(width=256, height=192, transform=ds.window_transform(win))
            p = tmp_path / f"t{i}.tif"
            with rasterio.open(p, "w", **prof) as dst:
                dst.write(ds.read(window=win))
            tiles.append(str(p))
    vrt = tmp_path / "mosaic.vrt"
    subprocess.run(["gdalbuildvrt", "-q", str(vrt), *tiles], check=True)
    kw = dict(profile=PROFILE, start=scene["ll"](30, 30), goal=scene["ll"](350, 480))
    a = route_from_image(scene["bundle"], vrt, engine=scene["engine"], **kw)
    b = route_from_image(scene["bundle"], scene["img"], engine=scene["engine"], cache_dir=scene["cache"], **kw)
    assert np.array_equal(a.route.rows, b.route.rows) and a.route.total("cost") == b.route.total("cost")


def test_cli_route_from_imagery_writes_coverage_and_reports(scene, tmp_path, run_cli):
    from geonav.ml.bundle import save_model

    model = tmp_path / "m.lrnav"
    save_model(model, scene["bundle"])
    s, g = scene["ll"](30, 30), scene["ll"](350, 480)
    out, cov = tmp_path / "r.geojson", tmp_path / "cov.tif"
    code, stdout, err = run_cli("route", "--model", model, "--image", scene["img"], "--profile", PROFILE,
                                "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}", "--cache", scene["cache"],
                                "--precision", "fp32", "--coverage", cov, "-o", out)
    assert code == 0, err
    assert "classified" in stdout and "blocks of 128 px" in stdout
    with rasterio.open(cov) as ds:
        st = ds.read(1)
        assert st.shape == (3, 4) and set(np.unique(st)) <= {0, 2} and (st == 2).any()
    assert (tmp_path / "cov.png").exists()
    lazy = json.loads(out.read_text())["lrnav"]["lazy"]
    assert lazy["blocks_from_cache"] == int((st == 2).sum())
    assert lazy["classified_share"] == pytest.approx((st > 0).mean(), abs=1e-5)  # 128 px blocks divide the crop


@pytest.mark.parametrize("what", ["bands", "class", "outside", "both", "range", "rescale-no-model"])
def test_cli_refuses_bad_input_in_one_line(scene, tmp_path, run_cli, what):
    from geonav.ml.bundle import save_model

    b = scene["bundle"]
    args = ["--profile", PROFILE]
    img = scene["img"]
    s, g = scene["ll"](30, 30), scene["ll"](350, 480)
    if what == "bands":
        b = _bundle(channels=4)
    elif what == "class":
        b = _bundle(classes=("building", "water"))
    elif what == "outside":
        g = scene["ll"](-500, 480)
    elif what == "range":  # a x16 uint16 copy: refused before any block is classified, naming --rescale
        img = write_x16_copy(scene["img"], tmp_path / "crop16.tif")
    model = tmp_path / "m.lrnav"
    save_model(model, b)
    pts = ["--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}", "-o", tmp_path / "r.geojson"]
    extra = [scene["cost"]] if what == "both" else []
    if what == "rescale-no-model":
        code, stdout, err = run_cli("route", scene["cost"], "--rescale", "auto", *args, *pts)
        assert code == 1 and "--rescale" in err and "--model" in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "r.geojson").exists()
        return
    code, stdout, err = run_cli("route", *extra, "--model", model, "--image", img, *args, *pts)
    if what == "both":
        assert code == 1 and "not both" in err and len(err.strip().splitlines()) == 1  # usage errors exit 1
        return
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    expect = {"bands": ("4 channels", "3 band"), "class": ("water",), "outside": ("outside the image",),
              "range": ("crop16.tif", "--rescale")}[what]
    assert all(e in err for e in expect), err
    assert not (tmp_path / "r.geojson").exists()


def test_route_from_imagery_checks_and_normalises_the_image_like_classify(scene, tmp_path):
    """Issue 11 through ``route --model``: a x16 uint16 copy is refused (naming ``rescale``) and routed
    like the uint8 original with ``rescale``; a per-image model is routed on the image's own statistics,
    as ``classify`` then ``route`` does (before, the lazy route used the model's 0/1 and went wrong)."""
    import copy

    from geonav.core.radiometry import ValueRangeError
    from geonav.io.profiles import load_profile
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster

    ll = scene["ll"]
    kw = dict(profile=PROFILE, start=ll(30, 30), goal=ll(350, 480))
    img16 = write_x16_copy(scene["img"], tmp_path / "crop16.tif")
    with pytest.raises(ValueRangeError, match="rescale"):
        route_from_image(scene["bundle"], img16, **kw)
    ref = route_on_raster(scene["cost"], **kw)
    got = route_from_image(scene["bundle"], img16, rescale=1 / 16, **kw)
    assert got.route.total("cost") == pytest.approx(ref.route.total("cost"), rel=1e-4)

    b = copy.deepcopy(scene["bundle"])
    b.normalisation, b.mean, b.std = "per-image", np.zeros(3), np.ones(3)
    kw["profile"] = plain = _without_hazards(tmp_path)
    classify_image(b, scene["img"], tmp_path / "p.tif", cost_path=tmp_path / "c.tif",
                   cost_profile=load_profile(plain).cost, block_px=128, quicklook=False, device="cpu")
    _pair(scene, route_on_raster(tmp_path / "c.tif", **kw), route_from_image(b, scene["img"], block_px=128, **kw))


def test_recost_window_of_a_per_image_model_equals_classify_array(scene):
    """The cyclic loop's re-costing (simulate) normalises a per-image model's image like classify does."""
    import copy

    from geonav.core.radiometry import band_stats
    from geonav.grid import Window
    from geonav.io.rasters import open_raster
    from geonav.pipeline.classify import classify_array
    from geonav.pipeline.recost import recost_window

    b = copy.deepcopy(scene["bundle"])
    b.normalisation, b.mean, b.std = "per-image", np.zeros(3), np.ones(3)
    with open_raster(scene["img"]) as src:
        pixels, valid = src.read(src.grid.full_window())
        grid = src.grid
    want = classify_array(b, pixels, valid, device="cpu")
    win = Window(100, 150, 120, 200)
    got = recost_window(b, pixels, valid, grid, win, weights=np.array([30.0, -25.0]), c_unknown=30.0, c_min=1.0,
                        block_px=128, device="cpu", norm=band_stats(pixels, valid))
    ref = want.values if hasattr(want, "values") else np.asarray(want)
    np.testing.assert_array_equal(got.probs, ref[:, 100:220, 150:350])


@pytest.fixture(scope="module")
def weak(scene):
    """A less sure model (narrow calibration tables: a higher floor, costs near c_unknown) and its cost raster."""
    from geonav.io.profiles import load_profile
    from geonav.pipeline.classify import classify_image

    b = _bundle(seed=3)
    g = np.linspace(-1.7159, 1.7159, 9)
    b.calibration = Calibration(grid=g, table=np.stack([np.linspace(0.30, 0.72, 9), np.linspace(0.32, 0.66, 9)]),
                                prior=np.full(2, 0.5), exclusive=True)
    d = scene["dir"]
    classify_image(b, scene["img"], d / "weak_p.tif", cost_path=d / "weak_c.tif",
                   cost_profile=load_profile(PROFILE).cost, block_px=128, quicklook=False, device="cpu")
    return b, d / "weak_c.tif"


@pytest.mark.parametrize("case", ["diagonal", "weak", "diagonal-16"])
def test_repaired_rounds_are_exact_on_a_diagonal_and_with_a_weak_model(scene, weak, case):
    """Issue 27: the continued search gives the route of classify-everything-then-route, and of the
    previous method (a whole new search every round), on the crop's full diagonal and with a weak model."""
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster

    ll = scene["ll"]
    bundle, cost = (weak if case == "weak" else (scene["bundle"], scene["cost"]))
    kw = dict(profile=PROFILE, start=ll(16, 16), goal=ll(H - 17, W - 17), connectivity=16 if case.endswith("16") else 8)
    ref = route_on_raster(cost, **kw)
    got = route_from_image(bundle, scene["img"], block_px=128, device="cpu", **kw)
    _pair(scene, ref, got)
    old = route_from_image(bundle, scene["img"], block_px=128, device="cpu", repair=False, **kw)
    _pair(scene, ref, old)
    assert got.classified_share == old.classified_share < 1.0
    rep = got.report()
    assert rep["rounds"] == len(rep["per_round"]) >= 2 and rep["per_round"][-1]["blocks"] == 0
    assert sum(r["blocks"] for r in rep["per_round"]) <= rep["blocks_classified"]
    assert rep["classify_s_per_block"] > 0
    # both figures are rounded in the report (4 decimals per block, 0.1 s for the estimate)
    assert rep["classify_all_estimate_s"] == pytest.approx(rep["classify_s_per_block"] * rep["blocks_total"],
                                                           rel=0.01, abs=0.05 + 5e-5 * rep["blocks_total"])
    if case == "weak":
        assert got.floor > _floor_of(scene["bundle"])


def _floor_of(bundle):
    from geonav.io.profiles import load_profile
    from geonav.pipeline.lazy_route import model_cost_floor
    prof = load_profile(PROFILE)
    return model_cost_floor(bundle, prof.cost.weights_for(bundle.class_names), prof.cost.c_unknown, prof.cost.c_min)


def test_window_zones_cost_every_part_as_zoned_patch_costs_the_window(scene):
    """The repaired search re-zones only the blocks it gets: each part equals the whole window's zoning."""
    from geonav.grid import RasterGrid, Window
    from geonav.pipeline.lazy_route import window_zones
    from geonav.pipeline.route import _zones as zones_in_grid_crs
    from geonav.pipeline.route import zoned_patch

    pond, safe = _zones(scene)
    with rasterio.open(scene["cost"]) as ds:
        raw = ds.read(1)
        grid = RasterGrid(ds.height, ds.width, ds.transform, ds.crs)
    raw = np.where(np.isfinite(raw), raw, np.float32(np.inf)).astype(np.float32)
    excl = zones_in_grid_crs([pond], grid, "exclusion", None)
    saf = zones_in_grid_crs([safe], grid, "safety", None)
    win = Window(10, 20, 300, 400)
    want = zoned_patch(raw[win.slices], ~np.isfinite(raw[win.slices]), grid, win, excl, saf, 12.0)
    z = window_zones(grid, win, excl, saf, 12.0)
    np.testing.assert_array_equal(z.apply(raw[win.slices]), want.cost)
    assert np.isinf(want.cost).any() and (want.cost[np.isfinite(want.cost)] > raw[win.slices][np.isfinite(want.cost)]).any()
    for r0, c0, h, w in ((0, 0, 128, 128), (100, 250, 77, 150), (290, 390, 10, 10)):
        part = z.apply(raw[win.row_off + r0:win.row_off + r0 + h, win.col_off + c0:win.col_off + c0 + w],
                       rows=slice(r0, r0 + h), cols=slice(c0, c0 + w))
        np.testing.assert_array_equal(part, want.cost[r0:r0 + h, c0:c0 + w])
    p = z.patch(raw[win.slices])
    np.testing.assert_array_equal(p.excluded, want.excluded)
    np.testing.assert_array_equal(p.outside_safety, want.outside_safety)


def test_cli_prints_rounds_and_the_classify_everything_estimate(scene, tmp_path, run_cli):
    from geonav.ml.bundle import save_model

    model = tmp_path / "m.lrnav"
    save_model(model, scene["bundle"])
    s, g = scene["ll"](16, 16), scene["ll"](H - 17, W - 17)  # the dense edge (14 px) is nodata
    out, cov = tmp_path / "r.geojson", tmp_path / "cov.tif"
    code, stdout, err = run_cli("route", "--model", model, "--image", scene["img"], "--profile", PROFILE,
                                "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}", "--precision", "fp32",
                                "--coverage", cov, "-o", out)
    assert code == 0, err
    lazy = json.loads(out.read_text())["lrnav"]["lazy"]
    assert lazy["rounds"] == len(lazy["per_round"]) >= 2
    assert {"round", "leg", "blocks", "classify_s", "search_s", "expanded"} <= set(lazy["per_round"][0])
    assert "search rounds" in stdout and "classifying all 12 blocks at this run's rate" in stdout
    assert f"{lazy['rounds']} rounds" in stdout
    with rasterio.open(cov) as ds:
        st, rnd = ds.read(1), ds.read(2)
        assert ds.descriptions == ("classified", "round")
        per_round = json.loads(ds.tags()["lrnav_rounds"])
    assert len(per_round) == lazy["rounds"]
    assert (st > 0).sum() == lazy["blocks_classified"] and rnd.max() <= lazy["rounds"]
    # a block classified after round k was crossed by round k's route: each round's count is in the raster
    for r in per_round:
        assert (rnd[st > 0] == r["round"]).sum() == r["blocks"]


def test_lazy_route_with_risk_and_hazards_equals_classify_then_route(scene, tmp_path):
    """Issue 24: with a risk λ and a hazard limit on, the lazy route (its floor accounts for both) is still
    exactly classify --cost then route, and both carry the same risk report."""
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster

    with rasterio.open(scene["dir"] / "probs.tif") as ds:
        b = ds.read(1)
    limit = round(max(float(b[30, 30]), float(b[350, 480]), float(np.nanquantile(b, 0.85))) + 0.01, 3)
    prof = tmp_path / "risk.toml"
    prof.write_text("[cost]\nc_unknown = 30.0\nc_min = 1.0\nrisk = 1.5\n[cost.weights]\nbuilding = 30.0\n"
                    f"other = -25.0\n[cost.hazards]\nbuilding = {limit}\n")
    classify_image(scene["bundle"], scene["img"], tmp_path / "p.tif", cost_path=tmp_path / "c.tif", cost_profile=prof,
                   engine=scene["engine"], cache_dir=scene["cache"], block_px=128, quicklook=False)
    with rasterio.open(tmp_path / "c.tif") as ds:
        c = ds.read(1)
    assert np.isposinf(c).sum() == int((b >= np.float32(limit)).sum()) > 0
    kw = dict(profile=prof, start=scene["ll"](30, 30), via=[scene["ll"](200, 60)], goal=scene["ll"](350, 480),
              connectivity=16)
    ref = route_on_raster(tmp_path / "c.tif", **kw)
    lazy = route_from_image(scene["bundle"], scene["img"], engine=scene["engine"], **kw)
    _pair(scene, ref, lazy)
    assert lazy.floor > 5.0                # the risk term raised the floor above λ = 0's (5 at most)
    assert ref.risk is not None and lazy.risk is not None
    assert lazy.risk.legs == ref.risk.legs and lazy.risk.route == ref.risk.route
    assert ref.risk.route.hazard_p_max < limit


def test_cli_route_from_imagery_refuses_an_unknown_hazard_class(scene, tmp_path, run_cli):
    from geonav.ml.bundle import save_model

    model = tmp_path / "m.lrnav"
    save_model(model, scene["bundle"])
    prof = tmp_path / "p.toml"
    prof.write_text("[cost]\n[cost.weights]\nbuilding = 30\nother = -25\n[cost.hazards]\nwater = 0.3\n")
    s, g = scene["ll"](30, 30), scene["ll"](350, 480)
    out = tmp_path / "r.geojson"
    code, _, err = run_cli("route", "--model", model, "--image", scene["img"], "--profile", prof,
                           "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}", "--risk", "1", "-o", out)
    assert code == 1 and "[cost.hazards] names class(es) ['water']" in err and err.count("\n") == 1
    assert not out.exists()
