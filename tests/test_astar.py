"""The exact router: optimality against scikit-image MCP_Geometric and an explicit graph, properties."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from skimage.graph import MCP_Geometric

from geonav.config import MobilityProfile
from pyproj import Geod

from geonav.core.astar import DIRECTIONS_16, DIRECTIONS_8, search
from geonav.core.route import measure_path
from geonav.errors import InputError, NoRouteError


def _grid(seed: int, h: int, w: int, p_block: float, blocky: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if blocky:
        b = rng.uniform(1, 51, (h // 5 + 1, w // 5 + 1))
        c = np.kron(b, np.ones((5, 5)))[:h, :w]
    else:
        c = rng.uniform(0.5, 20.0, (h, w))
    c[rng.random((h, w)) < p_block] = np.inf
    c[rng.random((h, w)) < p_block / 4] = np.nan
    return c.astype(np.float32)


def _mcp_cost(c: np.ndarray, s, t, dy=1.0, dx=1.0) -> float:
    arr = np.where(np.isfinite(c), c, np.inf).astype(np.float64)
    m = MCP_Geometric(arr, fully_connected=True, sampling=(dy, dx))
    cum, _ = m.find_costs([s], [t])
    return float(cum[t])


def _edge_length(dx, dy, r: int, r2: int, dc: int) -> float:
    """The documented step length, written out independently of the implementation: ``|dc|`` times the
    mean ``dx`` of the spanned rows, and the centre-to-centre ``dy`` (half of each end row plus the rows
    between)."""
    if r == r2:
        return abs(dc) * float(dx[r])
    lo, hi = min(r, r2), max(r, r2)
    ddx = abs(dc) * float(np.mean(dx[lo:hi + 1]))
    ddy = float(dy[lo]) / 2 + float(dy[hi]) / 2 + float(np.sum(dy[lo + 1:hi]))
    return math.hypot(ddx, ddy)


def _graph_cost(c: np.ndarray, s, t, dx, dy, connectivity) -> float:
    """Reference: explicit graph with the documented edge costs, scipy Dijkstra."""
    return float(_graph_costs_from(c, s, dx, dy, connectivity)[t[0] * c.shape[1] + t[1]])


def _graph_costs_from(c: np.ndarray, s, dx, dy, connectivity) -> np.ndarray:
    """Least cost from ``s`` to every cell (flat) on the explicit graph of the documented edge costs."""
    H, W = c.shape
    dirs = np.array(DIRECTIONS_16 if connectivity == 16 else DIRECTIONS_8)
    src, dst, wts = [], [], []
    for r in range(H):
        for q in range(W):
            if not np.isfinite(c[r, q]):
                continue
            for d, (a, b) in enumerate(dirs):
                r2, q2 = r + a, q + b
                if not (0 <= r2 < H and 0 <= q2 < W) or not np.isfinite(c[r2, q2]):
                    continue
                if d < 8:
                    mean = (float(c[r, q]) + float(c[r2, q2])) / 2
                else:
                    m1 = c[r, q + b // 2] if abs(a) == 1 else c[r + a // 2, q]
                    m2 = c[r2, q + b // 2] if abs(a) == 1 else c[r + a // 2, q2]
                    if not (np.isfinite(m1) and np.isfinite(m2)):
                        continue
                    mean = (float(c[r, q]) + float(m1) + float(m2) + float(c[r2, q2])) / 4
                src.append(r * W + q); dst.append(r2 * W + q2); wts.append(_edge_length(dx, dy, r, r2, b) * mean)
    g = coo_matrix((wts, (src, dst)), shape=(H * W, H * W)).tocsr()
    return dijkstra(g, indices=s[0] * W + s[1])


def _pick(c, rng):
    ok = np.argwhere(np.isfinite(c))
    i, j = rng.choice(len(ok), 2)
    return tuple(map(int, ok[i])), tuple(map(int, ok[j]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), h=st.integers(2, 30), w=st.integers(2, 30),
       p_block=st.sampled_from([0.0, 0.15, 0.35]), blocky=st.booleans(), k=st.sampled_from([2, 4, 8]),
       aniso=st.sampled_from([(1.0, 1.0), (0.5, 2.0), (3.0, 1.0)]))
def test_optimal_like_mcp_geometric(seed, h, w, p_block, blocky, k, aniso):
    c = _grid(seed, h, w, p_block, blocky)
    if np.isfinite(c).sum() < 2:
        return
    s, t = _pick(c, np.random.default_rng(seed))
    dy, dx = aniso
    ref = _mcp_cost(c, s, t, dy=dy, dx=dx)
    if not math.isfinite(ref):
        with pytest.raises(NoRouteError, match="goal unreachable"):
            search(c, s, t, dx_m=dx, dy_m=dy, bound_block_px=k)
        return
    res = search(c, s, t, dx_m=dx, dy_m=dy, bound_block_px=k)
    assert res.cost == pytest.approx(ref, rel=1e-6)
    assert tuple(res.path[0]) == s and tuple(res.path[-1]) == t
    leg = measure_path(c, res.path[:, 0], res.path[:, 1], dx_m=np.full(h, dx), dy_m=np.full(h, dy),
                       mobility=MobilityProfile(), c_unknown=30.0)
    assert leg.cost == pytest.approx(res.cost, rel=1e-9)  # the returned path really costs that


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), h=st.integers(3, 14), w=st.integers(3, 14),
       p_block=st.sampled_from([0.0, 0.2]), connectivity=st.sampled_from([8, 16]))
def test_optimal_on_explicit_graph_with_per_row_lengths(seed, h, w, p_block, connectivity):
    """16-connectivity on a real geographic grid (1° pixels from 75° N: dx shrinks by half over the rows)
    against an explicit scipy graph whose pixel sizes come from pyproj.Geod, not from the implementation."""
    c = _grid(seed, h, w, p_block)
    if np.isfinite(c).sum() < 2:
        return
    s, t = _pick(c, np.random.default_rng(seed + 1))
    dx, dy = _geodesic_pixel_sizes(h)
    ref = _graph_cost(c, s, t, dx, dy, connectivity)
    if not math.isfinite(ref):
        with pytest.raises(NoRouteError):
            search(c, s, t, dx_m=dx, dy_m=dy, connectivity=connectivity)
        return
    res = search(c, s, t, dx_m=dx, dy_m=dy, connectivity=connectivity)
    assert res.cost == pytest.approx(ref, rel=1e-9)


def _geodesic_pixel_sizes(h: int, north: float = 75.0, res: float = 1.0):
    """East-west and north-south ground size of 1° pixels in rows from ``north`` southwards (WGS84 geodesics)."""
    geod = Geod(ellps="WGS84")
    lat = north - res * (np.arange(h) + 0.5)
    dx = geod.inv(np.zeros(h), lat, np.full(h, res), lat)[2]
    dy = geod.inv(np.zeros(h), lat - res / 2, np.zeros(h), lat + res / 2)[2]
    return np.asarray(dx), np.asarray(dy)


def test_geographic_vertical_steps_are_geodesics_between_centres():
    """The documented centre-to-centre dy is the meridian geodesic between the two pixel centres."""
    h = 12
    dx, dy = _geodesic_pixel_sizes(h)
    assert dx[-1] / dx[0] > 1.5  # strongly varying with latitude
    c = np.ones((h, 3), np.float32)
    res = search(c, (0, 1), (h - 1, 1), dx_m=dx, dy_m=dy)
    geod = Geod(ellps="WGS84")
    centre_to_centre = geod.inv(0.0, 75.0 - 0.5, 0.0, 75.0 - (h - 0.5))[2]
    assert res.cost == pytest.approx(centre_to_centre, rel=1e-5)


def test_uniform_cost_length_is_octile_distance():
    c = np.full((40, 60), 2.5, np.float32)
    res = search(c, (3, 5), (30, 50), dx_m=1.0, dy_m=1.0)
    dr, dc = 27, 45
    octile = max(dr, dc) + (math.sqrt(2) - 1) * min(dr, dc)
    assert res.cost == pytest.approx(2.5 * octile, rel=1e-12)
    steps = np.diff(res.path, axis=0)
    length = np.hypot(steps[:, 0], steps[:, 1]).sum()
    assert length == pytest.approx(octile, rel=1e-12)


def test_sixteen_connectivity_is_shorter_off_axis():
    c = np.ones((30, 30), np.float32)
    r8 = search(c, (0, 0), (10, 20))
    r16 = search(c, (0, 0), (10, 20), connectivity=16)
    assert r16.cost < r8.cost
    assert r16.cost == pytest.approx(10 * math.sqrt(5), rel=1e-12)  # ten knight moves on a straight line


def test_wall_raises_no_route():
    c = np.ones((20, 20), np.float32)
    c[:, 9] = np.inf
    with pytest.raises(NoRouteError, match="goal unreachable"):
        search(c, (5, 2), (5, 17))
    c[7, 9] = np.nan
    with pytest.raises(NoRouteError):
        search(c, (5, 2), (5, 17))
    c[7, 9] = 1.0  # one gap: a route, through the gap
    res = search(c, (5, 2), (5, 17))
    assert [7, 9] in res.path.tolist()


def test_forward_equals_backward():
    c = _grid(3, 40, 40, 0.2, blocky=True)
    s, t = _pick(c, np.random.default_rng(7))
    try:
        a = search(c, s, t).cost
    except NoRouteError:
        with pytest.raises(NoRouteError):
            search(c, t, s)
        return
    assert search(c, t, s).cost == pytest.approx(a, rel=1e-9)


def test_window_certificate_detects_a_cheaper_detour():
    """A cheap corridor outside a window: searching the window alone must not claim optimality."""
    c = np.full((40, 40), 50.0, np.float32)
    c[2, :] = 1.0
    c[2:20, 5] = 1.0
    c[2:20, 34] = 1.0
    full = search(c, (19, 5), (19, 34))
    win = search(c[10:, :], (9, 5), (9, 34), c_floor=1.0, open_sides=(True, False, False, False))
    assert not win.certified and win.cost > full.cost
    assert full.certified


def test_memory_per_pixel_and_bad_inputs():
    c = np.ones((200, 200), np.float32)
    res = search(c, (0, 0), (199, 199))
    assert res.state_bytes / c.size <= 16
    with pytest.raises(InputError, match="<= 0"):
        search(np.zeros((3, 3), np.float32), (0, 0), (2, 2))
    c[0, 0] = np.inf
    with pytest.raises(InputError, match="start cell .* impassable"):
        search(c, (0, 0), (5, 5))
    with pytest.raises(InputError, match="outside"):
        search(c, (1, 1), (500, 5))
    with pytest.raises(InputError, match="connectivity"):
        search(c, (1, 1), (5, 5), connectivity=4)


def test_a_full_queue_grows_in_place_and_the_search_is_not_repeated():
    """A tiny entry pool forces several in-place growths: same optimum and path, expansions counted once."""
    c = _grid(7, 120, 150, 0.1, blocky=True)
    ok = np.argwhere(np.isfinite(c))
    s, t = tuple(map(int, ok[0])), tuple(map(int, ok[-1]))
    ref = search(c, s, t)
    for conn in (8, 16):
        ref = search(c, s, t, connectivity=conn)
        small = search(c, s, t, connectivity=conn, queue_entries=40)
        assert ref.queue_grown == 0 and small.queue_grown >= 2
        assert small.cost == ref.cost and np.array_equal(small.path, ref.path)
        assert small.expanded == ref.expanded  # resumed, not restarted: no expansion is done twice
    assert ref.cost == pytest.approx(_graph_cost(c, s, t, np.ones(120), np.ones(120), 16), rel=1e-9)


@pytest.mark.parametrize("connectivity", [8, 16])
@pytest.mark.parametrize("seed", range(6))
def test_a_search_continued_in_larger_windows_equals_a_fresh_one(seed, connectivity):
    """Window -> larger window -> whole grid, each continuing the last: the optimum of a fresh whole-grid
    search (MCP_Geometric for 8 neighbours), with fewer expansions than three separate searches."""
    rng = np.random.default_rng(100 + seed)
    H, W = 150, 170
    c = _grid(seed, H, W, 0.15, blocky=seed % 2 == 1)
    c[np.isnan(c)] = np.inf
    c[1, :] = 0.5                      # a cheap corridor outside the first windows
    c[:, 2] = 0.5
    s, t = (60 + int(rng.integers(0, 10)), 70), (90, 100 + int(rng.integers(0, 10)))
    c[s] = c[t] = 5.0
    dy = np.full(H, 1.0)
    dx = np.ones(H) if connectivity == 8 else np.linspace(0.8, 1.0, H)  # MCP needs constant steps
    wins = [(s[0] - 4, s[1] - 4, t[0] + 5, t[1] + 5), (30, 40, 120, 140), (0, 0, H, W)]
    res, prev, total_fresh = None, None, 0
    for (r0, c0, r1, c1) in wins:
        open_sides = (r0 > 0, r1 < H, c0 > 0, c1 < W)
        kw = dict(dx_m=dx[r0:r1], dy_m=dy[r0:r1], connectivity=connectivity, c_floor=0.5,
                  open_sides=open_sides)
        ends = ((s[0] - r0, s[1] - c0), (t[0] - r0, t[1] - c0))
        fresh = search(c[r0:r1, c0:c1], *ends, **kw)
        total_fresh += fresh.expanded
        at = (0, 0) if prev is None else (prev[0] - r0, prev[1] - c0)
        res = search(c[r0:r1, c0:c1], *ends, keep_frontier=True, resume=res.frontier if res else None,
                     resume_at=at, **kw)
        assert res.resumed == (prev is not None)
        assert res.cost == pytest.approx(fresh.cost, rel=1e-9)
        assert res.certified == fresh.certified or res.certified  # never claims less than a fresh search
        prev = (r0, c0)
    assert res.certified
    if connectivity == 8:
        assert res.cost == pytest.approx(_mcp_cost(c, s, t), rel=1e-6)
    assert res.expanded < total_fresh
    leg = measure_path(c, res.path[:, 0], res.path[:, 1], dx_m=dx, dy_m=dy, mobility=MobilityProfile(), c_unknown=30.0)
    assert leg.cost == pytest.approx(res.cost, rel=1e-9)  # the traced path costs what the search says


def test_a_continuation_on_different_costs_starts_afresh_and_bad_frontiers_are_refused():
    c = np.full((60, 60), 4.0, np.float32)
    c[0, :] = 1.0
    small = search(c[20:40, 10:50], (5, 5), (5, 35), c_floor=1.0, open_sides=(True, True, True, True),
                   keep_frontier=True)
    assert not small.certified
    changed = c.copy()
    changed[25, 20:40] = 2.0          # the smaller window's cells changed: the old g-values are not costs
    res = search(changed, (25, 15), (25, 45), resume=small.frontier, resume_at=(20, 10))
    assert not res.resumed
    assert res.cost == pytest.approx(search(changed, (25, 15), (25, 45)).cost, rel=1e-12)
    with pytest.raises(InputError, match="does not fit"):
        search(c[:30, :30], (5, 5), (5, 25), resume=small.frontier, resume_at=(20, 10))
    with pytest.raises(InputError, match="start and goal"):
        search(c, (25, 16), (25, 45), resume=small.frontier, resume_at=(20, 10))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), h=st.integers(2, 26), w=st.integers(2, 26),
       p_block=st.sampled_from([0.0, 0.2, 0.4]), k=st.sampled_from([2, 4]), connectivity=st.sampled_from([8, 16]))
def test_coarse_bound_never_exceeds_the_true_cost_to_go(seed, h, w, p_block, k, connectivity):
    """Every cell's bound <= its exact cost to the goal (scipy Dijkstra on the explicit graph, reversed)."""
    from geonav.core.bound import coarse_bound, prepare_grid
    c = _grid(seed, h, w, p_block, blocky=seed % 2 == 0)
    c[np.isnan(c)] = np.inf
    ok = np.argwhere(np.isfinite(c))
    if len(ok) < 2:
        return
    goal = tuple(map(int, ok[seed % len(ok)]))
    dx, dy = np.full(h, 1.3), np.full(h, 0.8)
    P = 2 if connectivity == 16 else 1
    _, bmin, c_lo, _, _ = prepare_grid(c.astype(np.float32), P, k)
    hb = coarse_bound(bmin, goal, k, 0.8, c_lo, ring=P, open_sides=(False,) * 4)
    assert np.isfinite(hb).any()
    # edge costs are symmetric, so the costs from the goal are the costs to it
    to_goal = _graph_costs_from(c, goal, dx, dy, connectivity).reshape(h, w)
    bound = hb[np.arange(h)[:, None] // k + 1, np.arange(w)[None, :] // k + 1].astype(np.float64)
    reach = np.isfinite(to_goal)
    assert np.all(bound[reach] <= to_goal[reach] * (1 + 1e-9))


def test_coarse_bound_is_tight_on_uniform_ground():
    """On uniform cost the bound comes close to the true cost-to-go far from the goal (a bound that is
    admissible only because it is near zero would make the search a Dijkstra)."""
    from geonav.core.bound import coarse_bound, prepare_grid
    c = np.full((24, 24), 3.0, np.float32)
    goal = (0, 0)
    dx = dy = np.full(24, 1.0)
    to_goal = _graph_costs_from(c, goal, dx, dy, 8).reshape(24, 24)
    _, bmin, c_lo, _, _ = prepare_grid(c, 1, 2)
    hb = coarse_bound(bmin, goal, 2, 1.0, c_lo, ring=1, open_sides=(False,) * 4)
    along_row = hb[1, 23 // 2 + 1] / to_goal[0, 23]
    diagonal = hb[23 // 2 + 1, 23 // 2 + 1] / to_goal[23, 23]
    assert 0.85 <= along_row <= 1.0 and 0.7 <= diagonal <= 1.0


def test_prefetch_hint_compiles_and_changes_no_value():
    """The kernels' prefetch hint (LLVM's ``prefetch``) in a numba function: same result as without it,
    for read and write hints, whatever the index (a hint never faults)."""
    import numba as nb
    from geonav.core.prefetch import prefetch, prefetch_write

    @nb.njit
    def hinted(a, out):
        s = 0.0
        for i in range(a.shape[0]):
            prefetch(a, i + 64)  # past the end on the last rows: a hint only
            prefetch_write(out, i - 64)
            out[i] = a[i] * 2.0
            s += a[i]
        return s

    a = np.random.default_rng(0).random(1000)
    out = np.zeros_like(a)
    assert hinted(a, out) == pytest.approx(float(np.sum(a)), rel=1e-12) and np.array_equal(out, a * 2.0)
