"""The repaired search (geonav.core.repair): after costs rise, after a window grows, after costs fall,
after weighted runs, it gives what a fresh exact search (itself checked against scikit-image's MCP)
gives on the current costs."""
from __future__ import annotations

import numpy as np
import pytest
from skimage.graph import MCP_Geometric

from geonav.core.astar import search
from geonav.core.lazy import path_cells
from geonav.core.repair import RepairableSearch
from geonav.errors import InputError, NoRouteError


def _world(rng, H, W, walls=0.1):
    true = rng.uniform(1.0, 10.0, (H, W)).astype(np.float32)
    true[rng.random((H, W)) < walls] = np.inf
    return true


def _same(got, ref):
    assert got.cost == pytest.approx(ref.cost, rel=1e-9)
    # the path's own cost under the search metric is the optimum too (ties may pick another path)
    assert got.path[0].tolist() == ref.path[0].tolist() and got.path[-1].tolist() == ref.path[-1].tolist()


@pytest.mark.parametrize("seed", range(12))
def test_rounds_of_rising_blocks_match_fresh_searches(seed):
    """The lazy loop's pattern: floor everywhere, the blocks a path crosses get their true costs."""
    rng = np.random.default_rng(seed)
    H, W = (int(v) for v in rng.integers(12, 70, 2))
    conn = 16 if seed % 2 else 8
    B = int(rng.integers(3, 10))
    true = _world(rng, H, W)
    s, t = (0, 0), (H - 1, W - 1)
    true[s] = true[t] = 2.0
    cur = np.full((H, W), 1.0, np.float32)
    cur[s], cur[t] = true[s], true[t]
    rs = RepairableSearch(cur, s, t, connectivity=conn, c_floor=1.0)
    rounds = 0
    while True:
        try:
            ref = search(cur, s, t, connectivity=conn)
        except NoRouteError:
            with pytest.raises(NoRouteError):
                rs.run()
            return
        got = rs.run(eps=2.0 if rounds < 2 else 1.0)  # weighted runs first, then exact ones
        if rounds >= 2:
            _same(got, ref)
        rounds += 1
        rr, cc = path_cells(got.path[:, 0], got.path[:, 1])
        blocks = {(int(a) // B, int(b) // B) for a, b in zip(rr, cc)}
        new = [(i, j) for i, j in blocks
               if not np.array_equal(cur[i * B:(i + 1) * B, j * B:(j + 1) * B], true[i * B:(i + 1) * B, j * B:(j + 1) * B])]
        if not new:
            if rounds > 2:
                break
            continue
        for i, j in new:
            sl = (slice(i * B, (i + 1) * B), slice(j * B, (j + 1) * B))
            cur[sl] = true[sl]
            rs.set_costs(i * B, j * B, true[sl])
    assert rounds >= 3 and rs.expanded_total > 0


def test_the_final_route_is_the_optimum_of_scikit_image_mcp():
    rng = np.random.default_rng(7)
    H, W = 60, 80
    true = rng.uniform(1.0, 20.0, (H, W)).astype(np.float32)
    cur = np.full((H, W), 1.0, np.float32)
    rs = RepairableSearch(cur, (0, 0), (H - 1, W - 1), c_floor=1.0)
    for _ in range(100):
        r = rs.run()
        cells = [(int(a), int(b)) for a, b in r.path if cur[a, b] != true[a, b]]
        if not cells:
            break
        for a, b in cells:  # a cell at a time this time
            rs.set_costs(a, b, true[a:a + 1, b:b + 1])
            cur[a, b] = true[a, b]
    m = MCP_Geometric(cur.astype(np.float64), fully_connected=True)
    cum, _ = m.find_costs([(0, 0)], [(H - 1, W - 1)])
    assert r.cost == pytest.approx(cum[H - 1, W - 1], rel=1e-9)
    assert rs.stats.invalidated >= 0 and rs.runs >= 2


@pytest.mark.parametrize("seed", range(6))
def test_a_grown_window_continues_after_cost_changes(seed):
    """Window growth (the windowed router's continuation) and rising costs together."""
    rng = np.random.default_rng(100 + seed)
    H, W = 50, 60
    true = _world(rng, H, W, walls=0.05)
    s, t = (20, 20), (30, 40)
    true[s] = true[t] = 1.5
    win = (10, 10, 30, 40)  # row, col, h, w
    r0, c0, h, w = win
    rs = RepairableSearch(true[r0:r0 + h, c0:c0 + w], (s[0] - r0, s[1] - c0), (t[0] - r0, t[1] - c0),
                          c_floor=1.0, open_sides=(True, True, True, True))
    first = rs.run()
    rows = slice(r0 + 5, r0 + 15)
    true[rows, c0:c0 + w] *= 3.0  # a band gets expensive
    rs.set_costs(5, 0, true[rows, c0:c0 + w])
    rs.run()
    rs.grow(true, (r0, c0), dx_m=1.0, dy_m=1.0, open_sides=(False, False, False, False))
    got = rs.run()
    ref = search(true, s, t)
    _same(got, ref)
    assert got.certified and first.path.shape[0] > 0


def test_falling_costs_are_repaired_too():
    rng = np.random.default_rng(3)
    c = rng.uniform(2.0, 9.0, (40, 40)).astype(np.float32)
    rs = RepairableSearch(c, (0, 0), (39, 39), c_floor=1.0)
    rs.run()
    c[10:30, 10:30] = 1.0  # a cheap square appears
    rs.set_costs(10, 10, c[10:30, 10:30])
    _same(rs.run(), search(c, (0, 0), (39, 39)))


def test_bad_changes_are_refused():
    rs = RepairableSearch(np.full((8, 8), 3.0, np.float32), (0, 0), (7, 7), c_floor=2.0)
    with pytest.raises(InputError, match="below the search's floor"):
        rs.set_costs(0, 0, np.full((2, 2), 1.0, np.float32))
    with pytest.raises(InputError, match="does not fit"):
        rs.set_costs(7, 7, np.full((2, 2), 3.0, np.float32))
    with pytest.raises(InputError, match="goal cell"):
        rs.set_costs(6, 6, np.full((2, 2), np.inf, np.float32))
    with pytest.raises(InputError, match="eps"):
        rs.run(eps=0.5)


@pytest.mark.parametrize("seed", range(2))
def test_the_bound_repair_stays_exact_when_most_blocks_are_searched_again(seed):
    """Rounds on a grid whose bound has more blocks to search again than its queue's first pool holds
    (the case of a 5000 px scene): the repaired bound equals a fresh one and every round's cost equals a
    fresh search's (a pool that ran out mid-repair once left blocks with too-high bounds: inexact routes)."""
    from scipy import ndimage

    from geonav.core.repair import _Bound
    rng = np.random.default_rng(seed)
    N, B = 1000, 64
    smooth = ndimage.gaussian_filter(rng.standard_normal((N, N)), 6)
    true = np.where(smooth > 0.02, 60.0, 12.0 + 8.0 * rng.random((N, N))).astype(np.float32)
    s, t = (N // 5, N // 5), (N - N // 5, N - N // 6)
    cur = np.full((N, N), 7.5, np.float32)
    for r, c in (s, t):
        sl = (slice(r // B * B, (r // B + 1) * B), slice(c // B * B, (c // B + 1) * B))
        cur[sl] = true[sl]
    rs = RepairableSearch(cur.copy(), s, t, c_floor=7.5)
    seeds_max = 0
    for _ in range(60):
        got, ref = rs.run(), search(cur, s, t, c_floor=7.5)
        _same(got, ref)
        b = rs._bound
        fresh = _Bound(rs.padded, 2, N, N, rs.k, rs.goal, 1.0, rs.c_lo, 1, rs.open_sides)
        np.testing.assert_array_equal(b.h, fresh.h)
        seeds_max = max(seeds_max, rs.stats.bound_blocks)
        blocks = {(int(a) // B, int(c) // B) for a, c in zip(*path_cells(got.path[:, 0], got.path[:, 1]))}
        new = [(i, j) for i, j in blocks
               if not np.array_equal(cur[i * B:(i + 1) * B, j * B:(j + 1) * B], true[i * B:(i + 1) * B, j * B:(j + 1) * B])]
        if not new:
            break
        for i, j in new:
            sl = (slice(i * B, (i + 1) * B), slice(j * B, (j + 1) * B))
            cur[sl] = true[sl]
            rs.set_costs(i * B, j * B, true[sl])
    assert seeds_max > (1 << 14), seeds_max  # the case this test is about: more than the first pool
