"""Incremental replanning: D* Lite (numba) over the router's cost grid and cost model.

The graph and its metric are those of :mod:`geonav.core.astar` (8-connected): the edge between
8-neighbours ``u, v`` costs ``step_m * (c_u + c_v) / 2`` with the same per-row step lengths
(:func:`geonav.core.astar._step_lengths`), computed with the same floating-point operations, and a
non-finite cell cost makes every edge of that cell impassable.

D* Lite (Koenig & Likhachev 2002, the optimised version of their Fig. 4) searches *backwards* from the
goal: ``g(s)`` is the cost from ``s`` to the goal, ``rhs(s) = min over neighbours s' of c(s, s') +
g(s')``. A priority queue keyed ``(min(g, rhs) + h(start, s) + km, min(g, rhs))`` (lexicographic,
compared exactly: no epsilon) holds the locally inconsistent cells (``g != rhs``). When cell costs change
only the cells whose ``rhs`` depends on them are re-examined, and only as far as the robot's cell
needs: changes near the robot touch few cells, because few optimal routes to the goal pass behind it.
When the robot moves, ``km`` grows by ``h(old, new)`` so the queue need not be re-sorted.

Heuristic: ``h(a, b) = c_floor * sqrt((Δrow · dy_lo)² + (Δcol · dx_lo)²)`` with ``c_floor`` a lower
bound of every cost the grid will ever hold (the profile's ``c_min``) and ``dx_lo, dy_lo`` the smallest
step lengths. Every edge costs at least ``c_floor`` times its length, which is at least the scaled
Euclidean distance it spans, so ``h`` is consistent (triangle inequality of a norm): D* Lite returns
the optimum, which is the optimum of :func:`geonav.core.astar.search` (and of scikit-image's
``MCP_Geometric``) on the current costs.

State per pixel: ``g`` and ``rhs`` float64 (16 bytes), the queue position int32 (4 bytes), the padded
float32 cost (4 bytes), a scratch mark (1 byte): 25 bytes, plus 20 bytes per queued (frontier) cell. The queue is a binary heap
with a position index (decrease-key and removal in O(log n)); it grows in place when full.

Use it for *local* changes (perceived cells, a new exclusion zone, an override of a region): an update
costs about the number of cells whose cost-to-goal changed. A change of every cost (a new model, a new
profile) is no local change: plan that from scratch with :func:`geonav.core.astar.search` (or the lazy
cost of the pipeline) and start a new :class:`IncrementalPlanner` if more local changes are coming.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from geonav.core.astar import DIRECTIONS_8, _per_row, _step_lengths
from geonav.errors import InputError, NoRouteError

log = logging.getLogger(__name__)

__all__ = ["IncrementalPlanner", "PlanResult"]

_INF = np.inf


@dataclass(frozen=True)
class PlanResult:
    """A path from the planner's current start to its goal.

    path : ndarray of int64, shape (n, 2) — ``(row, col)`` from start to goal.
    cost : float — the optimal cost (sum of edge costs, cost-per-metre × metres).
    expanded : int — queue pops of this (re)plan.
    """

    path: np.ndarray
    cost: float
    expanded: int


class IncrementalPlanner:
    """D* Lite over a cost grid; see the module docstring.

    Parameters
    ----------
    cost : ndarray, shape (H, W), float
        Cost per metre; ``inf``/``NaN`` cells are impassable; finite costs must be ``>= c_floor``.
    start, goal : (row, col)
        The robot's cell and the goal cell; both passable.
    dx_m, dy_m : float or ndarray of shape (H,)
        Per-row step lengths in metres (as :func:`geonav.core.astar.search`).
    c_floor : float, optional
        A lower bound of every cost the grid will hold, also after updates (default: the smallest
        finite cost now; then updates may not go below it).

    Raises
    ------
    InputError
        Bad shapes, costs below ``c_floor``, start or goal outside the grid or impassable.

    Examples
    --------
    >>> import numpy as np
    >>> p = IncrementalPlanner(np.ones((5, 5)), (0, 0), (4, 4))
    >>> round(p.plan().cost, 4)
    5.6569
    >>> p.update_costs([1, 2, 3], [1, 2, 3], np.inf)  # three cells of the diagonal become walls
    >>> round(p.plan().cost, 4)
    6.2426
    """

    def __init__(self, cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int], *,
                 dx_m: np.ndarray | float = 1.0, dy_m: np.ndarray | float = 1.0,
                 c_floor: float | None = None) -> None:
        cost = np.asarray(cost)
        if cost.ndim != 2 or cost.size == 0:
            raise InputError(f"cost grid must be a non-empty 2-D array, got shape {cost.shape}")
        H, W = cost.shape
        self.shape = (H, W)
        dx = _per_row(dx_m, H, "dx_m")
        dy = _per_row(dy_m, H, "dy_m")
        c32 = np.where(np.isfinite(cost), cost, np.inf).astype(np.float32)
        finite = c32[np.isfinite(c32)]
        if finite.size == 0:
            raise NoRouteError("goal unreachable: every cell of the cost grid is impassable")
        lo = float(finite.min())
        if c_floor is None:
            c_floor = lo
        if not (c_floor > 0 and math.isfinite(c_floor)):
            raise InputError(f"c_floor = {c_floor!r}; it must be a finite number > 0 (the profile's c_min)")
        if lo < c_floor:
            raise InputError(f"cost grid has values below c_floor {c_floor:g} (smallest {lo:g}); raise them or "
                             "lower c_floor")
        self.c_floor = float(c_floor)
        self._Wp = W + 2
        self._cost = np.full((H + 2, W + 2), np.inf, dtype=np.float32)
        self._cost[1:-1, 1:-1] = c32
        self._cost_flat = self._cost.ravel()
        dirs = np.array(DIRECTIONS_8, dtype=np.int64)
        self._dirs = dirs
        self._lens = _step_lengths(dx, dy, dirs)
        self._off = dirs[:, 0] * self._Wp + dirs[:, 1]
        self._hscale = np.array([self.c_floor * float(dy.min()), self.c_floor * float(dx.min())])
        n = self._cost.size
        self._g = np.full(n, np.inf)
        self._rhs = np.full(n, np.inf)
        self._pos = np.full(n, -1, dtype=np.int32)
        self._mark = np.zeros(n, dtype=np.uint8)
        cap = 1 << 12
        self._hk1 = np.empty(cap)
        self._hk2 = np.empty(cap)
        self._hnode = np.empty(cap, dtype=np.int32)
        self._size = np.zeros(1, dtype=np.int64)
        self._km = 0.0
        self._check_cell("goal", goal)
        self._check_cell("start", start)
        self.goal = (int(goal[0]), int(goal[1]))
        self.start = (int(start[0]), int(start[1]))
        t = self._flat(self.goal)
        self._rhs[t] = 0.0
        self._push_checked(np.array([t], dtype=np.int64))

    # --- public ------------------------------------------------------------------------------
    @property
    def state_bytes(self) -> int:
        """Bytes of search state (g, rhs, queue index and heap, padded cost)."""
        return int(self._g.nbytes + self._rhs.nbytes + self._pos.nbytes + self._cost.nbytes + self._mark.nbytes
                   + self._hk1.nbytes + self._hk2.nbytes + self._hnode.nbytes)

    @property
    def cost(self) -> np.ndarray:
        """The current cost grid (a read-only view, shape (H, W), float32)."""
        v = self._cost[1:-1, 1:-1]
        v.flags.writeable = False
        return v

    def move_to(self, cell: tuple[int, int]) -> None:
        """The robot now stands on ``cell`` (it may be impassable: the robot found out too late)."""
        r, c = int(cell[0]), int(cell[1])
        H, W = self.shape
        if not (0 <= r < H and 0 <= c < W):
            raise InputError(f"cell ({r}, {c}) is outside the {H}x{W} grid")
        self._km += _h(self._flat(self.start), self._flat((r, c)), self._Wp, self._hscale[0], self._hscale[1])
        self.start = (r, c)

    def update_costs(self, rows: np.ndarray, cols: np.ndarray, values: np.ndarray) -> None:
        """Set the cost of cells ``(rows[i], cols[i])`` to ``values[i]`` (``inf``/``NaN``: impassable).

        Raises
        ------
        InputError
            A cell outside the grid, a finite value below ``c_floor``, or the goal made impassable.
        """
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        vals = np.asarray(values, dtype=np.float64).ravel()
        if vals.size == 1 and rows.size > 1:
            vals = np.full(rows.size, vals[0])
        if not (rows.size == cols.size == vals.size):
            raise InputError(f"rows, cols and values must have one length, got {rows.size}, {cols.size}, {vals.size}")
        if rows.size == 0:
            return
        H, W = self.shape
        if rows.min() < 0 or cols.min() < 0 or rows.max() >= H or cols.max() >= W:
            raise InputError(f"cost update has cells outside the {H}x{W} grid")
        vals = np.where(np.isfinite(vals), vals, np.inf)
        fin = vals[np.isfinite(vals)]
        if fin.size and fin.min() < self.c_floor:
            raise InputError(f"cost update has values below c_floor {self.c_floor:g} (smallest {fin.min():g}); "
                             "the heuristic would no longer be a lower bound")
        flat = (rows + 1) * self._Wp + cols + 1
        t = self._flat(self.goal)
        if np.any((flat == t) & ~np.isfinite(vals)):
            raise InputError(f"cost update makes the goal cell {self.goal} impassable")
        new32 = vals.astype(np.float32)
        changed = self._cost_flat[flat] != new32
        flat, new32 = flat[changed], new32[changed]
        if flat.size == 0:
            return
        self._cost_flat[flat] = new32
        self._ensure(9 * flat.size)
        _reset_rhs(flat, t, self._mark, self._cost_flat, self._Wp, self._off, self._lens, self._g, self._rhs,
                   self._pos, self._hk1, self._hk2, self._hnode, self._size, self._flat(self.start), self._km,
                   self._hscale[0], self._hscale[1])

    def plan(self) -> PlanResult:
        """Repair the search and return the optimal path from the current start.

        Raises
        ------
        NoRouteError
            The goal is unreachable from the current start.
        """
        s = self._flat(self.start)
        total = 0
        while True:
            done, pops = _compute(s, self._cost_flat, self._Wp, self._off, self._lens, self._g, self._rhs,
                                  self._pos, self._hk1, self._hk2, self._hnode, self._size, self._km,
                                  self._hscale[0], self._hscale[1], self._flat(self.goal))
            total += pops
            if done:
                break
            self._ensure(64)
        if not math.isfinite(self._rhs[s]):
            raise NoRouteError(f"goal unreachable: no passable connection from {self.start} to goal {self.goal}")
        flat = _trace(s, self._flat(self.goal), self._cost_flat, self._Wp, self._off, self._lens, self._g,
                      self._cost.size)
        if flat.size == 0:
            raise NoRouteError(f"goal unreachable from {self.start}: the search state is inconsistent")  # pragma: no cover
        rr, cc = np.divmod(flat, self._Wp)
        path = np.stack([rr - 1, cc - 1], axis=1).astype(np.int64)
        return PlanResult(path, float(self._rhs[s]), int(total))

    # --- internals ---------------------------------------------------------------------------
    def _flat(self, cell) -> int:
        return (int(cell[0]) + 1) * self._Wp + int(cell[1]) + 1

    def _check_cell(self, name: str, cell) -> None:
        H, W = self.shape
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < H and 0 <= c < W):
            raise InputError(f"{name} cell ({r}, {c}) is outside the {H}x{W} grid")
        if not np.isfinite(self._cost[r + 1, c + 1]):
            raise InputError(f"{name} cell ({r}, {c}) is impassable")

    def _ensure(self, extra: int) -> None:
        need = int(self._size[0]) + int(extra) + 16
        cap = self._hnode.size
        if need <= cap:
            return
        while cap < need:
            cap *= 2
        for name in ("_hk1", "_hk2", "_hnode"):
            old = getattr(self, name)
            new = np.empty(cap, dtype=old.dtype)
            new[:old.size] = old
            setattr(self, name, new)

    def _push_checked(self, nodes: np.ndarray) -> None:
        self._ensure(nodes.size)
        for u in nodes:
            _update_vertex(int(u), self._g, self._rhs, self._pos, self._hk1, self._hk2, self._hnode, self._size,
                           self._flat(self.start), self._km, self._Wp, self._hscale[0], self._hscale[1])


# --- numba kernels ---------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always", error_model="numpy")
def _h(a, b, Wp, sy, sx):
    dr = a // Wp - b // Wp
    dc = a % Wp - b % Wp
    return math.sqrt((dr * sy) ** 2 + (dc * sx) ** 2)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _edge(u, ur, d, cost, off, lens):
    """Cost of the move ``d`` from padded cell ``u`` in grid row ``ur`` (as astar's kernel computes it);
    inf if blocked."""
    v = u + off[d]
    cu = np.float64(cost[u])
    cv = cost[v]
    if not (cu < np.inf and cv < np.inf):
        return np.inf
    return lens[d, ur] * (cu + cv) * 0.5


@nb.njit(cache=True, inline="always", error_model="numpy")
def _less(a1, a2, b1, b2):
    return a1 < b1 or (a1 == b1 and a2 < b2)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _sift_up(i, hk1, hk2, hnode, pos):
    k1, k2, n = hk1[i], hk2[i], hnode[i]
    while i > 0:
        p = (i - 1) >> 1
        if _less(k1, k2, hk1[p], hk2[p]):
            hk1[i], hk2[i], hnode[i] = hk1[p], hk2[p], hnode[p]
            pos[hnode[i]] = i
            i = p
        else:
            break
    hk1[i], hk2[i], hnode[i] = k1, k2, n
    pos[n] = i


@nb.njit(cache=True, inline="always", error_model="numpy")
def _sift_down(i, hk1, hk2, hnode, pos, size):
    k1, k2, n = hk1[i], hk2[i], hnode[i]
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and _less(hk1[c + 1], hk2[c + 1], hk1[c], hk2[c]):
            c += 1
        if _less(hk1[c], hk2[c], k1, k2):
            hk1[i], hk2[i], hnode[i] = hk1[c], hk2[c], hnode[c]
            pos[hnode[i]] = i
            i = c
        else:
            break
    hk1[i], hk2[i], hnode[i] = k1, k2, n
    pos[n] = i


@nb.njit(cache=True, inline="always", error_model="numpy")
def _heap_remove(u, hk1, hk2, hnode, pos, sz):
    i = pos[u]
    pos[u] = -1
    last = sz[0] - 1
    sz[0] = last
    if i == last:
        return
    hk1[i], hk2[i], hnode[i] = hk1[last], hk2[last], hnode[last]
    pos[hnode[i]] = i
    if i > 0 and _less(hk1[i], hk2[i], hk1[(i - 1) >> 1], hk2[(i - 1) >> 1]):
        _sift_up(i, hk1, hk2, hnode, pos)
    else:
        _sift_down(i, hk1, hk2, hnode, pos, last)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _heap_set(u, k1, k2, hk1, hk2, hnode, pos, sz):
    i = pos[u]
    if i < 0:
        i = sz[0]
        sz[0] = i + 1
        hk1[i], hk2[i], hnode[i] = k1, k2, u
        pos[u] = i
        _sift_up(i, hk1, hk2, hnode, pos)
        return
    up = _less(k1, k2, hk1[i], hk2[i])
    hk1[i], hk2[i] = k1, k2
    if up:
        _sift_up(i, hk1, hk2, hnode, pos)
    else:
        _sift_down(i, hk1, hk2, hnode, pos, sz[0])


@nb.njit(cache=True, inline="always", error_model="numpy")
def _update_vertex(u, g, rhs, pos, hk1, hk2, hnode, sz, s, km, Wp, sy, sx):
    gu, ru = g[u], rhs[u]
    if gu != ru:
        m = gu if gu < ru else ru
        _heap_set(u, m + _h(s, u, Wp, sy, sx) + km, m, hk1, hk2, hnode, pos, sz)
    elif pos[u] >= 0:
        _heap_remove(u, hk1, hk2, hnode, pos, sz)


@nb.njit(cache=True, inline="always", error_model="numpy")
def _min_succ(u, cost, Wp, off, lens, g):
    best = np.inf
    ur = u // Wp - 1
    for d in range(8):
        w = _edge(u, ur, d, cost, off, lens)
        if w < np.inf:
            x = w + g[u + off[d]]
            if x < best:
                best = x
    return best


@nb.njit(cache=True, error_model="numpy")
def _reset_rhs(changed, t, mark, cost, Wp, off, lens, g, rhs, pos, hk1, hk2, hnode, sz, s, km, sy, sx):
    """Recompute ``rhs`` of the changed cells and their neighbours (each once: ``mark``) and queue them."""
    for i in range(changed.size):
        for d in range(9):
            u = changed[i] + (off[d] if d < 8 else 0)
            if mark[u]:
                continue
            mark[u] = 1
            if not (cost[u] < np.inf) and g[u] == np.inf and rhs[u] == np.inf and pos[u] < 0:
                continue  # padding or a wall cell that never had a cost-to-goal
            if u != t:
                rhs[u] = _min_succ(u, cost, Wp, off, lens, g)
            _update_vertex(u, g, rhs, pos, hk1, hk2, hnode, sz, s, km, Wp, sy, sx)
    for i in range(changed.size):
        for d in range(9):
            mark[changed[i] + (off[d] if d < 8 else 0)] = 0


@nb.njit(cache=True, error_model="numpy")
def _compute(s, cost, Wp, off, lens, g, rhs, pos, hk1, hk2, hnode, sz, km, sy, sx, t):
    """D* Lite's ComputeShortestPath; returns (done, pops). Stops early (done=False) when the heap
    could overflow; the caller grows it and calls again (the state is consistent between pops)."""
    cap = hnode.size
    pops = 0
    while sz[0] > 0:
        if sz[0] + 10 > cap:
            return False, pops
        gs, rs = g[s], rhs[s]
        ms = gs if gs < rs else rs
        ks1 = ms + km  # h(s, s) = 0
        u = hnode[0]
        k1, k2 = hk1[0], hk2[0]
        if not (_less(k1, k2, ks1, ms) or rs > gs):
            break
        pops += 1
        gu, ru = g[u], rhs[u]
        m = gu if gu < ru else ru
        n1 = m + _h(s, u, Wp, sy, sx) + km
        if _less(k1, k2, n1, m):
            _heap_set(u, n1, m, hk1, hk2, hnode, pos, sz)
        elif gu > ru:
            g[u] = ru
            _heap_remove(u, hk1, hk2, hnode, pos, sz)
            ur = u // Wp - 1
            for d in range(8):
                w = _edge(u, ur, d, cost, off, lens)
                if not (w < np.inf):
                    continue
                v = u + off[d]
                if v != t:
                    x = w + ru
                    if x < rhs[v]:
                        rhs[v] = x
                _update_vertex(v, g, rhs, pos, hk1, hk2, hnode, sz, s, km, Wp, sy, sx)
        else:
            g_old = gu
            g[u] = np.inf
            ur = u // Wp - 1
            for d in range(9):
                if d < 8:
                    w = _edge(u, ur, d, cost, off, lens)
                    if not (w < np.inf):
                        continue
                    v = u + off[d]
                    if rhs[v] == w + g_old and v != t:
                        rhs[v] = _min_succ(v, cost, Wp, off, lens, g)
                else:
                    v = u
                    if v != t:
                        rhs[v] = _min_succ(v, cost, Wp, off, lens, g)
                _update_vertex(v, g, rhs, pos, hk1, hk2, hnode, sz, s, km, Wp, sy, sx)
    return True, pops


@nb.njit(cache=True, error_model="numpy")
def _trace(s, t, cost, Wp, off, lens, g, n_max):
    out = np.empty(n_max, dtype=np.int64)
    u = s
    n = 0
    out[0] = u
    while u != t:
        best = np.inf
        nxt = -1
        ur = u // Wp - 1
        for d in range(8):
            w = _edge(u, ur, d, cost, off, lens)
            if w < np.inf:
                x = w + g[u + off[d]]
                if x < best:
                    best = x
                    nxt = u + off[d]
        if nxt < 0 or n + 1 >= n_max:
            return out[:0]
        u = nxt
        n += 1
        out[n] = u
    return out[:n + 1]
