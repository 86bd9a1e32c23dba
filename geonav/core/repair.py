"""A search that carries on after costs rise: the exact A* of :mod:`geonav.core.astar`, kept between rounds.

The lazy cost (:mod:`geonav.core.lazy`) searches a grid whose unclassified blocks cost a floor, then
classifies the blocks its route crossed and searches again: the costs of those blocks *rise* (never
fall) and nothing else changes. :class:`RepairableSearch` keeps the search's state between these
rounds and repairs it instead of starting over (a restart seeded from the still-valid search tree,
the bulk form of LPA*'s repair; Koenig, Likhachev & Furcy 2004):

* **What stays valid.** Every reached cell ``v`` has a cost ``g(v)`` and a parent; following parents
  gives the path ``g(v)`` was computed along. If no edge of that path changed, its cost is unchanged
  and ``g(v)`` is still the cost of a real path. Costs only rose, so the new least cost of ``v`` is at
  least the old one: ``g(v)`` keeps every property the search relies on. A cell whose path crosses a
  changed edge (an edge touching a changed cell, the middle cells of a knight move included) is
  *invalid*, and so is its whole subtree: one pass over the reached cells, following parent chains
  once each (memoised), finds them; they are reset to unreached.
* **What must be looked at again.** A label-correcting A* is exact as long as every cell with an
  edge that is not relaxed (``g(u) + w(u, v) < g(v)``) is in the queue, keyed by ``g + h`` with an
  admissible ``h``, and it stops only when the queue's lower bound reaches the goal's cost. The
  kernel tracks which cells were expanded at their current ``g`` (``closed``); the repaired queue
  holds every valid reached cell that is not closed (the old queue, the cells its bound pruned, the
  cells it dropped at the goal's old cost) and every valid cell next to an invalidated one. Expanded
  valid cells elsewhere had all their edges relaxed, and a relaxed edge stays relaxed when its cost
  rises. The coarse bound (:func:`geonav.core.bound.coarse_bound`) is recomputed from the new costs
  (it only tightens), and so is the certificate of an open window side. The result is the least cost
  of a fresh search on the new costs; only the invalidated part of the tree and the newly promising
  cells are searched again.
* **A larger window** (:meth:`RepairableSearch.grow`): the state is copied into it and the cells
  within the padding of the grown sides are queued again (their edges into the new cells were never
  relaxed), as :class:`geonav.core.astar.Frontier` does for a single search.

Costs that fall are accepted too (the cells next to them are queued again; every ``g`` stays the cost
of a real path or more), so the class is a general incremental search for batches of changes; for the
robot's many small local changes D* Lite (:mod:`geonav.core.dstar`) is the better tool.

State per window cell: ``g`` float64, parent uint8, ``closed`` and a scratch mark uint8, the padded
float32 cost: 15 bytes (the plain search's 13 plus two flags), plus 20 bytes per queue entry.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from geonav.core.astar import (DIRECTIONS_8, DIRECTIONS_16, PAD, SearchResult, _NO_PARENT, _Pool, _ST_EXPANDED,
                               _ST_USED, _astar_kernel, _heur, _per_row, _step_lengths, _trace)
from geonav.core.bound import NO_SEEDS, _finite_range, _rounded_down, block_search, prepare_grid, ring_for
from geonav.errors import InputError, NoRouteError

log = logging.getLogger(__name__)

__all__ = ["RepairableSearch", "RepairStats"]

_CHANGED, _VALID, _INVALID, _FELL = 1, 2, 4, 8


@dataclass
class RepairStats:
    """What the last :meth:`RepairableSearch.run` did: cells invalidated, queued again, expanded, seconds."""

    invalidated: int = 0
    bound_blocks: int = 0
    requeued: int = 0
    expanded: int = 0
    repair_s: float = 0.0
    bound_s: float = 0.0
    search_s: float = 0.0


class RepairableSearch:
    """Exact least-cost search between two cells whose state survives cost changes and window growth.

    Same cost model, bound and result as :func:`geonav.core.astar.search`; see the module docstring.

    Parameters
    ----------
    cost : ndarray, shape (H, W), float
        Cost per metre of the window; non-finite cells impassable; finite costs > 0.
    start, goal : (row, col)
        Cells of the window, both passable.
    dx_m, dy_m : float or ndarray of shape (H,)
        Per-row step lengths in metres.
    connectivity : {8, 16}
    bound_block_px : int
        Side of a search bound block (a power of two >= 2).
    c_floor : float, optional
        A lower bound of every cost outside the window *and of every cost a change may set* (the lazy
        floor); default: the smallest finite cost of ``cost``.
    step_floor_m : (dx, dy), optional
        Lower bounds of the step lengths outside the window.
    open_sides : (top, bottom, left, right)
        Sides beyond which the raster continues (see :func:`geonav.core.astar.search`).

    Examples
    --------
    >>> c = np.ones((5, 5), np.float32)
    >>> s = RepairableSearch(c, (0, 0), (4, 4))
    >>> round(s.run().cost, 4)
    5.6569
    >>> s.set_costs(1, 1, np.full((3, 3), 9.0, np.float32))  # the middle gets expensive
    >>> r = s.run(); round(r.cost, 4), s.stats.invalidated > 0
    (6.8284, True)
    """

    def __init__(self, cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int], *,
                 dx_m: np.ndarray | float = 1.0, dy_m: np.ndarray | float = 1.0, connectivity: int = 8,
                 bound_block_px: int = 2, c_floor: float | None = None,
                 step_floor_m: tuple[float, float] | None = None,
                 open_sides: tuple[bool, bool, bool, bool] = (False, False, False, False)) -> None:
        cost = np.asarray(cost)
        if cost.ndim != 2 or cost.size == 0:
            raise InputError(f"cost grid must be a non-empty 2-D array, got shape {cost.shape}")
        if connectivity not in (8, 16):
            raise InputError(f"connectivity {connectivity!r} is not supported; use 8 or 16")
        if bound_block_px < 2 or bound_block_px & (bound_block_px - 1):
            raise InputError(f"bound_block_px {bound_block_px!r} must be a power of two >= 2")
        if c_floor is not None and not (c_floor > 0 and math.isfinite(c_floor)):
            raise InputError(f"c_floor = {c_floor!r}; it must be a finite number > 0")
        self.connectivity = int(connectivity)
        self.k = int(bound_block_px)
        self.c_floor = None if c_floor is None else float(c_floor)
        self.step_floor_m = step_floor_m
        self.dirs = np.array(DIRECTIONS_16 if connectivity == 16 else DIRECTIONS_8, dtype=np.int64)
        self.stats = RepairStats()
        self.expanded_total = 0
        self.runs = 0
        self._setup(np.ascontiguousarray(cost, dtype=np.float32), dx_m, dy_m, open_sides)
        self.start, self.goal = self._cells(start, goal)
        H, W = self.shape
        n = self.padded.size
        self.g = np.full(n, np.inf, dtype=np.float64)
        self.parent = np.full(n, _NO_PARENT, dtype=np.uint8)
        self.closed = np.zeros(n, dtype=np.uint8)
        self.mark = np.zeros(n, dtype=np.uint8)
        self.pool = _Pool(max(1 << 16, 16 * (H + W)))
        self._fresh = True
        self._changed = False
        self._fell = False
        self._bound = None
        self._last_cost = 0.0

    # --- set-up -------------------------------------------------------------------------------------------
    def _setup(self, cost: np.ndarray, dx_m, dy_m, open_sides) -> None:
        H, W = cost.shape
        self.shape = (H, W)
        self.dx = _per_row(dx_m, H, "dx_m")
        self.dy = _per_row(dy_m, H, "dy_m")
        self.padded, _, c_lo, c_hi, n_ok = prepare_grid(cost, PAD, self.k)
        if n_ok == 0:
            raise NoRouteError("goal unreachable: every cell of the cost grid is impassable")
        if c_lo <= 0:
            raise InputError(f"cost grid has values <= 0 (smallest {c_lo:g}); A* needs a positive cost floor")
        if self.c_floor is not None and c_lo < self.c_floor:
            raise InputError(f"cost grid has values below c_floor {self.c_floor:g} (smallest {c_lo:g})")
        self.c_lo = min(c_lo, self.c_floor) if self.c_floor is not None else c_lo
        self.c_hi = c_hi
        self.open_sides = tuple(bool(v) for v in open_sides)
        self.lens = _step_lengths(self.dx, self.dy, self.dirs)
        dx_lo, dy_lo = float(self.dx.min()), float(self.dy.min())
        if self.step_floor_m is not None:
            dx_lo, dy_lo = min(dx_lo, float(self.step_floor_m[0])), min(dy_lo, float(self.step_floor_m[1]))
        self.dx_lo, self.dy_lo = dx_lo, dy_lo
        Wp = W + 2 * PAD
        self.Wp = Wp
        off = np.empty(len(self.dirs), np.int64)
        mid1 = np.zeros(len(self.dirs), np.int64)
        mid2 = np.zeros(len(self.dirs), np.int64)
        for d, (dr, dc) in enumerate(self.dirs):
            off[d] = dr * Wp + dc
            if d >= 8:
                if abs(dr) == 1:
                    mid1[d], mid2[d] = dc // 2, dr * Wp + dc // 2
                else:
                    mid1[d], mid2[d] = (dr // 2) * Wp, (dr // 2) * Wp + dc
        self._off, self._mid1, self._mid2 = off, mid1, mid2

    def _cells(self, start, goal):
        H, W = self.shape
        out = []
        for name, (r, c) in (("start", start), ("goal", goal)):
            r, c = int(r), int(c)
            if not (0 <= r < H and 0 <= c < W):
                raise InputError(f"{name} cell ({r}, {c}) is outside the {H}x{W} grid")
            if not np.isfinite(self.padded[r + PAD, c + PAD]):
                raise InputError(f"{name} cell ({r}, {c}) is impassable (cost {self.padded[r + PAD, c + PAD]})")
            out.append((r, c))
        return out[0], out[1]

    @property
    def state_bytes(self) -> int:
        return (self.g.nbytes + self.parent.nbytes + self.closed.nbytes + self.mark.nbytes + self.padded.nbytes
                + 20 * self.pool.cap)

    @property
    def cost(self) -> np.ndarray:
        """The costs searched now, ``(H, W)`` float32 (a view; ``inf`` impassable)."""
        H, W = self.shape
        return self.padded[PAD:PAD + H, PAD:PAD + W]

    # --- changes ------------------------------------------------------------------------------------------
    def set_costs(self, row: int, col: int, values: np.ndarray) -> int:
        """Set the costs of the rectangle whose top-left cell is ``(row, col)``; returns cells changed.

        ``values`` ``(h, w)``: cost per metre, non-finite impassable; finite values must stay
        ``>= c_floor`` (the bound and the certificate of open sides rely on it). The next :meth:`run`
        repairs the search (see the module docstring).
        """
        v = np.asarray(values, dtype=np.float32)
        H, W = self.shape
        r, c = int(row), int(col)
        if v.ndim != 2 or r < 0 or c < 0 or r + v.shape[0] > H or c + v.shape[1] > W:
            raise InputError(f"a {v.shape} cost rectangle at ({r}, {c}) does not fit the {H}x{W} search grid")
        v = np.where(np.isfinite(v), v, np.float32(np.inf))
        fin = v[np.isfinite(v)]
        if fin.size and (float(fin.min()) <= 0 or (self.c_floor is not None and float(fin.min()) < self.c_floor)):
            raise InputError(f"new costs go down to {float(fin.min()):g}, below the search's floor "
                             f"{self.c_floor if self.c_floor is not None else 0:g}")
        sl = (slice(PAD + r, PAD + r + v.shape[0]), slice(PAD + c, PAD + c + v.shape[1]))
        old = self.padded[sl]
        diff = old != v
        n = int(diff.sum())
        if n == 0:
            return 0
        for name, (rr, cc) in (("start", self.start), ("goal", self.goal)):
            if r <= rr < r + v.shape[0] and c <= cc < c + v.shape[1] and not np.isfinite(v[rr - r, cc - c]):
                raise InputError(f"the {name} cell ({rr}, {cc}) would become impassable")
        fell = diff & (v < old)
        m = self.mark.reshape(self.padded.shape)[sl]
        m[diff] |= _CHANGED
        if fell.any():
            m[fell] |= _FELL
            self._fell = True
        old[diff] = v[diff]
        if fin.size:
            self.c_hi = max(self.c_hi, float(fin.max()))
        self._changed = True
        return n

    def grow(self, cost: np.ndarray, at: tuple[int, int], *, dx_m, dy_m,
             open_sides: tuple[bool, bool, bool, bool]) -> None:
        """Continue in a larger window: ``cost`` ``(H2, W2)`` holds the current window at ``at``.

        The current window's costs there should be those of ``cost`` (where they differ, the new
        values count as changes). ``dx_m``/``dy_m`` are the larger window's rows (equal on the old ones).
        """
        ro, co = (int(v) for v in at)
        H1, W1 = self.shape
        cost = np.ascontiguousarray(cost, dtype=np.float32)
        H2, W2 = cost.shape
        if ro < 0 or co < 0 or ro + H1 > H2 or co + W1 > W2:
            raise InputError(f"grow: the {H1}x{W1} window at {(ro, co)} does not fit in {H2}x{W2}")
        dx2, dy2 = _per_row(dx_m, H2, "dx_m"), _per_row(dy_m, H2, "dy_m")
        if not (np.array_equal(dx2[ro:ro + H1], self.dx) and np.array_equal(dy2[ro:ro + H1], self.dy)):
            raise InputError("grow: the larger window's step lengths differ on the current window")
        P = PAD
        old_pad, Wp1 = self.padded, self.Wp
        old = [a.reshape(H1 + 2 * P, W1 + 2 * P)[P:P + H1, P:P + W1] for a in (self.g, self.parent, self.closed,
                                                                             self.mark)]
        old_cost = old_pad[P:P + H1, P:P + W1].copy()
        c_hi = self.c_hi
        self._setup(cost, dx2, dy2, open_sides)
        self.c_hi = max(self.c_hi, c_hi)
        n = self.padded.size
        g, parent = np.full(n, np.inf), np.full(n, _NO_PARENT, np.uint8)
        closed, mark = np.zeros(n, np.uint8), np.zeros(n, np.uint8)
        inner = (slice(P + ro, P + ro + H1), slice(P + co, P + co + W1))
        for new, o in zip((g, parent, closed, mark), old):
            new.reshape(H2 + 2 * P, W2 + 2 * P)[inner] = o
        c2 = closed.reshape(H2 + 2 * P, W2 + 2 * P)
        # cells within the padding of a grown side: their edges into the new cells were never relaxed
        if ro > 0:
            c2[P + ro:P + ro + P, :] = 0
        if ro + H1 < H2:
            c2[P + ro + H1 - P:P + ro + H1, :] = 0
        if co > 0:
            c2[:, P + co:P + co + P] = 0
        if co + W1 < W2:
            c2[:, P + co + W1 - P:P + co + W1] = 0
        self.g, self.parent, self.closed, self.mark = g, parent, closed, mark
        self._bound = None  # a new window: a new bound
        self.start = (self.start[0] + ro, self.start[1] + co)
        self.goal = (self.goal[0] + ro, self.goal[1] + co)
        # the old window's costs as the new window gives them: differences are changes
        new_inner = self.padded[inner]
        diff = ~((new_inner == old_cost) | (np.isinf(new_inner) & np.isinf(old_cost)))
        if diff.any():
            m = mark.reshape(H2 + 2 * P, W2 + 2 * P)[inner]
            m[diff] |= _CHANGED
            m[diff & (new_inner < old_cost)] |= _FELL
            self._changed = True

    # --- the search ---------------------------------------------------------------------------------------
    def run(self, *, eps: float = 1.0) -> SearchResult:
        """The least-cost route on the current costs (repairing the previous run's state).

        ``eps > 1``: a weighted A* run (a route costing at most ``eps`` times the least cost, found
        with fewer expansions); the state stays valid for an exact run after it.
        """
        if not eps >= 1.0:
            raise InputError(f"eps {eps!r} must be >= 1")
        import time
        st_ = self.stats = RepairStats()
        H, W = self.shape
        P, Wp = PAD, self.Wp
        s = (self.start[0] + P) * Wp + self.start[1] + P
        t = (self.goal[0] + P) * Wp + self.goal[1] + P
        t0 = time.perf_counter()
        d_lo = min(self.dx_lo, self.dy_lo)
        ring_b = 2 if self.connectivity == 16 else 1
        if self._bound is None or self._fell:
            self._bound = _Bound(self.padded, P, H, W, self.k, self.goal, d_lo, self.c_lo, ring_b, self.open_sides)
        elif self._changed:
            st_.bound_blocks = self._bound.update(self.padded)
        self._fell = False
        hblock = self._bound.h
        t1 = time.perf_counter()
        st_.bound_s = t1 - t0
        w_min = d_lo * self.c_lo
        w_max = float(self.lens.max()) * self.c_hi
        jump = w_max * 2.0 + self.k * d_lo * self.c_hi * ring_b
        open_arr = np.array(self.open_sides, dtype=np.bool_)
        shift = self.k.bit_length() - 1
        st = np.zeros(7, dtype=np.int64)
        border = np.full(1, np.inf)
        pool = self.pool
        if self._fresh:
            ring, width = _ring(jump, 0.0, w_min)
            head = np.full(ring, -1, dtype=np.int32)
            if self._changed:
                self.mark[:] = 0
        else:
            # the spread of the repaired queue's keys: up to the goal's previous cost
            span = float(self.g[t]) if np.isfinite(self.g[t]) else self._last_cost
            if self._changed:
                st_.invalidated = _invalidate(self.g, self.parent, self.mark, self.closed, self._off, self._mid1,
                                              self._mid2, s, _NO_PARENT)
            ring, width = _ring(jump, span, w_min)
            head = np.full(ring, -1, dtype=np.int32)
            need = _count_open(self.g, self.closed) + 2 * len(self.dirs) + 2
            if pool.cap < need:
                pool = self.pool = _Pool(max(2 * pool.cap, need))
            st_.requeued = _requeue(self.g, self.closed, H, W, P, t, hblock, shift, self.c_lo, self.dx_lo, self.dy_lo,
                                    self.goal[0], self.goal[1], width, ring, open_arr, head, pool.node, pool.next,
                                    pool.b, pool.g, st, border, float(eps))
            self.mark[:] = 0
        self._changed = False
        t2 = time.perf_counter()
        st_.repair_s = t2 - t1
        grown = 0
        while True:
            expanded = _astar_kernel(
                self.padded.ravel(), H, W, P, s, t, self.dirs, self.lens, hblock, shift, self.c_lo, self.dx_lo,
                self.dy_lo, self.goal[0], self.goal[1], width, ring, open_arr, self.g, self.parent, head, pool.node,
                pool.next, pool.b, pool.g, st, border, self.closed, True, float(eps))
            if expanded >= 0:
                break
            pool.grow(int(st[_ST_USED]))
            grown += 1
        self._fresh = False
        st_.expanded = int(st[_ST_EXPANDED])
        st_.search_s = time.perf_counter() - t2
        self.expanded_total += st_.expanded
        self.runs += 1
        border_f = float(border[0])
        state = self.state_bytes + ring * 4 + hblock.nbytes
        if not math.isfinite(self.g[t]):
            if math.isfinite(border_f):
                return SearchResult(np.empty((0, 2), np.int64), math.inf, st_.expanded, False, state, grown)
            raise NoRouteError(f"goal unreachable: no passable connection from start {self.start} to goal {self.goal}")
        flat = _trace(self.parent, self.dirs, s, t, Wp)
        rr, cc = np.divmod(flat, Wp)
        path = np.stack([rr - P, cc - P], axis=1).astype(np.int64)
        total = float(self.g[t])
        self._last_cost = total
        return SearchResult(path, total, st_.expanded, bool(border_f >= total * (1 - 1e-12)), state, grown)


def _ring(jump: float, span: float, w_min: float) -> tuple[int, float]:
    """Bucket ring size and width: buckets of the smallest edge cost, enough of them for a step's jump
    and for the spread of a repaired queue's keys (entries beyond the ring are parked, so any size is exact)."""
    need = max(jump, span) / w_min + 4
    ring = 1 << max(4, int(math.ceil(math.log2(need))))
    width = w_min
    if ring > (1 << 22):
        ring = 1 << 22
        width = max(jump / (ring - 4), w_min)
    return ring, width


@nb.njit(cache=True)
def _block_minima(padded, P, H, W, k):
    hb, wb = (H + k - 1) // k, (W + k - 1) // k
    bmin = np.full((hb, wb), np.inf, dtype=np.float32)
    for r in range(H):
        br = r // k
        for c in range(W):
            v = padded[r + P, c + P]
            bc = c // k
            if v < bmin[br, bc]:
                bmin[br, bc] = v
    return bmin


@nb.njit(cache=True)
def _count_open(g, closed):
    n = 0
    for u in range(g.shape[0]):
        if closed[u] == 0 and g[u] < np.inf:
            n += 1
    return n


@nb.njit(cache=True)
def _invalidate(g, parent, mark, closed, off, mid1, mid2, s, no_parent):
    """Reset every reached cell whose parent chain crosses a changed edge (see the module docstring);
    mark the valid reached cells next to them as not closed. Returns the number reset."""
    n = g.shape[0]
    nd = off.shape[0]
    stack = np.empty(1024, dtype=np.int64)
    mark[s] |= 2
    for u in range(n):
        if not (g[u] < np.inf) or (mark[u] & 6) != 0:
            continue
        top = 0
        x = u
        bad = False
        while True:
            m = mark[x]
            if m & 2:
                break
            if m & 4:
                bad = True
                break
            d = parent[x]
            if top == stack.shape[0]:
                bigger = np.empty(2 * top, dtype=np.int64)
                bigger[:top] = stack
                stack = bigger
            stack[top] = x
            top += 1
            if d == no_parent:  # a reached cell without a parent (only the start has none): distrust it
                bad = True
                break
            p = x - off[d]
            ch = (mark[p] | m) & 1
            if d >= 8:
                ch |= (mark[p + mid1[d]] | mark[p + mid2[d]]) & 1
            if ch:
                bad = True
                break
            x = p
        flag = 4 if bad else 2
        for i in range(top):
            mark[stack[i]] |= flag
    count = 0
    for v in range(n):
        if mark[v] & 4:
            g[v] = np.inf
            parent[v] = no_parent
            closed[v] = 0
            count += 1
    for v in range(n):
        m = mark[v]
        if (m & 4) or (m & 8):  # invalidated, or its cost fell: its neighbours' edges into it are not relaxed
            if m & 8:
                closed[v] = 0
            for d in range(nd):
                u = v + off[d]
                if 0 <= u < n and g[u] < np.inf and (mark[u] & 4) == 0:
                    closed[u] = 0
    return count


@nb.njit(cache=True)
def _requeue(g, closed, H, W, P, t, hblock, shift, c_lo, dx_lo, dy_lo, gr, gc, width, ring, open_sides,
             head, p_node, p_next, p_b, p_g, st, border, eps):
    """The repaired queue: every reached cell that is not closed, keyed by ``g + h``; and the open
    sides' certificate over every reached cell on them. Leaves the kernel's state in ``st``."""
    Wp = W + 2 * P
    c_lo2 = c_lo * c_lo
    inv_w = 1.0 / width
    used = 0
    gt = g[(gr + P) * Wp + gc + P]
    border_f = np.inf
    top, bottom, left, right = open_sides[0], open_sides[1], open_sides[2], open_sides[3]
    for r in range(H):
        on_row_side = (top and r == 0) or (bottom and r == H - 1)
        for c in range(W):
            u = (r + P) * Wp + c + P
            gu = g[u]
            if not (gu < np.inf):
                continue
            hu = _heur(r, c, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc)
            if on_row_side or (left and c == 0) or (right and c == W - 1):
                if gu + hu < border_f:
                    border_f = gu + hu
            if closed[u] != 0:
                continue
            fv = gu + eps * hu
            if fv >= gt or not (fv < np.inf):
                continue  # useless now; stays not closed, so a later repair looks at it again
            p_node[used] = u
            p_g[used] = gu
            p_b[used] = int(fv * inv_w)
            used += 1
    cur = 1 << 62
    for e in range(used):
        if p_b[e] < cur:
            cur = p_b[e]
    mask = ring - 1
    for e in range(used):
        b = p_b[e]
        sb = b if b - cur < ring - 1 else cur + ring - 1
        p_next[e] = head[sb & mask]
        head[sb & mask] = e
    st[0] = cur if used > 0 else 0
    st[1] = used
    st[2] = used
    st[3] = -1
    st[4] = 0
    st[5] = 1
    border[0] = border_f
    return used


class _Bound:
    """The coarse lower bound of :func:`geonav.core.bound.coarse_bound`, kept with its block tree so that
    rising costs repair it (the subtree of the blocks whose weight rose is searched again) instead of
    a whole new Dijkstra over the blocks. Same values as ``coarse_bound`` on the current costs."""

    def __init__(self, padded, P, H, W, k, goal, d_lo, c_lo, ring, open_sides):
        from geonav.core.bound import _dilated
        self.P, self.H, self.W, self.k, self.ring = P, H, W, k, ring
        self.open_sides = tuple(bool(v) for v in open_sides)
        c32 = np.float32(c_lo)
        if float(c32) > c_lo:
            c32 = np.nextafter(c32, np.float32(0))
        self.c32 = c32
        self._dilated = _dilated
        self.scale = float(k * d_lo)
        self.diag = (k + math.sqrt(2) - 1) / k if ring == 1 else math.hypot(k, 1) / k
        self.gb = (goal[0] // k + 1, goal[1] // k + 1)
        self.w = self._weights(padded)
        hb, wb = self.w.shape
        lo, hi = _finite_range(self.w)
        self.width = lo * self.scale if hi >= lo else 1.0
        self.dist = np.full(hb * wb, np.inf)
        self.par = np.full(hb * wb, 255, dtype=np.uint8)
        self.cap = max(1 << 14, 64 * (hb + wb))
        self._full(self.w)
        self.h = _rounded_down(self.dist).reshape(hb, wb)

    def _weights(self, padded):
        t, b, l, r = self.open_sides
        bmin = _block_minima(padded, self.P, self.H, self.W, self.k)
        return self._dilated(bmin, self.c32, t, b, l, r, int(self.ring))

    def update(self, padded) -> int:
        """Repair after costs rose (never fell); returns the blocks searched again."""
        w = self._weights(padded)
        hb, wb = w.shape
        changed = np.flatnonzero((w != self.w).ravel())
        self.w = w
        if changed.size == 0:
            return 0
        seeds = _tree_invalidate(w.ravel(), self.scale, hb, wb, self.gb[0], self.gb[1], self.dist, self.par, changed,
                                 self.diag)
        self.cap = max(self.cap, 2 * int(seeds.size) + 64 * (hb + wb))
        if not block_search(w.ravel(), self.scale, hb, wb, self.gb[0], self.gb[1], self.width,
                            ring_for(w, self.scale, self.diag, self.width), self.dist, self.cap, self.diag, self.par,
                            seeds):
            # The queue's pool ran out mid-way: blocks relaxed but not yet settled hold distances that are
            # too high and look valid, so no repair from there is exact. Search the blocks again from the
            # goal with a larger pool.
            self._full(w)
        self.h = _rounded_down(self.dist).reshape(hb, wb)
        return int(seeds.size)

    def _full(self, w) -> None:
        hb, wb = w.shape
        while True:
            self.dist[:] = np.inf
            self.par[:] = 255
            if block_search(w.ravel(), self.scale, hb, wb, self.gb[0], self.gb[1], self.width,
                            ring_for(w, self.scale, self.diag, self.width), self.dist, self.cap, self.diag, self.par,
                            NO_SEEDS):
                return
            self.cap *= 4


@nb.njit(cache=True)
def _tree_invalidate(w, scale, hb, wb, gr, gc, dist, par, changed, diag):
    """Reset the blocks whose shortest walk to the goal uses a changed block (a changed block's own
    distance includes its weight); return them (the repair's seeds). Sources (3 x 3 around the goal)
    stay at 0."""
    n = hb * wb
    mark = np.zeros(n, dtype=np.uint8)  # 1 changed, 2 valid, 4 invalid
    for i in range(changed.shape[0]):
        mark[changed[i]] = 1
    stack = np.empty(1024, dtype=np.int64)
    out = np.empty(1024, dtype=np.int64)
    n_out = 0
    for u in range(n):
        if not (dist[u] < np.inf) or (mark[u] & 6) != 0:
            continue
        top = 0
        x = u
        bad = False
        while True:
            m = mark[x]
            if m & 2:
                break
            if m & 4:
                bad = True
                break
            if top == stack.shape[0]:
                bigger = np.empty(2 * top, dtype=np.int64)
                bigger[:top] = stack
                stack = bigger
            stack[top] = x
            top += 1
            d = par[x]
            if d == 255:  # a source (or unreached): valid unless... sources never change
                break
            if m & 1:
                bad = True
                break
            a = d // 3 - 1
            b = d % 3 - 1
            x = x + a * wb + b
        flag = 4 if bad else 2
        for i in range(top):
            mark[stack[i]] |= flag
    for v in range(n):
        if mark[v] & 4:
            dist[v] = np.inf
            par[v] = 255
            if n_out == out.shape[0]:
                bigger = np.empty(2 * n_out, dtype=np.int64)
                bigger[:n_out] = out
                out = bigger
            out[n_out] = v
            n_out += 1
    return out[:n_out].copy()
