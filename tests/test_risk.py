"""Routes that know what they risk: the risk-averse cost, hazard limits, the lazy floor with both, the
risk report and its risk points (issue 24)."""
from __future__ import annotations

import itertools
import json
import xml.dom.minidom

import numpy as np
import pytest
import rasterio
import shapely
from affine import Affine
from pyproj import CRS, Geod, Transformer

from geonav.config import CostProfile, MissionProfile
from geonav.core.calibration import Calibration
from geonav.core.cost import Pricing, Probabilities, cost_from_probabilities, cost_from_probability, cost_sd
from geonav.core.lazy import cost_floor, probability_range
from geonav.core.risk import HAZARD_THRESHOLDS, route_risk
from geonav.errors import ConfigError, InputError
from geonav.grid import RasterGrid
from geonav.io.geotiff import write_geotiff

W2 = np.array([30.0, -25.0], np.float32)


def _old_cost(probs, weights, c_unknown, c_min):
    """The cost as it was before issue 24 (copied from the commit before): today's bytes."""
    acc = np.full(probs.shape[1:], np.float32(c_unknown), dtype=np.float32)
    for k in range(probs.shape[0]):
        acc += probs[k].astype(np.float32, copy=False) * np.asarray(weights, np.float32)[k]
    return np.maximum(acc, np.float32(c_min), out=acc, where=~np.isnan(acc))


def _random_probs(rng, K, shape=(40, 50), exclusive=True):
    p = rng.dirichlet(np.ones(K), size=shape).transpose(2, 0, 1).astype(np.float32) if exclusive else \
        rng.uniform(0, 1, (K,) + shape).astype(np.float32)
    p[:, 0, :3] = np.nan
    return p


# --- the cost ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["A", "B"])
def test_risk_zero_and_no_hazard_is_todays_cost_byte_for_byte(method):
    rng = np.random.default_rng(1)
    for K in (2, 3, 5):
        p = _random_probs(rng, K, exclusive=method == "B")
        w = rng.uniform(-40, 40, K).astype(np.float32)
        names = tuple(f"c{k}" for k in range(K))
        prof = CostProfile(dict(zip(names, w.tolist())), c_unknown=25.0, c_min=0.5, risk=0.0, hazards={})
        want = _old_cost(p, w, 25.0, 0.5)
        got = cost_from_probabilities(Probabilities(p, names, method=method), prof)
        assert got.tobytes() == want.tobytes()
        assert Pricing.of(prof, names).cost(p).tobytes() == want.tobytes()     # no method needed at λ = 0


def _sd_oracle(p, w, method):
    """σ of the cost by enumerating the pixel's outcomes: its class (B) or which classes are present (A)."""
    if method == "B":
        mean = np.average(w, weights=p)
        return np.sqrt(np.average((w - mean) ** 2, weights=p))
    outcomes = np.array(list(itertools.product((0, 1), repeat=w.size)), float)      # (2^K, K) presence
    prob = np.prod(np.where(outcomes == 1, p, 1 - p), axis=1)
    cost = outcomes @ w
    mean = prob @ cost
    return np.sqrt(prob @ (cost - mean) ** 2)


@pytest.mark.parametrize("method", ["A", "B"])
def test_sd_equals_the_enumerated_distribution(method):
    rng = np.random.default_rng(2)
    for K in (1, 2, 3, 4):
        p = _random_probs(rng, K, shape=(6, 7), exclusive=method == "B")[:, 1:]
        w = rng.uniform(-40, 40, K)
        got = cost_sd(p, w, method=method)
        want = np.array([[_sd_oracle(p[:, i, j].astype(float), w, method) for j in range(p.shape[2])]
                         for i in range(p.shape[1])])
        assert got == pytest.approx(want, abs=2e-3, rel=1e-4)


def test_risk_cost_is_expectation_plus_lambda_sd_floored_and_hazards_inf():
    p = np.array([[[1.0, 0.0, 0.5, 0.3, 0.35, np.nan]], [[0.0, 1.0, 0.5, 0.7, 0.65, np.nan]]], np.float32)
    prof = CostProfile({"building": 30.0, "other": -25.0}, c_unknown=30.0, c_min=1.0, risk=2.0,
                       hazards={"building": 0.35})
    got = cost_from_probabilities(Probabilities(p, ("building", "other"), method="B"), prof)[0]
    e = 30 + p[0, 0] * 30 - p[1, 0] * 25
    sd = np.array([_sd_oracle(p[:, 0, j].astype(float), np.array([30.0, -25.0]), "B") for j in range(5)])
    want = np.maximum(e[:5] + 2 * sd, 1.0)
    want[[0, 2, 4]] = np.inf          # building p >= 0.35: 1.0, 0.5 and exactly 0.35
    assert got[:5] == pytest.approx(want, rel=1e-6)
    assert np.isnan(got[5])
    # a profile's risk is overridden by `risk`; λ > 0 needs the method
    assert cost_from_probabilities(Probabilities(p, ("building", "other"), method="B"), prof, risk=0.0)[0, 3] \
        == pytest.approx(30 + 0.3 * 30 - 0.7 * 25)
    with pytest.raises(InputError, match="method"):
        cost_from_probabilities(p, prof, class_names=("building", "other"))


@pytest.mark.parametrize("bad", [0, 0.0, -0.1, 1.5, float("nan"), True, "0.3"])
def test_hazard_limit_outside_zero_one_is_refused(bad):
    with pytest.raises(ConfigError, match=r"\(0, 1\]"):
        CostProfile({"building": 30.0, "other": -25.0}, hazards={"building": bad})
    CostProfile({"building": 30.0, "other": -25.0}, hazards={"building": 1.0})   # 1 is allowed


@pytest.mark.parametrize("bad", [-0.5, float("inf"), float("nan")])
def test_negative_or_nonfinite_risk_is_refused(bad):
    with pytest.raises(ConfigError, match="risk"):
        CostProfile({"building": 30.0, "other": -25.0}, risk=bad)
    with pytest.raises(ConfigError, match="risk"):
        MissionProfile.from_dict({"cost": {"weights": {"a": 1.0}, "risk": bad}})


def test_unknown_hazard_class_and_keys_are_refused():
    prof = CostProfile({"building": 30.0, "other": -25.0}, hazards={"water": 0.3})
    with pytest.raises(ConfigError, match=r"\[cost.hazards\] names class\(es\) \['water'\]"):
        Pricing.of(prof, ("building", "other"))
    with pytest.raises(ConfigError, match="unknown key"):
        MissionProfile.from_dict({"cost": {"weights": {"a": 1.0}, "hazard": {"a": 0.5}}})
    p = MissionProfile.from_dict({"cost": {"weights": {"a": 1.0, "b": 2.0}, "risk": 1, "hazards": {"a": 0.25}}})
    assert (p.cost.risk, p.cost.hazards) == (1.0, {"a": 0.25})


# --- the lazy floor -------------------------------------------------------------------------------------
def _calibrated_costs(table, exclusive, w, c_u, c_min, risk, method, limits, raw):
    grid = np.linspace(-1.7159, 1.7159, table.shape[1])
    cal = Calibration(grid=grid, table=table, prior=np.full(table.shape[0], 1 / table.shape[0]), exclusive=exclusive)
    probs = cal.apply(raw, axis=0)
    return cost_from_probability(probs, w.astype(np.float32), c_u, c_min, risk=risk, method=method,
                                 hazard_limits=limits)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("method", ["A", "B"])
def test_floor_with_risk_and_hazards_against_a_brute_force_over_the_calibration_tables(seed, method):
    """The floor bounds every pixel the calibration can give, and for independent classes (A) and two
    exclusive ones (B, K = 2), where the tables' extremes reach the polytope's vertices, it is tight."""
    rng = np.random.default_rng(100 + seed)
    K = 2 if (method == "B" and seed % 2 == 0) else int(rng.integers(2, 5))
    exclusive = method == "B"
    w = rng.uniform(-40, 40, K)
    c_u = float(rng.uniform(20, 50))
    table = np.sort(rng.uniform(0, 1, (K, 9)), axis=1)
    risk = float(rng.choice([0.5, 1.0, 2.0]))
    limits = np.full(K, np.inf)
    limits[int(np.argmax(w))] = float(rng.uniform(0.3, 0.8))      # the dearest class is a hazard
    lo, hi = probability_range(table, K, exclusive=exclusive)
    f = cost_floor(w, c_u, 0.5, exclusive=exclusive, p_lo=lo, p_hi=hi, risk=risk, method=method,
                   hazard_limits=limits)
    f0 = cost_floor(w, c_u, 0.5, exclusive=exclusive, p_lo=lo, p_hi=hi)
    # brute force: every combination of the tables' grid points (and beyond their ends), plus random outputs
    pts = np.linspace(-2.0, 2.0, 41 if K <= 3 else 13)
    combos = np.array(list(itertools.product(pts, repeat=K)), np.float32).T[:, :, None]      # (K, n, 1)
    rand = rng.uniform(-2.5, 2.5, (K, 64, 64)).astype(np.float32)
    costs = np.concatenate([_calibrated_costs(table, exclusive, w, c_u, 0.5, risk, method, limits, c).ravel()
                            for c in (combos, rand)])
    finite = costs[np.isfinite(costs)]
    assert finite.size > 0
    assert float(finite.min()) >= f                       # admissible: no pixel below the floor
    assert f >= f0                                        # never weaker than the floor without risk
    if method == "A" or K == 2:
        # tight: the brute force reaches the vertex (the grid holds the tables' ends); 0.2 covers the
        # float32 sqrt margin and the hazard limit falling between grid points
        assert float(finite.min()) - f < 0.2 + 0.05 * risk * float(np.ptp(w))
        assert f > f0 + 1e-3 or risk == 0


def test_floor_with_risk_rises_above_the_expected_cost_floor():
    lo, hi = [0.01, 0.02], [0.98, 0.99]
    f0 = cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True, p_lo=lo, p_hi=hi)
    f1 = cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True, p_lo=lo, p_hi=hi, risk=1.0, method="B")
    # the vertex p = (0.01, 0.99): E = 5.55, σ = 55 * sqrt(0.01 * 0.99) = 5.47
    assert f0 == pytest.approx(5.55, abs=1e-3)
    assert 10.8 < f1 <= 5.55 + 55 * np.sqrt(0.0099)


# --- hazards route exactly like exclusion zones -----------------------------------------------------------
def _grid(h, w, res=1.0):
    return RasterGrid(h, w, Affine(res, 0, 500000.0, 0, -res, 5000000.0 + h * res), CRS.from_epsg(32619))


def _blobs(rng, h, w):
    """Building probabilities with structure: smooth blobs between 0 and 1."""
    from scipy.ndimage import gaussian_filter
    g = gaussian_filter(rng.normal(0, 1, (h, w)), 3)
    z = (g - g.mean()) / g.std() - 1.2                   # mostly open ground, some buildings
    return (1 / (1 + np.exp(-3 * z))).astype(np.float32)


@pytest.mark.parametrize("connectivity", [8, 16])
def test_hazard_limit_routes_exactly_like_an_exclusion_of_the_same_pixels(connectivity):
    from geonav.pipeline.route import route_on_array
    rng = np.random.default_rng(5)
    H, W = 60, 80
    grid = _grid(H, W)
    # open ground, a wall of near-sure buildings with a doubtful pass (p 0.5) on the way and a clear gap far off
    b = (0.05 + 0.05 * rng.uniform(size=(H, W))).astype(np.float32)
    b[:, 38:42] = 0.95
    b[25:36, 38:42] = 0.5
    b[54:58, 38:42] = 0.05
    probs = np.stack([b, 1 - b])
    names = ("building", "other")
    base = Pricing(names, W2, 30.0, 1.0, risk=0.5, method="B")
    hazard = Pricing(names, W2, 30.0, 1.0, risk=0.5, method="B", hazard_limits=[0.4, np.inf])
    c_base, c_hz = base.cost(probs), hazard.cost(probs)
    rr, cc = np.nonzero(b >= np.float32(0.4))
    assert np.isposinf(c_hz[rr, cc]).all() and np.isfinite(c_hz[b < np.float32(0.4)]).all()
    # the same pixels as exclusion polygons: each pixel's square shrunk a little (a touch would block neighbours)
    x, y = grid.xy(rr, cc)
    polys = shapely.box(np.asarray(x) - 0.3, np.asarray(y) - 0.3, np.asarray(x) + 0.3, np.asarray(y) + 0.3)
    wp = [grid.xy(30, 3), grid.xy(30, 76)]
    free = route_on_array(c_base, grid, wp, connectivity=connectivity)
    assert (b[free.rows, free.cols] == np.float32(0.5)).any()        # without the limit: through the doubtful pass
    a = route_on_array(c_hz, grid, wp, connectivity=connectivity)
    z = route_on_array(c_base, grid, wp, exclude=list(polys), connectivity=connectivity)
    assert np.array_equal(a.rows, z.rows) and np.array_equal(a.cols, z.cols)
    assert a.total("cost") == z.total("cost") and a.total("length_m") == z.total("length_m")
    assert (b[a.rows, a.cols] < 0.4).all() and a.rows.max() >= 54         # round by the clear gap


# --- the risk report ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ma_risk(tmp_path_factory):
    """Probabilities and a risk-averse, hazard-limited cost raster on a crop of the Massachusetts grid
    (synthetic blob probabilities: the report does not need a CNN), written as classify would."""
    from conftest import MA_IMAGE
    from geonav.io.costfile import CostWriter
    from geonav.io.rasters import open_raster
    d = tmp_path_factory.mktemp("risk")
    with open_raster(MA_IMAGE) as src:
        from geonav.grid import Window
        grid = src.grid.window_grid(Window(200, 300, 150, 200))
    b = _blobs(np.random.default_rng(9), *grid.shape)
    probs = np.stack([b, 1 - b])
    probs[:, :3, :] = np.nan
    write_geotiff(d / "probs.tif", probs, grid, band_names=["building", "other"], nodata=float("nan"),
                  tags={"lrnav_mode": "dense", "lrnav_method": "B", "lrnav_classes": "building,other"})
    prof = CostProfile({"building": 30.0, "other": -25.0}, 30.0, 1.0, risk=1.0, hazards={"building": 0.8})
    with CostWriter(d / "cost.tif", grid, prof, ("building", "other"), prof.weights_for(("building", "other")),
                    method="B", probs_path=d / "probs.tif") as cw:
        from geonav.grid import Window
        cw.write(probs, Window(0, 0, *grid.shape))
    cw.write_extras(quicklook=False)
    to_ll = Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True)
    return dict(dir=d, grid=grid, probs=probs, b=b, prof=prof, ll=lambda r, c: to_ll.transform(*grid.xy(r, c)))


def test_cost_raster_records_risk_hazards_and_probs_and_is_inf_at_hazards(ma_risk):
    d = ma_risk["dir"]
    with rasterio.open(d / "cost.tif") as ds:
        tags, cost = ds.tags(), ds.read(1)
    assert (tags["lrnav_risk"], tags["lrnav_method"], tags["lrnav_hazards"], tags["lrnav_probs"]) == \
        ("1", "B", "building=0.8", "probs.tif")
    b = ma_risk["b"]
    assert np.array_equal(np.isposinf(cost[3:]), b[3:] >= np.float32(0.8))
    assert np.isnan(cost[:3]).all()
    qml = (d / "cost.qml").read_text()
    xml.dom.minidom.parseString(qml.split("\n", 1)[1])
    assert 'label="impassable: building p &gt;= 0.8"' in qml and 'color="#d7191c"' in qml


@pytest.mark.parametrize("connectivity", [8, 16])
def test_expected_metres_equal_a_brute_force_sum_along_the_written_geojson(ma_risk, tmp_path, connectivity):
    from geonav.pipeline.route import route_on_raster
    ll, d = ma_risk["ll"], ma_risk["dir"]
    out = tmp_path / "route.geojson"
    s = route_on_raster(d / "cost.tif", start=ll(10, 5), via=[ll(140, 60)], goal=ll(20, 195), out=out,
                        connectivity=connectivity, risk_points=4)
    assert s.risk is not None and s.probs_path.endswith("probs.tif")
    fc = json.loads(out.read_text())
    grid, probs = ma_risk["grid"], ma_risk["probs"]
    to_grid = Transformer.from_crs("EPSG:4326", grid.crs, always_xy=True)
    geod = Geod(ellps="GRS80")
    with rasterio.open(d / "probs.tif") as ds:
        P = ds.read()                           # an independent read of the probabilities
    assert np.array_equal(P[:, 3:], probs[:, 3:])
    totals = {"expected_m_building": 0.0, "expected_m_other": 0.0, "hazard_m_p25": 0.0}
    for ft in fc["features"]:
        xy = np.asarray(ft["geometry"]["coordinates"])
        gx, gy = to_grid.transform(xy[:, 0], xy[:, 1])
        rows, cols = grid.rowcol(np.asarray(gx), np.asarray(gy))
        seg = np.array([geod.inv(*xy[i], *xy[i + 1])[2] for i in range(len(xy) - 1)])
        step_p = []
        for i in range(len(rows) - 1):
            (r0, c0), (r1, c1) = (rows[i], cols[i]), (rows[i + 1], cols[i + 1])
            cells = [(r0, c0), (r1, c1)]
            if abs(r1 - r0) + abs(c1 - c0) == 3:       # a knight move crosses two more cells
                if abs(r1 - r0) == 1:
                    cells += [(r0, c0 + (c1 - c0) // 2), (r1, c0 + (c1 - c0) // 2)]
                else:
                    cells += [(r0 + (r1 - r0) // 2, c0), (r0 + (r1 - r0) // 2, c1)]
            step_p.append(np.mean([P[:, r, c] for r, c in cells], axis=0))
        step_p = np.array(step_p)
        props = ft["properties"]
        exp_b, exp_o = float(seg @ step_p[:, 0]), float(seg @ step_p[:, 1])
        assert props["expected_m_building"] == pytest.approx(exp_b, abs=0.011)
        assert props["expected_m_other"] == pytest.approx(exp_o, abs=0.011)
        assert props["expected_m_building"] + props["expected_m_other"] == pytest.approx(props["length_m"], abs=0.05)
        for t in HAZARD_THRESHOLDS:
            assert props[f"hazard_m_p{int(t * 100):02d}"] == pytest.approx(float(seg[step_p[:, 0] >= t].sum()), abs=0.011)
        assert props["hazard_p_max"] < 0.8                     # never at or above the limit
        assert props["hazard_classes"] == "building"
        if props["leg"] != 0:
            for k in totals:
                totals[k] += props[k]
    whole = fc["features"][-1]["properties"]
    for k, v in totals.items():
        assert whole[k] == pytest.approx(v, abs=0.03)


def test_risk_points_are_the_riskiest_spots_at_least_20_m_apart_with_a_qgis_style(ma_risk, tmp_path):
    from geonav.core.risk import path_steps
    from geonav.pipeline.route import route_on_raster
    ll, d, grid, b = ma_risk["ll"], ma_risk["dir"], ma_risk["grid"], ma_risk["b"]
    out = tmp_path / "r.geojson"
    s = route_on_raster(d / "cost.tif", start=ll(10, 5), goal=ll(140, 195), out=out, risk_points=6)
    pts_file = tmp_path / "r_risk.geojson"
    assert s.risk_points_path == str(pts_file)
    fc = json.loads(pts_file.read_text())
    xml.dom.minidom.parseString((tmp_path / "r_risk.qml").read_text().split("\n", 1)[1])
    feats = fc["features"]
    assert 1 <= len(feats) <= 6
    probs = [f["properties"]["hazard_p"] for f in feats]
    assert probs == sorted(probs, reverse=True)
    geod = Geod(ellps="GRS80")
    to_grid = Transformer.from_crs("EPSG:4326", grid.crs, always_xy=True)
    spots = []
    for f in feats:
        lon, lat = f["geometry"]["coordinates"]
        r, c = grid.rowcol(*to_grid.transform(lon, lat))
        assert f["properties"]["hazard_p"] == pytest.approx(float(b[r, c]), abs=1e-4)
        assert f["properties"]["class"] == "building"
        spots.append((lon, lat))
    for (a, p), (c, q) in itertools.combinations(spots, 2):
        assert geod.inv(a, p, c, q)[2] >= 20.0 - 0.01
    rr, cc, _ = path_steps(s.route.rows, s.route.cols)
    assert probs[0] == pytest.approx(float(b[rr, cc].max()), abs=1e-4)      # the first is the route's maximum
    if len(feats) == 6:  # every route cell riskier than the last point is within 20 m of a point
        x, y = grid.xy(rr, cc)
        lon, lat = Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True).transform(x, y)
        for i in np.flatnonzero(b[rr, cc] > probs[-1] + 1e-4):
            assert min(geod.inv(lon[i], lat[i], a, p)[2] for a, p in spots) < 20.0 + 0.01


def test_route_risk_api_on_arrays_matches_the_raster_route(ma_risk):
    from geonav.pipeline.route import route_on_array, route_on_raster
    d, grid = ma_risk["dir"], ma_risk["grid"]
    with rasterio.open(d / "cost.tif") as ds:
        cost = ds.read(1)
    wp = [grid.xy(10, 5), grid.xy(140, 195)]
    route = route_on_array(cost, grid, wp)
    rep = route_risk(route, Probabilities(ma_risk["probs"], ("building", "other")), grid, profile=ma_risk["prof"])
    s = route_on_raster(d / "cost.tif", start=wp[0], goal=wp[1], crs=grid.crs)
    assert rep.route == s.risk.route and rep.legs == s.risk.legs


def test_lambda_zero_routes_byte_for_byte_and_reprice_equals_costmap(ma_risk, tmp_path):
    """``route COST --risk λ`` equals ``costmap --risk λ`` then ``route``; ``risk = 0`` in a profile
    changes no cost byte (tags included) and no route."""
    from geonav.pipeline.costmap import recompute_cost
    from geonav.pipeline.route import route_on_raster
    ll, d = ma_risk["ll"], ma_risk["dir"]
    plain = CostProfile({"building": 30.0, "other": -25.0}, 30.0, 1.0)
    zero = CostProfile({"building": 30.0, "other": -25.0}, 30.0, 1.0, risk=0.0, hazards={})
    recompute_cost(d / "probs.tif", tmp_path / "c_plain.tif", plain, quicklook=False)
    recompute_cost(d / "probs.tif", tmp_path / "c_zero.tif", zero, quicklook=False)
    with rasterio.open(tmp_path / "c_plain.tif") as a, rasterio.open(tmp_path / "c_zero.tif") as z:
        assert a.read().tobytes() == z.read().tobytes() and a.tags() == z.tags()
        assert "lrnav_risk" not in a.tags() and "lrnav_hazards" not in a.tags()
        assert a.read(1)[3:].tobytes() == _old_cost(ma_risk["probs"], W2, 30.0, 1.0)[3:].tobytes()
    kw = dict(start=ll(10, 5), goal=ll(140, 195))
    r_plain = route_on_raster(tmp_path / "c_plain.tif", **kw).route
    r_zero = route_on_raster(tmp_path / "c_zero.tif", **kw).route
    assert np.array_equal(r_plain.rows, r_zero.rows) and r_plain.total("cost") == r_zero.total("cost")
    recompute_cost(d / "probs.tif", tmp_path / "c_two.tif", plain, quicklook=False, risk=2.0)
    direct = route_on_raster(tmp_path / "c_two.tif", **kw)
    repriced = route_on_raster(tmp_path / "c_plain.tif", risk=2.0, **kw)
    assert np.array_equal(direct.route.rows, repriced.route.rows)
    assert direct.route.total("cost") == repriced.route.total("cost")
    assert not np.array_equal(direct.route.rows, r_plain.rows)          # λ = 2 chose another way


# --- through the CLI ------------------------------------------------------------------------------------
def test_cli_route_prints_the_risk_table_and_writes_risk_points(ma_risk, tmp_path, run_cli):
    ll, d = ma_risk["ll"], ma_risk["dir"]
    s, g = ll(10, 5), ll(140, 195)
    out = tmp_path / "r.geojson"
    code, stdout, err = run_cli("route", d / "cost.tif", "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}",
                                "-o", out, "--risk-points", 3, "--gpkg", tmp_path / "r.gpkg")
    assert code == 0, err
    import geopandas as gpd
    gdf = gpd.read_file(tmp_path / "r.gpkg")
    fc = json.loads(out.read_text())
    assert list(gdf["expected_m_building"]) == [f["properties"]["expected_m_building"] for f in fc["features"]]
    assert list(gdf["hazard_p_max"]) == [f["properties"]["hazard_p_max"] for f in fc["features"]]
    assert "risk: expected metres on each class; hazard probability = that of building" in stdout
    assert "building_m" in stdout and "m_p>=0.25" in stdout and "risk point 1: building p =" in stdout
    assert (tmp_path / "r_risk.geojson").exists() and (tmp_path / "r_risk.qml").exists()


def _write_plain_cost(path, grid):
    write_geotiff(path, np.full((1,) + grid.shape, 5.0, np.float32), grid, band_names=["cost_per_m"])


@pytest.mark.parametrize("args, message", [
    (["--risk", "1"], "--risk needs the probabilities behind"),
    (["--risk-points", "2"], "--risk-points needs the probabilities behind"),
    (["--risk", "-1"], "--risk = -1.0; use a number >= 0"),
])
def test_cli_route_risk_without_probabilities_is_one_line_exit_1_nothing_written(ma_risk, tmp_path, run_cli,
                                                                                 args, message):
    ll, grid = ma_risk["ll"], ma_risk["grid"]
    _write_plain_cost(tmp_path / "plain.tif", grid)
    s, g = ll(10, 5), ll(140, 195)
    out = tmp_path / "r.geojson"
    code, stdout, err = run_cli("route", tmp_path / "plain.tif", "--start", f"{s[0]},{s[1]}", "--goal",
                                f"{g[0]},{g[1]}", "-o", out, *args)
    assert code == 1 and message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "r_risk.geojson").exists()


def test_cli_route_without_probabilities_still_routes_and_says_why_no_report(ma_risk, tmp_path, run_cli):
    ll, grid = ma_risk["ll"], ma_risk["grid"]
    _write_plain_cost(tmp_path / "plain.tif", grid)
    s, g = ll(10, 5), ll(140, 195)
    code, stdout, err = run_cli("route", tmp_path / "plain.tif", "--start", f"{s[0]},{s[1]}", "--goal",
                                f"{g[0]},{g[1]}", "-o", tmp_path / "r.geojson")
    assert code == 0, err
    assert "no risk report: plain.tif does not name the probability GeoTIFF" in stdout
    props = json.loads((tmp_path / "r.geojson").read_text())["features"][0]["properties"]
    assert "expected_m_building" not in props
    # --probs gives them to a cost raster that does not record them ... but these do not price to it
    code, _, err = run_cli("route", tmp_path / "plain.tif", "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}",
                           "--probs", ma_risk["dir"] / "probs.tif", "-o", tmp_path / "r2.geojson")
    assert code == 0, err


def test_cli_probs_that_do_not_price_to_the_cost_raster_are_refused(ma_risk, tmp_path, run_cli):
    ll, d, grid = ma_risk["ll"], ma_risk["dir"], ma_risk["grid"]
    other = ma_risk["probs"][::-1].copy()          # building and other swapped: not these costs' probabilities
    write_geotiff(tmp_path / "wrong.tif", other, grid, band_names=["building", "other"], nodata=float("nan"),
                  tags={"lrnav_mode": "dense", "lrnav_method": "B"})
    s, g = ll(10, 5), ll(140, 195)
    out = tmp_path / "r.geojson"
    code, _, err = run_cli("route", d / "cost.tif", "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}",
                           "--probs", tmp_path / "wrong.tif", "-o", out)
    assert code == 1 and "prices to other costs than" in err and "--probs" in err and not out.exists()


@pytest.mark.parametrize("toml, message", [
    ("risk = -1\n[cost.weights]\nbuilding = 30\nother = -25\n", "risk = -1.0; use a number >= 0"),
    ("[cost.weights]\nbuilding = 30\nother = -25\n[cost.hazards]\nbuilding = 1.5\n", "use a probability in (0, 1]"),
    ("[cost.weights]\nbuilding = 30\nother = -25\n[cost.hazards]\nbuilding = 0\n", "use a probability in (0, 1]"),
    ("[cost.weights]\nbuilding = 30\nother = -25\n[cost.hazards]\nwater = 0.3\n", "names class(es) ['water']"),
])
def test_cli_costmap_bad_risk_or_hazards_one_line_exit_1_nothing_written(ma_risk, tmp_path, run_cli, toml, message):
    (tmp_path / "p.toml").write_text("[cost]\n" + toml)
    out = tmp_path / "c.tif"
    code, _, err = run_cli("costmap", ma_risk["dir"] / "probs.tif", "--profile", tmp_path / "p.toml", "-o", out)
    assert code == 1 and message in err and err.count("\n") == 1 and "p.toml" in err
    assert not out.exists() and not (tmp_path / "c.qml").exists()


def test_cli_costmap_risk_option_and_its_refusals(ma_risk, tmp_path, run_cli):
    d = ma_risk["dir"]
    code, stdout, err = run_cli("costmap", d / "probs.tif", "--risk", "1.5", "-o", tmp_path / "c.tif",
                                "--profile", _demo_profile(tmp_path))
    assert code == 0, err
    assert "risk-averse: expected cost + 1.5 standard deviations of the cost" in stdout
    with rasterio.open(tmp_path / "c.tif") as ds:
        assert ds.tags()["lrnav_risk"] == "1.5"
    code, _, err = run_cli("costmap", d / "probs.tif", "--risk", "-2", "-o", tmp_path / "c2.tif",
                           "--profile", _demo_profile(tmp_path))
    assert code == 1 and "--risk = -2.0" in err and not (tmp_path / "c2.tif").exists()
    # a probability file that does not say whether its classes are exclusive
    write_geotiff(tmp_path / "untagged.tif", ma_risk["probs"], ma_risk["grid"], band_names=["building", "other"],
                  nodata=float("nan"))
    code, _, err = run_cli("costmap", tmp_path / "untagged.tif", "--risk", "1", "-o", tmp_path / "c3.tif",
                           "--profile", _demo_profile(tmp_path))
    assert code == 1 and "lrnav_method" in err and not (tmp_path / "c3.tif").exists()


def _demo_profile(tmp_path):
    p = tmp_path / "demo.toml"
    p.write_text("[cost]\nc_unknown = 30\nc_min = 1\n[cost.weights]\nbuilding = 30\nother = -25\n")
    return p


def test_cli_margin_far_beyond_the_raster_warns_once_naming_the_value(ma_risk, tmp_path, run_cli, caplog):
    import geopandas as gpd
    ll, d, grid = ma_risk["ll"], ma_risk["dir"], ma_risk["grid"]
    x, y = grid.xy(75, 100)
    gpd.GeoDataFrame({"id": [1]}, geometry=[shapely.Point(x, y).buffer(8)], crs=grid.crs).to_file(tmp_path / "pond.gpkg")
    s, g = ll(10, 5), ll(140, 195)
    base = ["route", d / "cost.tif", "--start", f"{s[0]},{s[1]}", "--goal", f"{g[0]},{g[1]}", "--exclude",
            tmp_path / "pond.gpkg"]
    from geonav_cli.main import _OptionFormatter
    shown = lambda: [_OptionFormatter("%(message)s").format(r) for r in caplog.records if "exceeds" in r.getMessage()]  # noqa: E731
    with caplog.at_level("WARNING", logger="geonav"):
        code, _, err = run_cli(*base, "-o", tmp_path / "a.geojson", "--margin-m", "100000")
    assert code == 0, err
    assert len(shown()) == 1 and shown()[0].startswith("--margin-m 100000 m exceeds the raster's extent (250 m)")
    caplog.clear()
    with caplog.at_level("WARNING", logger="geonav"):
        code, _, err = run_cli(*base, "-o", tmp_path / "b.geojson", "--margin-m", "5")
    assert code == 0 and shown() == []


def test_cli_classify_risk_and_hazards_write_inf_where_the_limit_is_reached(model, small_image, tmp_path, run_cli):
    img = small_image(80, 90)
    prof = tmp_path / "p.toml"
    prof.write_text("[cost]\nc_unknown = 30\nc_min = 1\n[cost.weights]\nbuilding = 30\nroad = -30\ngrass = -20\n"
                    "debris = 20\n[cost.hazards]\nbuilding = 0.6\n")
    code, stdout, err = run_cli("classify", model, img, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
                                "--profile", prof, "--risk", "0.5")
    assert code == 0, err
    assert "risk-averse: expected cost + 0.5 standard deviations of the cost" in stdout
    assert "impassable as hazards (building p >= 0.6)" in stdout
    with rasterio.open(tmp_path / "p.tif") as p, rasterio.open(tmp_path / "c.tif") as c:
        probs, cost, tags = p.read(), c.read(1), c.tags()
    assert (tags["lrnav_risk"], tags["lrnav_hazards"], tags["lrnav_probs"]) == ("0.5", "building=0.6", "p.tif")
    hazard = probs[0] >= np.float32(0.6)
    assert hazard.any() and np.array_equal(np.isposinf(cost), hazard)
    want = cost_from_probability(probs, np.array([30, -30, -20, 20], np.float32), 30.0, 1.0, risk=0.5, method="B",
                                 hazard_limits=[0.6, np.inf, np.inf, np.inf])
    assert cost.tobytes() == want.tobytes()           # costmap's arithmetic, byte for byte


@pytest.mark.parametrize("extra, message", [
    (["--risk", "-1"], "--risk = -1.0"),
    (["--profile", "HAZ"], "names class(es) ['water']"),
])
def test_cli_classify_bad_risk_or_unknown_hazard_writes_nothing(model, small_image, tmp_path, run_cli, extra, message):
    img = small_image(80, 90)
    haz = tmp_path / "haz.toml"
    haz.write_text("[cost]\n[cost.weights]\nbuilding = 30\nroad = -30\ngrass = -20\ndebris = 20\n"
                   "[cost.hazards]\nwater = 0.3\n")
    args = [str(haz) if a == "HAZ" else a for a in extra]
    code, _, err = run_cli("classify", model, img, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif", *args)
    assert code == 1 and message in err and err.count("\n") == 1
    assert not (tmp_path / "p.tif").exists() and not (tmp_path / "c.tif").exists()
