"""Zones on the cost grid: exact pixel rules, soft margin, and routes that respect them."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from affine import Affine

from geonav.core.route import CostPatch, plan_route
from geonav.core.zones import apply_zones, covered_pixels, rasterize_zones, touched_pixels
from geonav.grid import RasterGrid

GRID5 = RasterGrid(5, 5, Affine(1, 0, 0, 0, -1, 5), "EPSG:32633")  # pixel (r, c) spans x c..c+1, y 4-r..5-r


def test_exclusion_blocks_every_touching_pixel():
    # the square covering exactly pixels rows 1-2, cols 1-2: its outline touches the ring around them
    sq = shapely.box(1, 2, 3, 4)
    expected = np.array([[1, 1, 1, 1, 0],
                         [1, 1, 1, 1, 0],
                         [1, 1, 1, 1, 0],
                         [1, 1, 1, 1, 0],
                         [0, 0, 0, 0, 0]], bool)
    assert np.array_equal(touched_pixels(sq, GRID5), expected)
    # a tiny polygon inside one pixel blocks that pixel only
    tiny = shapely.box(3.4, 0.4, 3.6, 0.6)
    out = touched_pixels(tiny, GRID5)
    assert out.sum() == 1 and out[4, 3]


def test_safety_allows_only_wholly_covered_pixels():
    sq = shapely.box(1, 2, 3, 4)
    expected = np.zeros((5, 5), bool)
    expected[1:3, 1:3] = True
    assert np.array_equal(covered_pixels(sq, GRID5), expected)
    z = rasterize_zones(GRID5, safety=[shapely.box(0.5, 0.5, 4.5, 4.5)])
    assert np.array_equal(~z.outside_safety, np.pad(np.ones((3, 3), bool), 1))


@pytest.mark.parametrize("which", ["touched", "covered"])
def test_tiled_classification_equals_per_pixel_shapely(which):
    grid = RasterGrid(90, 130, Affine(0.5, 0, 100, 0, -0.5, 200), "EPSG:32633")
    poly = shapely.Polygon([(103, 195), (160, 190), (150, 160), (120, 170), (104, 156)]).buffer(2.3)
    poly = poly.difference(shapely.Point(130, 180).buffer(5))
    fn = touched_pixels if which == "touched" else covered_pixels
    got = fn(poly, grid)
    rr, cc = np.indices(grid.shape)
    x0, y0 = 100 + 0.5 * cc, 200 - 0.5 * rr
    boxes = shapely.box(x0, y0 - 0.5, x0 + 0.5, y0)
    ref = shapely.intersects(poly, boxes) if which == "touched" else shapely.covers(poly, boxes)
    assert np.array_equal(got, ref)
    assert got.sum() > 1000


def test_soft_margin_raises_cost_near_exclusions_only():
    """Through the path routing takes (route_on_raster / route_on_array build every window's costs with
    pipeline.route._patch): exact values, and a zone just outside a window still raises its cost."""
    from geonav.core.blocks import read_array_window
    from geonav.grid import Window
    from geonav.pipeline.route import _patch
    # 2 m pixels on the central meridian of a transverse Mercator with scale 1 there, so that projected
    # metres are ground metres (margins are ground metres, and EPSG:32633 at x = 0 is 500 km off its meridian)
    tm = "+proj=tmerc +lat_0=0 +lon_0=15 +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
    grid = RasterGrid(40, 40, Affine(2, 0, 0, 0, -2, 80), tm)
    zone = shapely.box(38.5, 38.5, 41.5, 41.5)          # blocks pixels rows 19-20, cols 19-20
    cost = np.full((1, 40, 40), 3.0, np.float32)
    valid = np.ones((40, 40), bool)
    read = lambda w: read_array_window(cost, valid, w)  # noqa: E731
    excl = np.array([zone], dtype=object)
    whole = _patch(read, grid, "cost", grid.full_window(), excl, None, 10.0)
    assert np.isinf(whole.cost[whole.excluded]).all() and whole.excluded[19:21, 19:21].all()
    # (20, 21) is 2 m from the zone's pixel (20, 20), (20, 22) 4 m: cost x (1 + (1 - d / margin))
    assert whole.cost[20, 21] == pytest.approx(3.0 * (1 + (1 - 2 / 10)))
    assert whole.cost[20, 22] == pytest.approx(3.0 * (1 + (1 - 4 / 10)))
    assert np.all(whole.cost[:, :10] == 3.0)              # far away: unchanged
    assert np.all(whole.raw == 3.0)                       # legs are measured on the raster's own cost
    beside = Window(15, 21, 10, 10)                       # the zone lies just outside this window
    part = _patch(read, grid, "cost", beside, excl, None, 10.0)
    assert not part.excluded.any()
    assert np.array_equal(part.cost, whole.cost[beside.slices])
    plain = _patch(read, grid, "cost", beside, excl, None, 0.0)
    assert np.all(plain.cost == 3.0)


def _loader(cost, grid, excl=None, safe=None, reads=None):
    def load(win):
        if reads is not None:
            reads.append(win)
        wg = grid.window_grid(win)
        z = rasterize_zones(wg, exclude=excl, safety=safe)
        raw = cost[win.slices]
        return CostPatch(apply_zones(raw, z, grid=wg), ~np.isfinite(raw), z.excluded, z.outside_safety, raw)
    return load


def test_route_respects_zones_and_visits_waypoints_in_order():
    rng = np.random.default_rng(5)
    grid = RasterGrid(80, 80, Affine(1, 0, 0, 0, -1, 80), "EPSG:32633")
    cost = rng.uniform(1, 10, (80, 80)).astype(np.float32)
    lake = shapely.Point(40, 40).buffer(15)          # right across the straight line
    safe = shapely.box(2, 2, 78, 78)
    pts = [(70, 10), (10, 40), (70, 70)]              # row, col
    route = plan_route(grid, pts, _loader(cost, grid, [lake], [safe]))
    rows, cols = route.rows, route.cols
    x0, y0 = cols.astype(float), 80.0 - rows
    boxes = shapely.box(x0, y0 - 1, x0 + 1, y0)
    assert not shapely.intersects(lake, boxes).any()           # no route pixel touches the lake
    assert shapely.covers(safe, boxes).all()                   # all inside the safety zone
    assert [tuple(p) for p in np.column_stack([rows, cols])[[0, len(route.legs[0].rows) - 1, -1]]] == pts
    assert len(route.legs) == 2 and route.legs[0].rows[-1] == 10 and route.legs[1].rows[0] == 10
    free = plan_route(grid, pts, _loader(cost, grid))
    assert free.total("cost") < route.total("cost")


def test_windowed_plan_equals_whole_and_reads_less():
    rng = np.random.default_rng(2)
    b = rng.uniform(1, 40, (40, 40))
    cost = np.kron(b, np.ones((10, 10))).astype(np.float32)   # 400 x 400
    grid = RasterGrid(400, 400, Affine(1, 0, 0, 0, -1, 400), "EPSG:32633")
    pts = [(150, 160), (200, 230)]
    whole = plan_route(grid, pts, _loader(cost, grid))
    reads = []
    win = plan_route(grid, pts, _loader(cost, grid, reads=reads), max_full_px=1000, c_floor=1.0, margin_px=8)
    assert win.total("cost") == pytest.approx(whole.total("cost"), rel=1e-9)
    assert max(w.height * w.width for w in reads) < 400 * 400
    sizes = [w.height * w.width for w in reads]
    assert len(reads) > 1 and sizes == sorted(sizes)  # the window grew on demand


def test_a_growing_window_continues_the_legs_search(monkeypatch):
    """One search per leg: when its window grows, the search goes on in the larger window (``resume``),
    and the route is the whole raster's optimum, on a geographic grid (per-row step lengths)."""
    import geonav.core.route as route_mod

    rng = np.random.default_rng(4)
    b = rng.uniform(2, 40, (40, 40))
    cost = np.kron(b, np.ones((10, 10))).astype(np.float32)   # 400 x 400
    cost[5, :] = 1.0                                          # a cheap road far outside the first window
    cost[5:260, 100] = cost[5:260, 300] = 1.0
    grid = RasterGrid(400, 400, Affine(1e-5, 0, 10.0, 0, -1e-5, 60.0), "EPSG:4326")
    pts = [(250, 100), (250, 300), (240, 120)]
    calls = []
    real = route_mod.search

    def counting(*a, **kw):
        res = real(*a, **kw)
        calls.append(res.resumed)
        return res

    monkeypatch.setattr(route_mod, "search", counting)
    whole = plan_route(grid, pts, _loader(cost, grid))
    calls.clear()
    win = plan_route(grid, pts, _loader(cost, grid), max_full_px=1000, c_floor=1.0, margin_px=8)
    assert win.total("cost") == pytest.approx(whole.total("cost"), rel=1e-9)
    assert [lg.windows_grown for lg in win.legs][0] >= 2
    assert calls.count(False) == len(pts) - 1          # one fresh search per leg
    assert calls.count(True) == sum(lg.windows_grown for lg in win.legs)
