"""Exact least-cost grid search: A* with a coarse-grid lower bound and a bucket queue (numba).

Cost model (the metric of scikit-image's ``MCP_Geometric``): the edge between 8-neighbours ``u, v``
costs ``step_m * (c_u + c_v) / 2``, where ``step_m`` is the step length in metres (``dx``, ``dy`` or
``sqrt(dx² + dy²)``). Between rows, ``dx`` is the mean of the spanned rows' ``dx`` and ``dy`` the
centre-to-centre distance (``dy_r/2 + dy_r'/2``); this is how geographic rasters, whose ``dx``
shrinks with latitude, are handled. With ``connectivity=16`` knight moves ``(±1, ±2)`` and ``(±2, ±1)``
are added; the straight segment of a knight move crosses exactly four cells, a quarter of its
length in each, so it costs ``step_m * (c_u + c_a + c_b + c_v) / 4`` (the line integral of the
piecewise-constant cost field, as the 8-neighbour rule is) and is blocked if any of the four is.

Non-finite costs (``inf``, ``NaN``) are impassable. Costs must be > 0.

The search is exact. Its heuristic is the larger of ``c_lo × straight-line metres`` and a coarse
lower bound ``H``: the grid is cut into ``k × k`` blocks (``k = 2`` by default); ``m'`` is the minimum
cost over each block and its 8 neighbour blocks (two rings for 16-connectivity). Cut any path into
segments that each end at the first cell ``k`` pixels away (Chebyshev) from their first cell: every
cell of a segment lies in the 3×3 blocks around the segment's first block, so the segment costs at
least ``d · m' · k`` (``d``: the shortest pixel side), and consecutive segment starts lie in
8-neighbouring blocks. When the next start is in a *diagonal* block the segment also moved at least
one pixel along its minor axis, so it costs at least ``d · m' · oct(k, 1)`` (``k + √2 - 1``; with
knight moves the Euclidean ``√(k² + 1)``). ``H(block)``, a Dijkstra over blocks from the blocks next to
the goal with these step costs, is therefore a lower bound of the true cost-to-go. It is admissible
but not consistent, so the search re-opens nodes whose cost improves (label-correcting) and stops
only when the queue's lower bound reaches the goal's cost: the result is the optimum. The queue is a
ring of buckets of width ``d · c_lo`` (the smallest edge cost), so a push and a pop are O(1).

State per window pixel: ``g`` float64 (8 bytes) + parent direction uint8 (1 byte) + a padded float32
copy of the cost (4 bytes; none for a :func:`cost_buffer`) = 13 bytes; the queue holds 20-byte entries for the frontier only.
"""
from __future__ import annotations

import logging
import math
import weakref
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from geonav.core.bound import coarse_bound, prepare_grid
from geonav.core.prefetch import prefetch, prefetch_write
from geonav.errors import InputError, NoRouteError

log = logging.getLogger(__name__)

__all__ = ["SearchResult", "Frontier", "search", "cost_buffer", "warm_up", "DIRECTIONS_8", "DIRECTIONS_16"]

#: (drow, dcol) of the moves; the index is the parent-direction code.
DIRECTIONS_8 = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
DIRECTIONS_16 = DIRECTIONS_8 + ((1, 2), (2, 1), (2, -1), (1, -2), (-1, -2), (-2, -1), (-2, 1), (-1, 2))
_NO_PARENT = 255
#: the kernel's ``closed`` argument when it need not track expanded nodes
_NO_CLOSED = np.zeros(1, dtype=np.uint8)
#: Impassable cells around the search's grid (room for knight moves without bounds checks).
PAD = 2


def cost_buffer(height: int, width: int) -> np.ndarray:
    """A ``(height, width)`` float32 array that :func:`search` uses as it is, without its padded copy.

    It is a view of an ``inf``-filled buffer with the search's padding around it: fill it (e.g. read a
    raster window straight into it) and pass it as ``cost``. The search writes ``inf`` over its
    non-finite cells and owns the padding; any other array is copied into a padded one first (its
    ``4 (H + 4) (W + 4)`` bytes of fresh memory are what this saves).

    >>> c = cost_buffer(3, 4); c[:] = 1.0
    >>> search(c, (0, 0), (2, 3)).cost
    4.414213562373095
    """
    buf = np.full((int(height) + 2 * PAD, int(width) + 2 * PAD), np.inf, dtype=np.float32)
    _BUFFERS[id(buf)] = buf
    return buf[PAD:PAD + int(height), PAD:PAD + int(width)]


_BUFFERS: "weakref.WeakValueDictionary[int, np.ndarray]" = weakref.WeakValueDictionary()


def _padded_base(cost: np.ndarray) -> np.ndarray | None:
    """The padded buffer whose interior ``cost`` is, if it came from :func:`cost_buffer`, else None
    (never another array's: the search writes into the buffer)."""
    b = cost.base
    if not isinstance(b, np.ndarray) or _BUFFERS.get(id(b)) is not b or cost.dtype != np.float32:
        return None
    H, W = cost.shape
    if b.shape != (H + 2 * PAD, W + 2 * PAD) or cost.strides != b.strides:
        return None
    if cost.__array_interface__["data"][0] - b.__array_interface__["data"][0] != (PAD * b.shape[1] + PAD) * 4:
        return None
    b[:PAD] = b[-PAD:] = np.inf
    b[:, :PAD] = b[:, -PAD:] = np.inf
    return b


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`search`.

    path : ndarray of int64, shape (n, 2) — ``(row, col)`` from start to goal (empty when not reached).
    cost : float — sum of edge costs along ``path`` (cost-per-metre × metres); ``inf`` when not reached.
    expanded : int — node expansions (re-openings included).
    certified : bool — no cheaper route can leave the window through an ``open_sides`` border.
    state_bytes : int — peak bytes of search state (``g``, parents, queue).
    queue_grown : int — times the queue's entry pool was grown in place (the search never restarts).
    resumed : bool — the search continued a previous one's :class:`Frontier` (``resume=``).
    frontier : Frontier or None — what a continuation in a larger window needs (``keep_frontier=True``).
    """

    path: np.ndarray
    cost: float
    expanded: int
    certified: bool
    state_bytes: int
    queue_grown: int = 0
    resumed: bool = False
    frontier: "Frontier | None" = field(default=None, repr=False, compare=False)

    @property
    def reached(self) -> bool:
        return self.path.shape[0] > 0


@dataclass(frozen=True, eq=False)
class Frontier:
    """A finished search's state, to continue it in a larger window of the same raster (``resume=``).

    Every node the search reached keeps its cost ``g`` and parent; the queue's live entries are
    re-keyed with the larger window's bound, and the nodes on the window's sides that the larger
    window extends are queued again so that their edges into the new cells are relaxed. Because every
    ``g`` is the cost of a real path inside the smaller window (so also inside the larger one) and
    both windows' bounds are admissible for the whole raster, the continued search is as exact as a
    fresh one in the larger window (see :func:`search`); it only does not repeat the work.
    """

    shape: tuple[int, int]
    P: int
    connectivity: int
    start: tuple[int, int]
    goal: tuple[int, int]
    padded: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    g: np.ndarray
    parent: np.ndarray
    head: np.ndarray
    node: np.ndarray
    next: np.ndarray
    pg: np.ndarray
    used: int
    expanded: int


def search(cost: np.ndarray, start: tuple[int, int], goal: tuple[int, int], *,
           dx_m: np.ndarray | float = 1.0, dy_m: np.ndarray | float = 1.0, connectivity: int = 8,
           bound_block_px: int = 2, c_floor: float | None = None, step_floor_m: tuple[float, float] | None = None,
           open_sides: tuple[bool, bool, bool, bool] = (False, False, False, False),
           queue_entries: int | None = None, keep_frontier: bool = False, resume: Frontier | None = None,
           resume_at: tuple[int, int] = (0, 0)) -> SearchResult:
    """Least-cost route between two cells of a cost grid (exact; see the module docstring).

    Parameters
    ----------
    cost : ndarray, shape (H, W), float
        Cost per metre; ``inf``/``NaN`` cells are impassable. Finite costs must be > 0.
    start, goal : (row, col)
        Cells in the grid; both must be passable.
    dx_m, dy_m : float or ndarray of shape (H,)
        East-west / north-south length in metres of one pixel step, per row.
    connectivity : {8, 16}
        8 neighbours, or 8 plus the 8 knight moves.
    bound_block_px : int
        Side ``k`` of a *search bound block*: the cells of the coarse lower bound (a power of two; 2 is the tightest, larger is cheaper).
    c_floor : float, optional
        A lower bound of the cost outside this grid, used only with ``open_sides`` (the grid is a
        window of a larger raster). Default: the smallest finite cost in ``cost``.
    step_floor_m : (dx, dy), optional
        Lower bounds of the pixel step lengths outside this grid (a window of a geographic raster has
        smaller ``dx`` nearer the pole). Default: the smallest of ``dx_m`` / ``dy_m``.
    open_sides : (top, bottom, left, right)
        Sides of the grid beyond which the raster continues. A route that could be cheaper by leaving
        the window through such a side leaves ``certified=False``: read a larger window and retry.
    queue_entries : int, optional
        Initial capacity of the queue's entry pool (default ``max(65536, 16 (H + W))``). A full pool is
        grown ×4 in place and the search carries on (it is never restarted), so this only trades a
        few copies against memory.
    keep_frontier : bool
        Return the search's state in ``SearchResult.frontier`` (about 13 bytes per grid cell kept alive),
        for a ``resume`` in a larger window when the result is not ``certified``.
    resume : Frontier, optional
        Continue that search (the same start and goal, a smaller window of the same raster) instead of
        starting afresh: the result is the same least cost, and the work already done is not repeated.
        Where the two grids' costs or step lengths differ on the smaller window, the search starts
        afresh instead (``resumed=False``): a continuation is exact only on identical edge costs.
    resume_at : (row, col)
        Where the resumed search's grid cell ``(0, 0)`` lies in this grid.

    Returns
    -------
    SearchResult

    Raises
    ------
    InputError
        Bad shapes, non-positive costs, a start or goal outside the grid or on an impassable cell.
    NoRouteError
        The goal is unreachable and no open side was touched.
    """
    cost = np.asarray(cost)
    if cost.ndim != 2 or cost.size == 0:
        raise InputError(f"cost grid must be a non-empty 2-D array, got shape {cost.shape}")
    base = _padded_base(cost)
    if base is None:
        cost = np.ascontiguousarray(cost, dtype=np.float32)
    H, W = cost.shape
    if connectivity not in (8, 16):
        raise InputError(f"connectivity {connectivity!r} is not supported; use 8 or 16")
    if bound_block_px < 2 or bound_block_px & (bound_block_px - 1):
        raise InputError(f"bound_block_px {bound_block_px!r} must be a power of two >= 2")
    dx = _per_row(dx_m, H, "dx_m")
    dy = _per_row(dy_m, H, "dy_m")
    P = PAD
    padded, bmin, c_lo, c_hi, n_ok = prepare_grid(cost, P, bound_block_px, padded=base)
    if n_ok == 0:
        raise NoRouteError("goal unreachable: every cell of the cost grid is impassable")
    if c_lo <= 0:
        raise InputError(f"cost grid has values <= 0 (smallest {c_lo:g}); A* needs a positive cost floor, "
                         "raise it (e.g. the profile's c_min) or mark the cells as nodata")
    if c_floor is not None:
        if not (c_floor > 0 and math.isfinite(c_floor)):
            raise InputError(f"c_floor = {c_floor!r}; it must be a finite number > 0")
        c_lo = min(c_lo, float(c_floor))
    for name, (r, c) in (("start", start), ("goal", goal)):
        if not (0 <= r < H and 0 <= c < W):
            raise InputError(f"{name} cell ({r}, {c}) is outside the {H}x{W} grid")
        if not np.isfinite(cost[r, c]):
            raise InputError(f"{name} cell ({r}, {c}) is impassable (cost {cost[r, c]})")
    dirs = np.array(DIRECTIONS_16 if connectivity == 16 else DIRECTIONS_8, dtype=np.int64)
    lens = _step_lengths(dx, dy, dirs)
    dx_lo, dy_lo = float(dx.min()), float(dy.min())
    if step_floor_m is not None:
        dx_lo, dy_lo = min(dx_lo, float(step_floor_m[0])), min(dy_lo, float(step_floor_m[1]))
    d_lo = min(dx_lo, dy_lo)
    hblock = coarse_bound(bmin, goal, bound_block_px, d_lo, c_lo, ring=2 if connectivity == 16 else 1,
                           open_sides=open_sides)
    w_min = d_lo * c_lo
    w_max = float(lens.max()) * c_hi
    jump = w_max * 2.0 + bound_block_px * d_lo * c_hi * (2 if connectivity == 16 else 1)
    ring = 1 << max(4, int(math.ceil(math.log2(jump / w_min + 4))))
    width = w_min
    if ring > (1 << 22):  # extreme cost ratios: wider buckets (still exact, more re-openings)
        ring = 1 << 22
        width = jump / (ring - 4)
    Wp = W + 2 * P
    s = (start[0] + P) * Wp + start[1] + P
    t = (goal[0] + P) * Wp + goal[1] + P
    open_arr = np.array(open_sides, dtype=np.bool_)
    g = np.full(padded.size, np.inf, dtype=np.float64)
    parent = np.full(padded.size, _NO_PARENT, dtype=np.uint8)
    cap = max(1 << 16, 16 * (H + W)) if queue_entries is None else max(int(queue_entries), 2 * len(dirs) + 2)
    head = np.full(ring, -1, dtype=np.int32)
    st = np.zeros(_ST_LEN, dtype=np.int64)
    border = np.full(1, np.inf)
    resumed = resume is not None and _can_resume(resume, padded, dx, dy, P, connectivity, start, goal, resume_at)
    if resumed:
        h1, w1 = resume.shape
        cap = max(cap, resume.used + 4 * P * (h1 + w1) + 2 * len(dirs) + 2)
    pool = _Pool(cap)
    if resumed:
        ro, co = map(int, resume_at)
        h1, w1 = resume.shape
        g2 = g.reshape(H + 2 * P, Wp)
        g2[P + ro:P + ro + h1, P + co:P + co + w1] = resume.g.reshape(h1 + 2 * P, w1 + 2 * P)[P:P + h1, P:P + w1]
        p2 = parent.reshape(H + 2 * P, Wp)
        p2[P + ro:P + ro + h1, P + co:P + co + w1] = resume.parent.reshape(h1 + 2 * P, w1 + 2 * P)[P:P + h1, P:P + w1]
        grow = np.array((ro > 0, ro + h1 < H, co > 0, co + w1 < W), dtype=np.bool_)
        _reseed(resume.g, h1, w1, resume.head, resume.node, resume.next, resume.pg, g, H, W, P, ro, co, t, grow,
                open_arr, hblock, bound_block_px.bit_length() - 1, c_lo, dx_lo, dy_lo, goal[0], goal[1], width, ring,
                head, pool.node, pool.next, pool.b, pool.g, st, border)
        st[_ST_EXPANDED] = resume.expanded
    elif resume is not None:
        log.debug("search: the larger window's costs or step lengths differ on the smaller one; starting afresh")
    grown = 0
    while True:  # one search; a full entry pool is grown in place and the search resumes where it stopped
        expanded = _astar_kernel(
            padded.ravel(), H, W, P, s, t, dirs, lens, hblock, bound_block_px.bit_length() - 1,
            c_lo, dx_lo, dy_lo, goal[0], goal[1], width, ring, open_arr, g, parent,
            head, pool.node, pool.next, pool.b, pool.g, st, border, _NO_CLOSED, False, 1.0)
        if expanded >= 0:
            break
        pool.grow(int(st[_ST_USED]))
        grown += 1
        log.debug("search queue full; grown in place to %d entries", pool.cap)
    border_f, pool_peak = float(border[0]), int(st[_ST_USED])
    state_bytes = g.nbytes + parent.nbytes + padded.nbytes + ring * 4 + pool_peak * 20 + hblock.nbytes
    frontier = None
    if keep_frontier:
        frontier = Frontier((H, W), P, connectivity, tuple(map(int, start)), tuple(map(int, goal)), padded, dx, dy,
                            g, parent, head, pool.node, pool.next, pool.g, pool_peak, int(expanded))
    if not math.isfinite(g[t]):
        if math.isfinite(border_f):
            return SearchResult(np.empty((0, 2), np.int64), math.inf, int(expanded), False, state_bytes, grown,
                                resumed, frontier)
        raise NoRouteError(f"goal unreachable: no passable connection from start {tuple(start)} to goal {tuple(goal)}")
    flat = _trace(parent, dirs, s, t, Wp)
    rr, cc = np.divmod(flat, Wp)
    path = np.stack([rr - P, cc - P], axis=1).astype(np.int64)
    total = float(g[t])
    return SearchResult(path, total, int(expanded), bool(border_f >= total * (1 - 1e-12)), state_bytes, grown,
                        resumed, frontier)


def _can_resume(fr: Frontier, padded: np.ndarray, dx: np.ndarray, dy: np.ndarray, P: int, connectivity: int,
                start, goal, at) -> bool:
    """Whether ``fr`` lies inside this grid at ``at`` with the same ends and identical edge costs."""
    ro, co = map(int, at)
    h1, w1 = fr.shape
    H, W = padded.shape[0] - 2 * P, padded.shape[1] - 2 * P
    if fr.P != P or fr.connectivity != connectivity or not (0 <= ro and 0 <= co and ro + h1 <= H and co + w1 <= W):
        raise InputError(f"resume: the previous {h1}x{w1} grid at {(ro, co)} does not fit in this {H}x{W} grid "
                         f"with the same connectivity")
    if (fr.start[0] + ro, fr.start[1] + co) != tuple(start) or (fr.goal[0] + ro, fr.goal[1] + co) != tuple(goal):
        raise InputError("resume: the start and goal must be the previous search's, moved by `resume_at`")
    if not (np.array_equal(fr.dx, dx[ro:ro + h1]) and np.array_equal(fr.dy, dy[ro:ro + h1])):
        return False
    old = fr.padded.reshape(h1 + 2 * P, w1 + 2 * P)[P:P + h1, P:P + w1]
    return bool(np.array_equal(old, padded[P + ro:P + ro + h1, P + co:P + co + w1]))


@nb.njit(cache=True, inline="always")
def _seed(v, gv, t, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc, inv_w, g, Wp2, P, p_node, p_b, p_g, used):
    """Queue node ``v`` (padded index of the new grid) with cost ``gv`` unless its bound proves it useless."""
    vr = v // Wp2 - P
    vc = v % Wp2 - P
    fv = gv + _heur(vr, vc, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc)
    if fv >= g[t] or not (fv < np.inf):
        return used
    p_node[used] = v
    p_g[used] = gv
    p_b[used] = int(fv * inv_w)
    return used + 1


@nb.njit(cache=True, inline="always")
def _side_min(g1, r0, r1, c0, c1, Wp1, P, shift_r, shift_c, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc, best):
    """Smallest ``g + bound`` over previous cells rows ``r0..r1``, columns ``c0..c1-1`` (a new open side)."""
    for r in range(r0, r1 + 1):
        for c in range(c0, c1):
            u = (r + P) * Wp1 + c + P
            if g1[u] < np.inf:
                fv = g1[u] + _heur(r + shift_r, c + shift_c, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc)
                if fv < best:
                    best = fv
    return best


@nb.njit(cache=True, error_model="numpy")
def _reseed(g1, H1, W1, head1, n1, x1, gg1, g, H2, W2, P, ro, co, t, grow, open2, hblock, shift, c_lo, dx_lo,
            dy_lo, gr, gc, width, ring, head, p_node, p_next, p_b, p_g, st, border):
    """The queue of a search continued in a larger grid (see :class:`Frontier`).

    Queues (1) the previous queue's live entries (``g`` unchanged since they were pushed: not expanded
    at that cost) and (2) the previous grid's outer ``P`` rings on the sides the new grid extends (their
    edges into the new cells were never relaxed), all keyed by the new grid's bound. Nodes the previous
    search expanded elsewhere have every edge relaxed already; nodes it did not queue because their
    (admissible) bound reached the goal's cost stay useless, since that cost only falls. Also takes the
    border minimum over previous nodes that lie on the new grid's open sides.
    """
    Wp1 = W1 + 2 * P
    Wp2 = W2 + 2 * P
    c_lo2 = c_lo * c_lo
    inv_w = 1.0 / width
    used = 0
    for slot in range(head1.shape[0]):
        e = head1[slot]
        while e != -1:
            u = n1[e]
            if gg1[e] == g1[u]:
                r = u // Wp1 - P
                c = u % Wp1 - P
                v = (r + ro + P) * Wp2 + c + co + P
                used = _seed(v, gg1[e], t, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc, inv_w, g, Wp2, P,
                             p_node, p_b, p_g, used)
            e = x1[e]
    for r in range(H1):
        if (grow[0] and r < P) or (grow[1] and r >= H1 - P):
            lo_end, hi_start = W1, W1  # the whole row
        else:
            lo_end = min(P, W1) if grow[2] else 0
            hi_start = max(W1 - P, lo_end) if grow[3] else W1
        for part in range(2):
            for c in range(0, lo_end) if part == 0 else range(hi_start, W1):
                u = (r + P) * Wp1 + c + P
                if g1[u] < np.inf:
                    v = (r + ro + P) * Wp2 + c + co + P
                    used = _seed(v, g1[u], t, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc, inv_w, g, Wp2, P,
                                 p_node, p_b, p_g, used)
    border_f = np.inf
    if open2[0] and ro == 0:
        border_f = _side_min(g1, 0, 0, 0, W1, Wp1, P, ro, co, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc, border_f)
    if open2[1] and ro + H1 == H2:
        border_f = _side_min(g1, H1 - 1, H1 - 1, 0, W1, Wp1, P, ro, co, hblock, shift, c_lo2, dx_lo, dy_lo,
                             gr, gc, border_f)
    if open2[2] and co == 0:
        border_f = _side_min(g1, 0, H1 - 1, 0, 1, Wp1, P, ro, co, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc,
                             border_f)
    if open2[3] and co + W1 == W2:
        border_f = _side_min(g1, 0, H1 - 1, W1 - 1, W1, Wp1, P, ro, co, hblock, shift, c_lo2, dx_lo, dy_lo,
                             gr, gc, border_f)
    border[0] = border_f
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
    st[_ST_CUR] = cur if used > 0 else 0
    st[_ST_COUNT] = used
    st[_ST_USED] = used
    st[_ST_FREE] = -1
    st[_ST_STARTED] = 1


def warm_up(*, resume: bool = False) -> None:
    """Load the compiled kernels (numba's on-disk cache; compiled once per clone) with a 4 x 4 search.

    The first call of any numba function pays for initialising numba's target (~0.3 s); callers that
    read a raster first can run this in a thread meanwhile (the read releases the GIL). ``resume=True``
    also runs a search continued in a larger window (the kernels a growing window needs): ``make venv``
    does that once, so that a fresh clone's first ``route`` compiles nothing.
    """
    search(np.ones((4, 4), np.float32), (0, 0), (3, 3))
    if resume:
        c = np.ones((6, 6), np.float32)
        first = search(c[1:5, 1:5], (0, 0), (3, 3), open_sides=(True, True, True, True), c_floor=1.0,
                       keep_frontier=True)
        search(c, (1, 1), (4, 4), resume=first.frontier, resume_at=(1, 1))


def _per_row(v, H: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    a = np.full(H, float(a)) if a.ndim == 0 else a
    if a.shape != (H,):
        raise InputError(f"{name} must be a number or an array of {H} per-row lengths, got shape {a.shape}")
    if not (np.all(np.isfinite(a)) and np.all(a > 0)):
        raise InputError(f"{name} must be finite and > 0 metres")
    return np.ascontiguousarray(a)


def _step_lengths(dx: np.ndarray, dy: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Length in metres of each move from each row: shape (n_dirs, H); 0 where the move leaves the grid."""
    H = dx.shape[0]
    out = np.zeros((dirs.shape[0], H))
    rows = np.arange(H)
    for i, (dr, dc) in enumerate(dirs):
        r2 = rows + dr
        ok = (r2 >= 0) & (r2 < H)
        r2c = np.clip(r2, 0, H - 1)
        if dr == 0:
            ddx, ddy = dx * abs(dc), np.zeros(H)
        else:
            lo, hi = np.minimum(rows, r2c), np.maximum(rows, r2c)
            span = [np.clip(lo + j, 0, H - 1) for j in range(abs(dr) + 1)]
            ddx = np.mean([dx[s] for s in span], axis=0) * abs(dc)
            ddy = (dy[lo] + dy[hi]) / 2 + sum(dy[s] for s in span[1:-1])
        out[i] = np.where(ok, np.hypot(ddx, ddy), 0.0)
    return out


@nb.njit(cache=True, inline="always")
def _heur(r, c, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc):
    h = hblock[(r >> shift) + 1, (c >> shift) + 1]
    e2 = c_lo2 * (((r - gr) * dy_lo) ** 2 + ((c - gc) * dx_lo) ** 2)
    if h * h >= e2:
        return h
    return math.sqrt(e2)


_ST_CUR, _ST_COUNT, _ST_USED, _ST_FREE, _ST_EXPANDED, _ST_STARTED, _ST_LEN = 0, 1, 2, 3, 4, 5, 6


class _Pool:
    """The queue's entries (struct of arrays): node, next entry in its bucket, bucket, ``g`` when pushed."""

    def __init__(self, cap: int) -> None:
        self.cap = cap
        self.node = np.empty(cap, dtype=np.int32)
        self.next = np.empty(cap, dtype=np.int32)
        self.b = np.empty(cap, dtype=np.int32)
        self.g = np.empty(cap, dtype=np.float64)

    def grow(self, used: int) -> None:
        """×4 capacity; entries ``[0, used)`` keep their index, so the buckets' links stay valid."""
        self.cap *= 4
        for name in ("node", "next", "b", "g"):
            old = getattr(self, name)
            new = np.empty(self.cap, dtype=old.dtype)
            new[:used] = old[:used]
            setattr(self, name, new)


@nb.njit(cache=True, error_model="numpy")
def _astar_kernel(cost, H, W, P, s, t, dirs, lens, hblock, shift, c_lo, dx_lo, dy_lo, gr, gc,
                  width, ring, open_sides, g, parent, head, p_node, p_next, p_b, p_g, st, border, closed, track, eps):
    """Bucket-queue A* on a grid padded by ``P`` impassable cells (flat indices are padded).

    Resumable: the queue (``head`` + the entry pool) and the scalars in ``st`` / ``border`` live in the
    caller's arrays. When fewer free entries remain than one expansion may push, the kernel saves its
    state and returns ``-1`` *before* popping; the caller grows the pool (indices unchanged) and calls
    again with the same arrays, and the search continues exactly where it stopped. (Re-binding arrays
    inside the loop instead makes numba's code several times slower.) Returns the expansion count.

    ``track``: keep ``closed[u] = 1`` while ``u`` is expanded at its current ``g`` (0 once ``g[u]``
    improves), so that :mod:`geonav.core.repair` can continue the search after costs change.
    ``eps``: the heuristic's weight in the queue's keys (1: exact A*; > 1 with ``track``: weighted A*
    without re-openings, a cheap candidate route; a cell whose cost improves after its expansion is
    left not closed for the next repair. The open sides' certificate always uses the unweighted bound).
    """
    Wp = W + 2 * P
    nd = dirs.shape[0]
    cap = p_node.shape[0]
    off = np.empty(nd, dtype=np.int64)
    mid1 = np.zeros(nd, dtype=np.int64)
    mid2 = np.zeros(nd, dtype=np.int64)
    for d in range(nd):
        dr, dc = dirs[d, 0], dirs[d, 1]
        off[d] = dr * Wp + dc
        if d >= 8:
            if dr == 1 or dr == -1:
                mid1[d] = dc // 2
                mid2[d] = dr * Wp + dc // 2
            else:
                mid1[d] = (dr // 2) * Wp
                mid2[d] = (dr // 2) * Wp + dc
    c_lo2 = c_lo * c_lo
    mask = ring - 1
    inv_w = 1.0 / width
    hflat = hblock.ravel()
    hw = hblock.shape[1]
    if st[5] == 0:  # a fresh search
        sr, sc = s // Wp - P, s % Wp - P
        f0 = eps * _heur(sr, sc, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc)
        if not (f0 < np.inf):  # the coarse bound already proves the goal unreachable
            return 0
        g[s] = 0.0
        cur = int(f0 * inv_w)
        p_node[0] = s
        p_g[0] = 0.0
        p_b[0] = cur
        p_next[0] = -1
        head[cur & mask] = 0
        used = 1
        count = 1
        free = -1
        expanded = 0
        st[5] = 1
    else:
        cur, count, used, free, expanded = st[0], st[1], st[2], st[3], st[4]
    border_f = border[0]
    top, bottom, left, right = open_sides[0], open_sides[1], open_sides[2], open_sides[3]
    while count > 0:
        if cur * width >= g[t]:
            break
        slot = cur & mask
        while head[slot] != -1:
            if count + nd + 1 > cap:  # an expansion might not fit: let the caller grow the pool
                st[0], st[1], st[2], st[3], st[4] = cur, count, used, free, expanded
                border[0] = border_f
                return -1
            e = head[slot]
            nx = p_next[e]
            head[slot] = nx
            if nx != -1:  # fetched while this node is expanded (the kernel waits on memory): the next
                # node's rows of g, cost, parents and bound, and the queue entry after it (its links)
                nx2 = p_next[nx]
                if nx2 != -1:
                    prefetch(p_next, nx2)
                    prefetch(p_node, nx2)
                    prefetch(p_g, nx2)
                    prefetch(p_b, nx2)
                w_ = p_node[nx]
                prefetch(g, w_ - Wp)
                prefetch(g, w_)
                prefetch(g, w_ + Wp)
                prefetch(cost, w_ - Wp)
                prefetch(cost, w_)
                prefetch(cost, w_ + Wp)
                prefetch_write(parent, w_ - Wp)
                prefetch_write(parent, w_ + Wp)
                wr_ = w_ // Wp - P
                wc_ = ((w_ - (wr_ + P) * Wp - P) >> shift) + 1
                prefetch(hflat, (((wr_ - 1) >> shift) + 1) * hw + wc_)
                prefetch(hflat, (((wr_ + 1) >> shift) + 1) * hw + wc_)
            u = p_node[e]
            gu = p_g[e]
            eb = p_b[e]
            p_next[e] = free
            free = e
            count -= 1
            if gu != g[u]:
                continue
            if eb > cur:  # parked beyond the ring: move it on
                nb_ = eb if eb - cur < ring - 1 else cur + ring - 1
                e2 = free
                free = p_next[e2]
                p_node[e2] = u
                p_g[e2] = gu
                p_b[e2] = eb
                p_next[e2] = head[nb_ & mask]
                head[nb_ & mask] = e2
                count += 1
                continue
            if gu >= g[t]:
                continue
            expanded += 1
            if track:
                closed[u] = 1
            ur = u // Wp - P
            uc = u % Wp - P
            cu = np.float64(cost[u])
            for d in range(nd):
                v = u + off[d]
                cv = cost[v]
                if not (cv < np.inf):
                    continue
                if d < 8:
                    w = lens[d, ur] * (cu + cv) * 0.5
                else:
                    a = cost[u + mid1[d]]
                    b = cost[u + mid2[d]]
                    if not (a < np.inf and b < np.inf):
                        continue
                    w = lens[d, ur] * (cu + np.float64(a) + b + cv) * 0.25
                ng = gu + w
                if ng < g[v]:
                    g[v] = ng
                    parent[v] = d
                    if track:
                        if eps > 1.0 and closed[v] != 0:  # weighted A* re-opens nothing (queued by a repair)
                            closed[v] = 0
                            continue
                        closed[v] = 0
                    vr = ur + dirs[d, 0]
                    vc = uc + dirs[d, 1]
                    hv = _heur(vr, vc, hblock, shift, c_lo2, dx_lo, dy_lo, gr, gc)
                    fv = ng + eps * hv
                    if (top and vr == 0) or (bottom and vr == H - 1) or (left and vc == 0) or \
                            (right and vc == W - 1):
                        if ng + hv < border_f:
                            border_f = ng + hv
                    if fv >= g[t] or not (fv < np.inf):
                        continue
                    b = int(fv * inv_w)
                    if b < cur:
                        b = cur
                    if free != -1:
                        e2 = free
                        free = p_next[e2]
                    else:  # room guaranteed by the check before the pop
                        e2 = used
                        used += 1
                    p_node[e2] = v
                    p_g[e2] = ng
                    p_b[e2] = b
                    sb = b if b - cur < ring - 1 else cur + ring - 1
                    p_next[e2] = head[sb & mask]
                    head[sb & mask] = e2
                    count += 1
        cur += 1
    st[0], st[1], st[2], st[3], st[4] = cur, count, used, free, expanded
    border[0] = border_f
    return expanded


@nb.njit(cache=True)
def _trace(parent, dirs, s, t, W):
    n = 0
    v = t
    while v != s:
        d = parent[v]
        v = v - (dirs[d, 0] * W + dirs[d, 1])
        n += 1
    out = np.empty(n + 1, dtype=np.int64)
    v = t
    i = n
    while True:
        out[i] = v
        if v == s:
            break
        d = parent[v]
        v = v - (dirs[d, 0] * W + dirs[d, 1])
        i -= 1
    return out
