"""The lazy cost (geonav.core.lazy): the floor against an LP oracle, and lazy routes against full routes."""
from __future__ import annotations

import numpy as np
import pytest
from affine import Affine
from pyproj import CRS
from scipy.optimize import linprog

from geonav.core.calibration import Calibration
from geonav.core.cost import cost_from_probability
from geonav.core.lazy import LazyCost, LazyStats, cost_floor, path_cells, probability_range, route_lazily
from geonav.core.route import CostPatch, plan_route
from geonav.errors import InputError, NoRouteError
from geonav.grid import RasterGrid


def test_floor_demo_profile_is_five_not_c_min():
    # the figure: Method B, c_unknown 30, other -25 -> 5 (c_min is 1)
    assert cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True) == pytest.approx(5.0, abs=1e-3)
    assert cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True) <= 5.0
    # Method A: c_unknown + sum of negative weights, floored at c_min
    assert cost_floor([30.0, -30.0, -20.0, 20.0], 30.0, 1.0, exclusive=False) == 1.0
    assert cost_floor([30.0, -10.0, -5.0], 30.0, 1.0, exclusive=False) == pytest.approx(15.0, abs=1e-3)


@pytest.mark.parametrize("seed", range(6))
def test_floor_equals_the_linear_programme_and_bounds_every_pixel(seed):
    rng = np.random.default_rng(seed)
    K = int(rng.integers(2, 6))
    w = rng.uniform(-40, 40, K)
    c_u = float(rng.uniform(10, 50))
    table = np.sort(rng.uniform(0, 1, (K, 9)), axis=1)
    grid = np.linspace(-1.7159, 1.7159, 9)
    for exclusive in (True, False):
        lo, hi = probability_range(table, K, exclusive=exclusive)
        f = cost_floor(w, c_u, 0.5, exclusive=exclusive, p_lo=lo, p_hi=hi)
        # oracle: the LP min w.p s.t. lo <= p <= hi (and sum p = 1 when exclusive)
        eq = dict(A_eq=np.ones((1, K)), b_eq=[1.0]) if exclusive else {}
        lp = linprog(w, bounds=list(zip(lo, hi)), **eq)
        assert lp.success
        assert f == pytest.approx(max(0.5, c_u + lp.fun), abs=2e-3)
        # every calibrated pixel costs at least the floor (float32, the cost raster's own arithmetic)
        cal = Calibration(grid=grid, table=table, prior=np.full(K, 1 / K), exclusive=exclusive)
        raw = rng.uniform(-2.5, 2.5, (K, 64, 64)).astype(np.float32)
        raw[:, 0, :K] = np.where(np.eye(K), 2.5, -2.5)  # corners of the range
        cost = cost_from_probability(cal.apply(raw, axis=0), w.astype(np.float32), c_u, 0.5)
        assert float(cost.min()) >= f


def _grid(h, w):
    return RasterGrid(h, w, Affine(1.0, 0, 0, 0, -1.0, float(h)), CRS.from_epsg(32633))


def _true_cost(h, w, seed):
    rng = np.random.default_rng(seed)
    b = rng.uniform(6, 50, (h // 8 + 1, w // 8 + 1))
    c = np.kron(b, np.ones((8, 8)))[:h, :w].astype(np.float32)
    c += rng.uniform(0, 1, (h, w)).astype(np.float32)  # no exact ties
    c[rng.uniform(size=(h, w)) < 0.02] = np.inf
    return c


def _lazy_for(true, block_px, floor=6.0):
    calls = []

    def classify(windows):
        calls.append(len(windows))
        return [true[w.slices] for w in windows]

    return LazyCost(true.shape, block_px=block_px, floor=floor, classify=classify), calls


def _full_patch(c):
    def load(win):
        sub = c[win.slices]
        z = np.zeros(sub.shape, bool)
        return CostPatch(sub, ~np.isfinite(sub), z, z)
    return load


@pytest.mark.parametrize("seed,connectivity", [(0, 8), (1, 8), (2, 16), (3, 16)])
def test_lazy_route_equals_the_fully_classified_route(seed, connectivity):
    true = _true_cost(160, 200, seed)
    rng = np.random.default_rng(100 + seed)
    wp = []
    while len(wp) < 3:
        r, c = int(rng.integers(0, 160)), int(rng.integers(0, 200))
        if np.isfinite(true[r, c]):
            wp.append((r, c))
    grid = _grid(*true.shape)
    ref = plan_route(grid, wp, _full_patch(true), connectivity=connectivity)
    lazy, calls = _lazy_for(true, 16)
    got = route_lazily(grid, wp, lazy, connectivity=connectivity)
    assert got.total("cost") == pytest.approx(ref.total("cost"), rel=1e-9)
    assert np.array_equal(got.rows, ref.rows) and np.array_equal(got.cols, ref.cols)
    assert lazy.coverage() < 1.0 and lazy.violations == 0
    # every cell the route's edges use is classified
    rr, cc = path_cells(got.rows, got.cols)
    assert lazy.known[rr // 16, cc // 16].all()


def test_a_windowed_lazy_route_is_exact_too():
    true = _true_cost(240, 240, 7)
    true[np.isinf(true)] = 30.0
    grid = _grid(240, 240)
    wp = [(100, 100), (140, 130)]
    ref = plan_route(grid, wp, _full_patch(true), max_full_px=1000, c_floor=float(true.min()))
    lazy, _ = _lazy_for(true, 16)
    got = route_lazily(grid, wp, lazy, max_full_px=1000)
    assert got.total("cost") == pytest.approx(ref.total("cost"), rel=1e-9)
    assert np.array_equal(got.rows, ref.rows)
    assert lazy.coverage() < 0.5


def test_a_wall_found_lazily_gives_no_route():
    true = np.full((64, 64), 10.0, np.float32)
    true[:, 40] = np.inf
    lazy, _ = _lazy_for(true, 16)
    with pytest.raises(NoRouteError):
        route_lazily(_grid(64, 64), [(5, 5), (60, 60)], lazy)


def test_a_floor_above_a_real_cost_is_detected():
    true = np.full((32, 32), 2.0, np.float32)
    lazy, _ = _lazy_for(true, 16, floor=3.0)
    route_lazily(_grid(32, 32), [(1, 1), (30, 30)], lazy, repair=False)
    assert lazy.violations > 0
    lazy, _ = _lazy_for(true, 16, floor=3.0)
    with pytest.raises(InputError, match="less than the assumed floor"):  # the repaired search stops at once
        route_lazily(_grid(32, 32), [(1, 1), (30, 30)], lazy)
    assert lazy.violations > 0


@pytest.mark.parametrize("seed,connectivity,eps,max_full_px", [(10, 8, 1.0, 16_000_000), (11, 16, 1.0, 16_000_000),
                                                               (12, 8, 2.0, 16_000_000), (13, 8, 1.0, 4000),
                                                               (14, 16, 1.5, 4000)])
def test_repaired_rounds_equal_restarted_rounds_and_the_full_route(seed, connectivity, eps, max_full_px):
    """Continuing each leg's search from round to round (weighted rounds first with ``eps``, windows
    that grow with ``max_full_px``) gives the route of searching afresh every round, and of the full grid."""
    true = _true_cost(200, 220, seed)
    grid = _grid(*true.shape)
    rng = np.random.default_rng(seed)
    wp = []
    while len(wp) < 3:
        r, c = int(rng.integers(0, 200)), int(rng.integers(0, 220))
        if np.isfinite(true[r, c]):
            wp.append((r, c))
    ref = plan_route(grid, wp, _full_patch(true), connectivity=connectivity, max_full_px=max_full_px,
                     c_floor=6.0)
    old, _ = _lazy_for(true, 16)
    restarted = route_lazily(grid, wp, old, connectivity=connectivity, max_full_px=max_full_px, repair=False)
    lazy, _ = _lazy_for(true, 16)
    stats = LazyStats()
    got = route_lazily(grid, wp, lazy, connectivity=connectivity, max_full_px=max_full_px, eps=eps, stats=stats)
    for r in (restarted, got):
        assert r.total("cost") == pytest.approx(ref.total("cost"), rel=1e-9)
        assert np.array_equal(r.rows, ref.rows) and np.array_equal(r.cols, ref.cols)
        for a, b in zip(r.legs, ref.legs):
            assert (a.length_m, a.time_s, a.energy_kj) == pytest.approx((b.length_m, b.time_s, b.energy_kj), rel=1e-9)
    # both classified every block the route crosses (which other blocks an intermediate round's route
    # crossed depends on how each search breaks exact ties between equally cheap paths)
    for lz in (lazy, old):
        rr, cc = path_cells(got.rows, got.cols)
        assert lz.known[rr // 16, cc // 16].all()
    assert stats.rounds == len(stats.per_round) >= 2
    wp_blocks = len({(r // 16, c // 16) for r, c in wp})
    assert lazy.known.sum() == wp_blocks + sum(r["new_blocks"] for r in stats.per_round)
    assert all(r["search_s"] >= 0 and r["classify_s"] >= 0 for r in stats.per_round)
    assert stats.per_round[-1]["new_blocks"] == 0


def test_path_cells_adds_the_knight_move_middles():
    rr, cc = path_cells(np.array([0, 1]), np.array([0, 2]))
    assert set(zip(rr.tolist(), cc.tolist())) == {(0, 0), (1, 2), (0, 1), (1, 1)}


def test_the_ordinary_router_uses_the_floor_a_classified_cost_raster_records(make_geotiff):
    import rasterio
    from geonav.pipeline.route import _cost_floor

    p = make_geotiff(np.full((8, 8), 7.0, np.float32), name="cost.tif")
    with rasterio.open(p, "r+") as ds:
        ds.update_tags(lrnav_weights="building=30,other=-25", lrnav_c_unknown="30", lrnav_c_min="1")
    with rasterio.open(p) as ds:
        assert _cost_floor(ds, 1.0) == pytest.approx(5.0, abs=1e-3) and _cost_floor(ds, 1.0) <= 5.0
    with rasterio.open(p, "r+") as ds:
        ds.update_tags(1, STATISTICS_MINIMUM="3.5")
    with rasterio.open(p) as ds:
        assert _cost_floor(ds, 1.0) == 3.5
    plain = make_geotiff(np.full((8, 8), 7.0, np.float32), name="plain.tif")
    with rasterio.open(plain) as ds:
        assert _cost_floor(ds, 1.0) == 1.0


def test_step_lengths_that_differ_in_the_seventh_digit_do_not_multiply_the_search():
    """A state-plane raster's rows differ in ground length by ~1e-7 (the scale factor): searched with those
    lengths, the exact ties of uniform ground break and the search re-expanded each pixel many times (a
    lazy first round on the Massachusetts tile: 57.8 M expansions for 1.06 M pixels). The router searches
    with one length when the rows differ by less than 1 cm per km."""
    grid = RasterGrid(600, 700, Affine(1.0, 0, 230000.0, 0, -1.0, 905000.0), CRS.from_epsg(26986))
    dx, _ = grid.step_lengths_m()
    assert 0 < np.ptp(dx) / dx.min() < 1e-5  # the case: rows really differ, by less than the tolerance
    floor = np.full((600, 700), 7.5, np.float32)
    route = plan_route(grid, [(550, 40), (60, 650)], _full_patch(floor))
    assert route.legs[0].expanded < 0.5 * floor.size
    # the lengths the route reports are still the geodesic ones
    assert route.total("length_m") == pytest.approx(float(grid.segment_lengths_m(route.rows, route.cols).sum()),
                                                    rel=1e-12)
