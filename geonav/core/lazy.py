"""Lazy costs: route on a cost grid whose processing blocks are classified only when a route needs them.

The cost of a pixel is ``max(Σ_k p_k w_k + c_unknown, c_min)`` (:mod:`geonav.core.cost`). Before a
block is classified its pixels are priced at a **floor** ``f`` that no classified pixel can undercut
(:func:`cost_floor`): with probabilities confined to ``lo_k <= p_k <= hi_k`` (the calibration tables'
extreme values, or ``[0, 1]``),

* exclusive classes (Method B, probabilities normalised to sum to 1): ``f`` is the minimum of the
  linear cost over ``{Σ p_k = 1, lo <= p <= hi}``, found greedily (start at ``lo``, give the remaining
  mass to the cheapest classes first). With ``lo = 0, hi = 1`` that is ``c_unknown + min_k w_k``;
* independent classes (Method A, or an uncalibrated model): ``c_unknown + Σ_k min(w_k lo_k, w_k hi_k)``,
  i.e. ``c_unknown + Σ_k min(0, w_k)`` for ``[0, 1]``;

then ``max(c_min, ·)``, lowered by a float32 rounding margin. Zones only multiply costs by factors
``>= 1`` or make them impassable, so the floor stays below every zoned cost too.

**Hazards and risk** (:mod:`geonav.core.cost`). A hazard pixel (``p_h >= limit_h``) is impassable, so
only pixels with ``p_h < limit_h`` need the floor: ``hi_h`` becomes ``min(hi_h, limit_h)``. With a
risk ``λ > 0`` the cost is ``E[c] + λ σ[c]``. Both ``σ`` are concave in ``p``: Method B's
``σ² = Σ p_k w_k² − E²`` on the simplex and Method A's ``σ² = Σ w_k² p_k (1 − p_k)`` are concave
quadratics, and the square root of a non-negative concave function is concave. So ``E + λ σ`` is concave
and its minimum over the polytope of allowed probabilities is at one of its **vertices**: for exclusive
classes those of ``{Σ p = 1, lo <= p <= hi}`` (``K − 1`` coordinates at a bound, the last one fixed by the
sum: at most ``K · 2^(K−1)``), for independent ones the ``2^K`` corners of the box. The floor is the
least vertex cost (for up to 12 classes; beyond, or when the risk's formula does not match the bounds,
the λ = 0 floor, still a lower bound since ``σ >= 0``), lowered by a rounding margin for float32's
``sqrt`` as well.

**Why the result is exact.** :func:`route_lazily` searches the *optimistic* grid (classified blocks at
their real cost, the rest at ``f``) with the ordinary exact router (:func:`geonav.core.route.plan_route`).
If the optimal optimistic route uses classified pixels only, its real cost equals its optimistic cost,
which is at most the optimistic cost of any route, which is at most that route's real cost: it is a
least-cost route of the fully classified grid. Otherwise the unclassified blocks it crosses are
classified (all of them in one call, so the CNN works on a batch) and the search is repeated. Each
round classifies at least one block, so the loop ends; in practice after a few rounds, having
classified only the blocks near the route. Where the least-cost route is unique (real, continuous
costs) it is *the same route* as classifying everything first; where several routes tie exactly, any
of them may be returned.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from geonav.config import MobilityProfile
from geonav.core.route import CostPatch, Leg, Route, _unreachable_message, leg_window, measure_path, plan_route
from geonav.errors import InputError, NoRouteError
from geonav.grid import RasterGrid, Window, ground_steps

log = logging.getLogger(__name__)

__all__ = ["cost_floor", "probability_range", "LazyCost", "LazyStats", "WindowZones", "route_lazily", "path_cells"]

#: A block classifier: processing-block windows -> cost per metre of each, float32 ``(h, w)``, NaN/inf impassable.
BlockClassifier = Callable[[Sequence[Window]], Sequence[np.ndarray]]


def probability_range(table: np.ndarray | None, n_classes: int, *, exclusive: bool) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest probability each class can be given, from calibration lookup tables.

    Parameters
    ----------
    table : ndarray, shape (K, B), optional
        The calibration tables (probability per raw-output grid point; ``np.interp`` clamps to their
        ends, so a probability never leaves ``[min, max]`` of its table). None: ``[0, 1]``.
    n_classes : int
    exclusive : bool
        The K table values of a pixel are divided by their sum (Method B); a pixel where all are 0
        gets ``1/K`` each.

    Returns
    -------
    lo, hi : ndarray, shape (K,)
    """
    K = int(n_classes)
    if table is None:
        return np.zeros(K), np.ones(K)
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or t.shape[0] != K:
        raise InputError(f"calibration table of shape {t.shape} does not have {K} classes")
    a = np.clip(t.min(axis=1), 0.0, 1.0)
    b = np.clip(t.max(axis=1), 0.0, 1.0)
    if not exclusive or K == 1:
        return a, b
    lo, hi = np.empty(K), np.empty(K)
    for k in range(K):
        others_hi = b.sum() - b[k]
        others_lo = a.sum() - a[k]
        lo[k] = a[k] / (a[k] + others_hi) if a[k] + others_hi > 0 else 0.0
        hi[k] = b[k] / (b[k] + others_lo) if b[k] + others_lo > 0 else 1.0
    if a.sum() == 0:  # every table can be 0 at once: that pixel gets 1/K of each
        lo = np.minimum(lo, 1.0 / K)
        hi = np.maximum(hi, 1.0 / K)
    return lo, hi


def cost_floor(weights: Sequence[float], c_unknown: float, c_min: float, *, exclusive: bool,
               p_lo: Sequence[float] | None = None, p_hi: Sequence[float] | None = None, risk: float = 0.0,
               method: str | None = None, hazard_limits: Sequence[float] | None = None) -> float:
    """The tightest cost per metre no classified pixel can undercut (see the module docstring).

    Parameters
    ----------
    weights : sequence of float, shape (K,)
        Class weights in the model's class order.
    c_unknown, c_min : float
        The profile's cost of unknown ground and cost floor.
    exclusive : bool
        Probabilities sum to 1 (Method B with an exclusive calibration).
    p_lo, p_hi : sequence of float, shape (K,), optional
        Bounds on each probability (:func:`probability_range`); default ``[0, 1]``.
    risk : float
        The risk λ >= 0 of the cost (:mod:`geonav.core.cost`).
    method : {"A", "B"}, optional
        Which σ the cost uses when ``risk > 0`` (B: exclusive classes, A: independent presence).
    hazard_limits : sequence of float, shape (K,), optional
        Hazard probability limits (``inf``: not a hazard); pixels at or above are impassable.

    Returns
    -------
    float
        A float32-representable lower bound, ``>= c_min`` rounded down.

    Examples
    --------
    >>> cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True)     # the demo profile, Method B
    4.99...
    >>> cost_floor([30.0, -30.0, -20.0, 20.0], 30.0, 1.0, exclusive=False)  # Method A: 30 - 30 - 20
    1.0
    >>> lo, hi = [0.01, 0.02], [0.98, 0.99]                        # a calibration's extreme probabilities
    >>> round(cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True, p_lo=lo, p_hi=hi), 2)
    5.55
    >>> # λ = 1: 11.02 at the vertex p = (0.01, 0.99) (σ = 5.47), less float32's margin for the sqrt
    >>> round(cost_floor([30.0, -25.0], 30.0, 1.0, exclusive=True, p_lo=lo, p_hi=hi, risk=1.0, method="B"), 2)
    10.9
    """
    w = np.asarray(weights, dtype=np.float64)
    K = w.size
    lo = np.zeros(K) if p_lo is None else np.asarray(p_lo, dtype=np.float64)
    hi = np.ones(K) if p_hi is None else np.asarray(p_hi, dtype=np.float64)
    if lo.shape != (K,) or hi.shape != (K,) or np.any(lo > hi + 1e-12):
        raise InputError(f"probability bounds {lo.tolist()} .. {hi.tolist()} do not fit {K} classes")
    if not (math.isfinite(c_min) and c_min > 0 and math.isfinite(c_unknown) and np.all(np.isfinite(w))):
        raise InputError(f"cost floor needs finite weights, c_unknown and c_min > 0 (got c_min = {c_min!r})")
    if not (math.isfinite(risk) and risk >= 0):
        raise InputError(f"cost floor needs a risk >= 0, got {risk!r}")
    if hazard_limits is not None:
        lim = np.asarray(hazard_limits, dtype=np.float64)
        if lim.shape != (K,):
            raise InputError(f"{lim.size} hazard limits for {K} classes")
        # a passable pixel has p_h < limit_h; a bound below lo_h means every pixel is a hazard: keep lo_h
        hi = np.maximum(np.minimum(hi, lim), lo)
    if exclusive:
        p = lo.copy()
        rest = max(0.0, 1.0 - p.sum())
        for k in np.argsort(w, kind="stable"):
            give = min(rest, hi[k] - p[k])
            p[k] += give
            rest -= give
        feasible = rest <= 1e-12
        if not feasible:  # the bounds cannot sum to 1: fall back to the box (still a lower bound)
            p = np.where(w < 0, hi, lo)
        linear = float(c_unknown + np.dot(w, p))
    else:
        feasible = True
        linear = float(c_unknown + np.sum(np.minimum(w * lo, w * hi)))
    # float32 accumulation in cost_from_probability: stay clear of its rounding
    linear -= 1e-5 * (abs(c_unknown) + float(np.abs(w).sum())) + 1e-6
    if risk > 0 and feasible and method in ("A", "B") and K <= 12 and (method == "B") == bool(exclusive):
        P = _simplex_box_vertices(lo, hi) if exclusive else _box_vertices(lo, hi)
        if P.shape[0]:
            mean = P @ w
            if method == "B":
                var = np.maximum(P @ (w * w) - mean * mean, 0.0)
            else:
                var = (P * (1.0 - P)) @ (w * w)
            risky = float(c_unknown + np.min(mean + risk * np.sqrt(var)))
            # float32's E and σ (cost_sd): E errs by at most (K + 1)·eps·Σ|w|, σ² by 2·spread·δE plus
            # (K + 3)·eps·spread², and sqrt turns an error δ of σ² into at most sqrt(δ); twice that, to be safe
            eps = float(np.finfo(np.float32).eps)
            spread = float(w.max() - w.min())
            d_mean = (K + 1) * eps * float(np.abs(w).sum())
            d_var = 2 * spread * d_mean + (K + 3) * eps * spread * spread
            risky -= (1e-5 * (abs(c_unknown) + float(np.abs(w).sum())) + 1e-6
                      + risk * (2 * math.sqrt(d_var) + 4 * eps * spread) + 1e-6)
            linear = max(linear, risky)
    f32 = np.float32(max(float(np.float32(c_min)), linear))
    if float(f32) > max(float(np.float32(c_min)), linear):
        f32 = np.nextafter(f32, np.float32(-np.inf))
    return float(f32)


def _box_vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The ``2^K`` corners of the box ``lo <= p <= hi``, shape (2^K, K)."""
    K = lo.size
    bits = ((np.arange(2 ** K)[:, None] >> np.arange(K)) & 1).astype(bool)
    return np.where(bits, hi, lo)


def _simplex_box_vertices(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Vertices of ``{Σ p = 1, lo <= p <= hi}`` (and maybe a few more of its points), shape (n, K):
    every point with ``K − 1`` coordinates at a bound and the last one, fixed by the sum, within its bounds."""
    K = lo.size
    if K == 1:
        return np.ones((1, 1)) if lo[0] <= 1 + 1e-12 and hi[0] >= 1 - 1e-12 else np.zeros((0, 1))
    bits = ((np.arange(2 ** (K - 1))[:, None] >> np.arange(K - 1)) & 1).astype(bool)
    out = []
    for j in range(K):
        others = np.array([i for i in range(K) if i != j])
        P = np.empty((bits.shape[0], K))
        P[:, others] = np.where(bits, hi[others], lo[others])
        P[:, j] = 1.0 - P[:, others].sum(axis=1)
        ok = (P[:, j] >= lo[j] - 1e-12) & (P[:, j] <= hi[j] + 1e-12)
        out.append(P[ok])
    return np.concatenate(out)


@dataclass
class LazyStats:
    """How a lazy route went: blocks filled (classified on demand), search rounds, seconds."""

    blocks_total: int = 0
    blocks_filled: int = 0
    rounds: int = 0
    searches: int = 0
    classify_s: float = 0.0
    search_s: float = 0.0
    seconds: float = 0.0
    per_round: list = field(default_factory=list)


class LazyCost:
    """A cost grid filled block by block on demand.

    Parameters
    ----------
    shape : (H, W)
        The cost grid.
    block_px : int
        Side of a processing block (the grid is cut row-major from ``(0, 0)``; edge blocks are smaller).
    floor : float
        Cost per metre of unclassified pixels; must be a lower bound of every real cost
        (:func:`cost_floor`).
    classify : callable(list of Window) -> list of ndarray
        Returns the real cost per metre of each block window, float32 ``(h, w)``; non-finite =
        impassable. Called with all the blocks one search round needs.

    Attributes
    ----------
    cost : ndarray, float32, shape (H, W)
        Real cost where ``known``, ``floor`` elsewhere, ``inf`` where impassable.
    known : ndarray of bool, shape (ceil(H / block_px), ceil(W / block_px))
    round_of : ndarray of uint16, same shape
        The search round whose route made each block classified (the value of :attr:`round` when it
        was: 0 before the first search, e.g. the waypoints' blocks).
    """

    def __init__(self, shape: tuple[int, int], *, block_px: int, floor: float, classify: BlockClassifier) -> None:
        H, W = (int(v) for v in shape)
        if H < 1 or W < 1 or block_px < 1:
            raise InputError(f"lazy cost grid {shape} with blocks of {block_px} px: both must be positive")
        if not (math.isfinite(floor) and floor > 0):
            raise InputError(f"lazy cost floor {floor!r} must be a finite cost > 0")
        self.shape = (H, W)
        self.block_px = int(block_px)
        self.floor = float(floor)
        self.classify = classify
        self.cost = np.full((H, W), np.float32(floor), dtype=np.float32)
        self.known = np.zeros((-(-H // block_px), -(-W // block_px)), dtype=bool)
        self.round_of = np.zeros(self.known.shape, dtype=np.uint16)
        self.round = 0
        self.violations = 0

    def block_window(self, bi: int, bj: int) -> Window:
        B = self.block_px
        r, c = bi * B, bj * B
        return Window(r, c, min(B, self.shape[0] - r), min(B, self.shape[1] - c))

    def blocks_of(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Distinct ``(bi, bj)`` blocks holding the cells, shape (n, 2), row-major order."""
        b = np.stack([np.asarray(rows) // self.block_px, np.asarray(cols) // self.block_px], axis=1)
        return np.unique(b.astype(np.int64), axis=0) if b.size else b.astype(np.int64)

    def unknown_blocks_of(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        b = self.blocks_of(rows, cols)
        return b[~self.known[b[:, 0], b[:, 1]]] if b.size else b

    def ensure(self, blocks: np.ndarray) -> int:
        """Classify the given ``(bi, bj)`` blocks that are not known yet; returns how many were."""
        blocks = [tuple(map(int, b)) for b in np.asarray(blocks).reshape(-1, 2) if not self.known[b[0], b[1]]]
        if not blocks:
            return 0
        wins = [self.block_window(*b) for b in blocks]
        costs = self.classify(wins)
        if len(costs) != len(wins):
            raise InputError(f"block classifier returned {len(costs)} cost blocks for {len(wins)} windows")
        for (bi, bj), win, c in zip(blocks, wins, costs):
            c = np.asarray(c, dtype=np.float32)
            if c.shape != (win.height, win.width):
                raise InputError(f"block classifier returned shape {c.shape} for block window {win}")
            c = np.where(np.isfinite(c), c, np.float32(np.inf))
            low = c < np.float32(self.floor)
            if low.any():  # never silently inexact: count it (the caller's floor was wrong)
                self.violations += int(low.sum())
                log.warning("block %s has %d costs below the lazy floor %g (lowest %g)", win, int(low.sum()),
                            self.floor, float(c[low].min()))
            self.cost[win.slices] = c
            self.known[bi, bj] = True
            self.round_of[bi, bj] = min(self.round, 65535)
        return len(blocks)

    def coverage(self) -> float:
        """Share of the grid's pixels that are classified."""
        B = self.block_px
        H, W = self.shape
        hs = np.minimum(B, H - np.arange(self.known.shape[0]) * B)
        ws = np.minimum(B, W - np.arange(self.known.shape[1]) * B)
        return float((hs[:, None] * ws[None, :] * self.known).sum() / (H * W))


def path_cells(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every cell whose cost a path's edges use: the path's own cells, plus the two middle cells of
    each knight move (16-connectivity; see :mod:`geonav.core.astar`)."""
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    dr, dc = np.diff(rows), np.diff(cols)
    knight = (np.abs(dr) + np.abs(dc)) == 3
    if not knight.any():
        return rows, cols
    r0, c0, kr, kc = rows[:-1][knight], cols[:-1][knight], dr[knight], dc[knight]
    one_row = np.abs(kr) == 1
    ar = np.where(one_row, r0, r0 + kr // 2)
    ac = np.where(one_row, c0 + kc // 2, c0)
    br = np.where(one_row, r0 + kr, r0 + kr // 2)
    bc = np.where(one_row, c0 + kc // 2, c0 + kc)
    return np.concatenate([rows, ar, br]), np.concatenate([cols, ac, bc])


def route_lazily(grid: RasterGrid, waypoints: Sequence[tuple[int, int]], lazy: LazyCost, *,
                 zones_of: Callable[[Window], "WindowZones"] | None = None,
                 names: Sequence[str] | None = None, connectivity: int = 8, mobility=None, c_unknown: float = 30.0,
                 max_full_px: int = 16_000_000, progress: Callable[[float, float], None] | None = None,
                 stats: LazyStats | None = None, repair: bool = True, eps: float = 1.0) -> Route:
    """Least-cost route through ``waypoints`` on a :class:`LazyCost`, classifying only what it needs.

    Exact: the same least cost as :func:`geonav.core.route.plan_route` on the fully classified grid
    (see the module docstring). The waypoints' own blocks are classified first.

    Parameters
    ----------
    grid : RasterGrid
        The cost grid (``lazy.shape``).
    waypoints : sequence of (row, col)
    lazy : LazyCost
        Filled in place; what it holds afterwards is reusable (e.g. for the next mission).
    zones_of : callable(Window) -> WindowZones, optional
        The zones of a search window (exclusion, safety, soft margin). Default: none, the costs as
        they are, non-finite impassable.
    names, connectivity, mobility, c_unknown, max_full_px
        As :func:`geonav.core.route.plan_route`.
    progress : callable(done, total), optional
        Legs done and total.
    stats : LazyStats, optional
        Filled with blocks filled, rounds, searches, seconds and one entry per round (``per_round``).
    repair : bool
        Continue each leg's search from round to round (:class:`geonav.core.repair.RepairableSearch`,
        the default); False repeats the whole search every round (the previous method, kept to
        measure against).

    Returns
    -------
    Route

    Raises
    ------
    InputError, NoRouteError
        As :func:`geonav.core.route.plan_route`.
    """
    if tuple(lazy.shape) != grid.shape:
        raise InputError(f"lazy cost grid {lazy.shape} does not match the raster grid {grid.shape}")
    stats = stats if stats is not None else LazyStats()
    stats.blocks_total = int(lazy.known.size)
    t_all = time.perf_counter()
    zones_of = zones_of or (lambda win: NO_ZONES)
    wp = [tuple(map(int, w)) for w in waypoints]
    if len(wp) < 2:
        raise InputError("a route needs at least a start and a goal")
    names = list(names) if names is not None else [f"waypoint {i}" for i in range(len(wp))]
    t0 = time.perf_counter()
    stats.blocks_filled += lazy.ensure(lazy.blocks_of(np.array([w[0] for w in wp]), np.array([w[1] for w in wp])))
    stats.classify_s += time.perf_counter() - t0
    mobility = mobility or MobilityProfile()
    legs = []
    n_legs = len(wp) - 1
    for i in range(n_legs):
        leg_names = (names[i], names[i + 1])
        if repair:
            leg = _leg_repaired(grid, wp[i], wp[i + 1], lazy, zones_of, i, leg_names, connectivity=connectivity,
                                mobility=mobility, c_unknown=c_unknown, max_full_px=max_full_px, stats=stats, eps=eps)
        else:
            leg = _leg_restarted(grid, wp[i], wp[i + 1], lazy, zones_of, i, leg_names, connectivity=connectivity,
                                 mobility=mobility, c_unknown=c_unknown, max_full_px=max_full_px, stats=stats)
        legs.append(dataclasses.replace(leg, index=i + 1))
        if progress is not None:
            progress(i + 1, n_legs)
    stats.seconds += time.perf_counter() - t_all
    battery = mobility.battery_kwh * 3600.0
    return Route(tuple(legs), battery, battery * (1 - mobility.reserve))


def _classify_round(lazy: LazyCost, missing: np.ndarray, stats: LazyStats, row: dict) -> None:
    t0 = time.perf_counter()
    lazy.round = stats.rounds
    stats.blocks_filled += lazy.ensure(missing)
    dt = time.perf_counter() - t0
    stats.classify_s += dt
    row["classify_s"] = round(dt, 4)


def _check_floor(lazy: LazyCost) -> None:
    """The repaired search relies on the floor (a cost below it breaks its bound): stop at once."""
    if lazy.violations:
        raise InputError(f"{lazy.violations} classified pixel(s) cost less than the assumed floor {lazy.floor:g} "
                         "per metre, so the route may not be the least-cost one; this is a bug, please report it")


def _leg_repaired(grid: RasterGrid, a, b, lazy: LazyCost, zones_of, i: int, leg_names, *, connectivity: int,
                  mobility, c_unknown: float, max_full_px: int, stats: LazyStats, eps: float = 1.0) -> Leg:
    """One leg: one search, repaired after every round's classification and continued in grown windows."""
    from geonav.core.repair import RepairableSearch
    dx_all, dy_all = grid.search_step_lengths_m()
    spread = ground_steps(grid, grid.full_window()).spread
    step_floor = (float(dx_all.min()) * (1 - spread), float(dy_all.min()) * (1 - spread))
    whole = grid.height * grid.width <= max_full_px
    margin = max(128, max(abs(a[0] - b[0]), abs(a[1] - b[1])) // 2)
    win = grid.full_window() if whole else leg_window(grid, a, b, margin)

    def open_sides(w: Window):
        return (w.row_off > 0, w.row_off + w.height < grid.height, w.col_off > 0, w.col_off + w.width < grid.width)

    _check_floor(lazy)  # the waypoints' blocks are classified already
    zones = zones_of(win)
    t0 = time.perf_counter()
    search = RepairableSearch(zones.apply(lazy.cost[win.slices]), (a[0] - win.row_off, a[1] - win.col_off),
                              (b[0] - win.row_off, b[1] - win.col_off), dx_m=dx_all[win.row_off:win.row_off + win.height],
                              dy_m=dy_all[win.row_off:win.row_off + win.height], connectivity=connectivity,
                              c_floor=lazy.floor, step_floor_m=step_floor, open_sides=open_sides(win))
    setup_s = time.perf_counter() - t0
    while True:
        stats.rounds += 1
        row = {"leg": i + 1, "round": stats.rounds}
        t0 = time.perf_counter()
        expanded = invalidated = 0
        bound_s = repair_s = 0.0
        while True:
            try:
                res = search.run(eps=eps)
            except NoRouteError:
                raise NoRouteError(_unreachable_message(zones.patch(lazy.cost[win.slices]), search.start, search.goal,
                                                        leg_names[0], leg_names[1], i)) from None
            expanded += search.stats.expanded
            invalidated += search.stats.invalidated
            bound_s += search.stats.bound_s
            repair_s += search.stats.repair_s
            if res.certified or not any(open_sides(win)):
                break
            margin *= 2
            bigger = leg_window(grid, a, b, margin)
            log.info("leg %d: a cheaper route may leave window %s; growing it and continuing the search", i + 1, win)
            zones = zones_of(bigger)
            search.grow(zones.apply(lazy.cost[bigger.slices]), (win.row_off - bigger.row_off, win.col_off - bigger.col_off),
                        dx_m=dx_all[bigger.row_off:bigger.row_off + bigger.height],
                        dy_m=dy_all[bigger.row_off:bigger.row_off + bigger.height], open_sides=open_sides(bigger))
            win = bigger
        dt = time.perf_counter() - t0 + setup_s
        setup_s = 0.0
        stats.search_s += dt
        stats.searches += 1
        if not res.reached:
            raise NoRouteError(_unreachable_message(zones.patch(lazy.cost[win.slices]), search.start, search.goal,
                                                    leg_names[0], leg_names[1], i))
        rows, cols = res.path[:, 0] + win.row_off, res.path[:, 1] + win.col_off
        missing = lazy.unknown_blocks_of(*path_cells(rows, cols))
        row.update({"new_blocks": int(len(missing)), "cost": res.cost, "expanded": int(expanded),
                    "invalidated": int(invalidated), "search_s": round(dt, 4), "classify_s": 0.0, "eps": eps,
                    "bound_s": round(bound_s, 4), "repair_s": round(repair_s, 4)})
        stats.per_round.append(row)
        if len(missing) == 0:
            if eps == 1.0:
                break
            eps = 1.0  # the weighted rounds found their blocks: now the exact search, continued
            continue
        _classify_round(lazy, missing, stats, row)
        _check_floor(lazy)
        t0 = time.perf_counter()
        for bi, bj in missing:  # the new costs of the blocks inside the search window
            bw = lazy.block_window(int(bi), int(bj)).intersection(win)
            if bw is None:
                continue
            r0, c0 = bw.row_off - win.row_off, bw.col_off - win.col_off
            search.set_costs(r0, c0, zones.apply(lazy.cost[bw.slices], rows=slice(r0, r0 + bw.height),
                                                 cols=slice(c0, c0 + bw.width)))
        setup_s = time.perf_counter() - t0
        log.info("leg %d round %d: route crosses %d unclassified block(s); classified them (%.1f %% of the grid known)",
                 i + 1, stats.rounds, len(missing), 100 * lazy.coverage())
    raw = lazy.cost[win.slices]
    dx_w, dy_w = dx_all[win.row_off:win.row_off + win.height], dy_all[win.row_off:win.row_off + win.height]
    leg = measure_path(raw, res.path[:, 0], res.path[:, 1], dx_m=dx_w, dy_m=dy_w, mobility=mobility,
                       c_unknown=c_unknown, index=i + 1, row_off=win.row_off, col_off=win.col_off,
                       step_m=grid.segment_lengths_m(rows, cols))
    return dataclasses.replace(leg, window=win, expanded=search.expanded_total)


def _leg_restarted(grid: RasterGrid, a, b, lazy: LazyCost, zones_of, i: int, leg_names, *, connectivity: int,
                   mobility, c_unknown: float, max_full_px: int, stats: LazyStats) -> Leg:
    """One leg, every round a whole new search (the method before :mod:`geonav.core.repair`)."""
    def load(win: Window) -> CostPatch:
        return zones_of(win).patch(lazy.cost[win.slices])

    margin = None
    expanded = 0
    while True:
        stats.rounds += 1
        row = {"leg": i + 1, "round": stats.rounds}
        t0 = time.perf_counter()
        leg_route = plan_route(grid, [a, b], load, names=list(leg_names), connectivity=connectivity,
                               c_floor=lazy.floor, mobility=mobility, c_unknown=c_unknown, max_full_px=max_full_px,
                               margin_px=margin)
        dt = time.perf_counter() - t0
        stats.search_s += dt
        stats.searches += 1
        leg = leg_route.legs[0]
        expanded += leg.expanded
        margin = _margin_of(leg.window, a, b, grid) if leg.window is not None else None
        missing = lazy.unknown_blocks_of(*path_cells(leg.rows, leg.cols))
        row.update({"new_blocks": int(len(missing)), "cost": leg.cost, "expanded": int(leg.expanded),
                    "invalidated": 0, "search_s": round(dt, 4), "classify_s": 0.0})
        stats.per_round.append(row)
        if len(missing) == 0:
            return dataclasses.replace(leg, expanded=expanded)
        _classify_round(lazy, missing, stats, row)


@dataclass(frozen=True)
class WindowZones:
    """The zones of one search window, as :func:`geonav.pipeline.route.zoned_patch` applies them:
    searched cost ``= inf`` where ``excluded | outside_safety``, else ``raw × factor`` (the soft
    margin, float32), pixel by pixel, so a part of the window is zoned exactly as the whole.

    ``excluded``, ``outside_safety`` (bool) and ``factor`` (float32) are ``(h, w)`` arrays of the
    window, or None (no such zone).
    """

    excluded: np.ndarray | None = None
    outside_safety: np.ndarray | None = None
    factor: np.ndarray | None = None

    def apply(self, raw: np.ndarray, *, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
        """Searched costs of ``raw``, the raw costs of the part ``rows, cols`` of the window (float32)."""
        out = np.where(np.isfinite(raw), raw, np.float32(np.inf)).astype(np.float32, copy=False)
        if self.factor is not None:
            out = out * self.factor[rows, cols]
        blocked = None
        for m in (self.excluded, self.outside_safety):
            if m is not None:
                blocked = m[rows, cols] if blocked is None else blocked | m[rows, cols]
        if blocked is not None and blocked.any():
            out = np.where(blocked, np.float32(np.inf), out)
        return out

    def patch(self, raw: np.ndarray) -> CostPatch:
        """The :class:`CostPatch` of the whole window (for messages and the previous method)."""
        ground = ~np.isfinite(raw)
        none = np.zeros_like(ground)
        ex = self.excluded if self.excluded is not None else none
        out = self.outside_safety if self.outside_safety is not None else none
        return CostPatch(self.apply(raw), ground, ex, out, np.where(ground, np.float32(np.inf), raw).astype(np.float32))


NO_ZONES = WindowZones()


def _margin_of(win: Window, a, b, grid: RasterGrid) -> int | None:
    """The margin a leg's window was read with (to start the next round there, not from scratch)."""
    sides = []
    if win.row_off > 0:
        sides.append(min(a[0], b[0]) - win.row_off)
    if win.col_off > 0:
        sides.append(min(a[1], b[1]) - win.col_off)
    if win.row_off + win.height < grid.height:
        sides.append(win.row_off + win.height - 1 - max(a[0], b[0]))
    if win.col_off + win.width < grid.width:
        sides.append(win.col_off + win.width - 1 - max(a[1], b[1]))
    return max(sides) if sides else None
