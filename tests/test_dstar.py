"""Incremental replanning (D* Lite) = A* from scratch = scikit-image MCP after any local changes."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skimage.graph import MCP_Geometric

from geonav.config import MobilityProfile
from geonav.core.astar import search
from geonav.core.dstar import IncrementalPlanner
from geonav.core.route import measure_path
from geonav.errors import InputError, NoRouteError


def _mcp_cost(c, s, t, dy=1.0, dx=1.0) -> float:
    arr = np.where(np.isfinite(c), c, np.inf).astype(np.float64)
    cum, _ = MCP_Geometric(arr, fully_connected=True, sampling=(dy, dx)).find_costs([s], [t])
    return float(cum[t])


def _scratch(c, s, t, dx, dy) -> float:
    try:
        return search(c, s, t, dx_m=dx, dy_m=dy).cost
    except NoRouteError:
        return math.inf


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), h=st.integers(3, 24), w=st.integers(3, 24),
       p_block=st.sampled_from([0.0, 0.15, 0.3]), n_changes=st.integers(1, 6),
       aniso=st.sampled_from([(1.0, 1.0), (0.5, 2.0)]), per_row=st.booleans())
def test_replans_equal_astar_and_mcp_after_local_changes(seed, h, w, p_block, n_changes, aniso, per_row):
    rng = np.random.default_rng(seed)
    c = rng.uniform(1.0, 20.0, (h, w)).astype(np.float32)
    c[rng.random((h, w)) < p_block] = np.inf
    ok = np.argwhere(np.isfinite(c))
    if len(ok) < 2:
        return
    i, j = rng.choice(len(ok), 2, replace=False)
    s, t = tuple(map(int, ok[i])), tuple(map(int, ok[j]))
    dy, dx = aniso
    dxr = np.linspace(dx, dx * 0.7, h) if per_row else dx
    try:
        p = IncrementalPlanner(c, s, t, dx_m=dxr, dy_m=dy, c_floor=1.0)
    except InputError:
        return
    for step in range(n_changes + 1):
        ref = _scratch(c, s, t, dxr, dy)
        if not per_row:
            assert ref == pytest.approx(_mcp_cost(c, s, t, dy=dy, dx=dx), rel=1e-6)
        if math.isfinite(ref):
            res = p.plan()
            assert res.cost == pytest.approx(ref, rel=1e-9)
            assert tuple(res.path[0]) == s and tuple(res.path[-1]) == t
            leg = measure_path(c, res.path[:, 0], res.path[:, 1], dx_m=np.broadcast_to(dxr, (h,)),
                               dy_m=np.full(h, dy), mobility=MobilityProfile(), c_unknown=30.0)
            assert leg.cost == pytest.approx(res.cost, rel=1e-9)  # the returned path really costs that
            if step % 2 and len(res.path) > 2:  # the robot drives a little before the next change
                s = tuple(map(int, res.path[min(2, len(res.path) - 2)]))
                p.move_to(s)
        else:
            with pytest.raises(NoRouteError):
                p.plan()
        # a local change: a small rectangle near the robot gets new costs (walls included)
        r0 = int(np.clip(s[0] + rng.integers(-3, 4), 0, h - 1))
        c0 = int(np.clip(s[1] + rng.integers(-3, 4), 0, w - 1))
        rr, cc = np.mgrid[r0:min(h, r0 + rng.integers(1, 4)), c0:min(w, c0 + rng.integers(1, 4))]
        new = rng.uniform(1.0, 40.0, rr.size)
        new[rng.random(rr.size) < 0.4] = np.inf
        keep = ~(((rr == t[0]) & (cc == t[1])) | ((rr == s[0]) & (cc == s[1]))).ravel()
        rr, cc, new = rr.ravel()[keep], cc.ravel()[keep], new[keep]
        c[rr, cc] = new.astype(np.float32)
        p.update_costs(rr, cc, new)


def test_uniform_grid_and_a_new_wall():
    c = np.ones((30, 30), np.float32)
    p = IncrementalPlanner(c, (15, 0), (15, 29))
    assert p.plan().cost == pytest.approx(29.0)
    rows = np.arange(0, 29)
    p.update_costs(rows, np.full(rows.size, 14), np.inf)  # wall with a gap at the bottom row
    c[rows, 14] = np.inf
    res = p.plan()
    assert res.cost == pytest.approx(search(c, (15, 0), (15, 29)).cost, rel=1e-12)
    assert tuple(res.path[np.argmax(res.path[:, 1] == 14)]) == (29, 14)
    p.update_costs([29], [14], [np.inf])
    with pytest.raises(NoRouteError, match="goal unreachable"):
        p.plan()
    p.update_costs([5], [14], [1.0])  # reopened
    c[29, 14], c[5, 14] = np.inf, 1.0
    assert p.plan().cost == pytest.approx(search(c, (15, 0), (15, 29)).cost, rel=1e-12)


def test_refuses_costs_below_floor_and_bad_cells():
    c = np.full((5, 5), 2.0)
    with pytest.raises(InputError, match="below c_floor"):
        IncrementalPlanner(c, (0, 0), (4, 4), c_floor=3.0)
    p = IncrementalPlanner(c, (0, 0), (4, 4), c_floor=1.0)
    with pytest.raises(InputError, match="below c_floor"):
        p.update_costs([1], [1], [0.5])
    with pytest.raises(InputError, match="outside"):
        p.update_costs([9], [1], [2.0])
    with pytest.raises(InputError, match="goal"):
        p.update_costs([4], [4], [np.inf])
    c[0, 0] = np.inf
    with pytest.raises(InputError, match="start cell"):
        IncrementalPlanner(c, (0, 0), (4, 4))
