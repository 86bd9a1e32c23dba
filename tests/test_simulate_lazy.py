"""``simulate`` re-costs through the lazy cost: each plan on a map classified on demand equals the plan on
the fully classified map, and classifies fewer blocks (issue 27)."""
from __future__ import annotations

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window as RioWindow

from conftest import MA_IMAGE
from cycle_helpers import write_ma_model

H, W = 320, 400


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from geonav.config import CostProfile, MissionProfile
    from geonav.grid import RasterGrid
    from geonav.ml.bundle import load_model
    from geonav.pipeline.simulate import SimulateConfig, _World

    d = tmp_path_factory.mktemp("simlazy")
    bundle = load_model(write_ma_model(d / "ma.lrnav"))
    with rasterio.open(MA_IMAGE) as ds:
        win = RioWindow(250, 150, W, H)
        pixels = ds.read(window=win)
        grid = RasterGrid(H, W, ds.window_transform(win), ds.crs)
    valid = ~(pixels == 255).all(axis=0)
    prof = MissionProfile(cost=CostProfile(weights={"building": 30.0, "other": -20.0}, c_unknown=30.0, c_min=1.0))
    weights = prof.cost.weights_for(bundle.class_names)
    rng = np.random.default_rng(0)
    true_cost = np.where(rng.random((H, W)) < 0.3, 60.0, 10.0).astype(np.float32)  # perceived ground costs this
    cfg = SimulateConfig(block_px=64, margin_m=40.0)
    return _World(bundle, grid, pixels, valid, np.zeros((H, W), np.int64), true_cost, np.zeros((H, W), bool), prof,
                  weights, cfg)


def _full(world, bundle):
    mc = world.model_cost(bundle)
    nb = mc.lazy.known.shape
    mc.lazy.ensure(np.array([(i, j) for i in range(nb[0]) for j in range(nb[1])]))
    return mc


def _cost(world, c, path):
    """The search metric's cost of an image path on the cost map ``c`` (per-row step lengths of the image)."""
    from geonav.config import MobilityProfile
    from geonav.core.route import measure_path
    return measure_path(c, path[:, 0], path[:, 1], dx_m=world.dx, dy_m=world.dy, mobility=MobilityProfile(),
                        c_unknown=30.0).cost


@pytest.mark.parametrize("cells", [[(30, 30), (290, 370)], [(290, 30), (40, 200), (280, 370)]])
def test_the_static_route_on_a_lazy_map_is_the_route_on_the_full_map(world, cells):
    from geonav.pipeline.simulate import _search_legs

    full = _full(world, world.bundle)
    want_r, want_c = _search_legs(full.lazy.cost, world, cells, window_cells=cells)
    lazy = world.model_cost(world.bundle)
    lazy.store.clear()  # nothing shared: count what this map needs
    got_r, got_c = _search_legs(None, world, cells, window_cells=cells, mc=lazy)
    assert np.array_equal(got_r, want_r) and np.array_equal(got_c, want_c)
    assert 0 < lazy.blocks_computed <= full.lazy.known.size
    if len(cells) == 2:  # one diagonal leg needs only part of the map (three legs across it need all of it)
        assert lazy.blocks_computed < full.lazy.known.size
    np.testing.assert_array_equal(lazy.lazy.cost[lazy.lazy.cost != np.float32(lazy.floor)],
                                  full.lazy.cost[lazy.lazy.cost != np.float32(lazy.floor)])


def test_a_replan_with_perceived_ground_equals_the_full_map_replan(world):
    """D* Lite on the lazy map (perceived cells at their true cost, which needs no model), settled, then a
    local change as the robot perceives more: the same optimum as on the fully classified map."""
    (full_p1, full_p2, full_map, full), (lazy_p1, lazy_p2, _, lazy) = _replan_case(world)
    known1 = np.zeros((H, W), bool)
    from geonav.core.mission import sensor_cells
    rr, cc = sensor_cells((H, W), (30, 30), 25.0, world.dx, world.dy)
    known1[rr, cc] = True
    first_map = np.where(known1, world.true_cost, full.lazy.cost)
    for want, got, cmap in ((full_p1, lazy_p1, first_map), (full_p2, lazy_p2, full_map)):
        assert got[0].tolist() == want[0].tolist() and got[-1].tolist() == want[-1].tolist()
        assert _cost(world, cmap, got) == pytest.approx(_cost(world, cmap, want), rel=1e-9)
    assert 0 < lazy.blocks_computed < full.lazy.known.size
    # the lazy map holds the model's costs where it classified, the floor elsewhere
    on = lazy.lazy.cost != np.float32(lazy.floor)
    np.testing.assert_array_equal(lazy.lazy.cost[on], full.lazy.cost[on])


def _replan_case(world):
    from geonav.core.mission import sensor_cells
    from geonav.pipeline.simulate import _new_planner, _settle_dstar

    pos, target = (30, 30), (290, 370)
    known = np.zeros((H, W), bool)
    rr, cc = sensor_cells((H, W), pos, 25.0, world.dx, world.dy)
    known[rr, cc] = True
    override = world.true_cost
    out = []
    full = _full(world, world.bundle)
    lazy = world.model_cost(world.bundle)
    lazy.store.clear()  # nothing shared with the full map: count what the lazy one needs
    for mc in (full, lazy):
        planner, win, path = _new_planner(world, mc, known, override, pos, target)
        k2 = known.copy()
        r2, c2 = sensor_cells((H, W), (60, 70), 25.0, world.dx, world.dy)
        k2[r2, c2] = True
        inside = (r2 >= win.row_off) & (r2 < win.row_off + win.height) & (c2 >= win.col_off) & (c2 < win.col_off + win.width)
        planner.update_costs(r2[inside] - win.row_off, c2[inside] - win.col_off, override[r2[inside], c2[inside]])
        path2 = _settle_dstar(planner, mc, k2, win)
        searched = np.where(k2, override, mc.lazy.cost)
        out.append((path, path2, searched, mc))
    return out
