"""Routes through waypoints: one exact search per leg, windowed, with length, cost, time and energy.

The cost raster is never needed whole: :func:`plan_route` asks a ``load(window)`` callable (supplied
by the pipeline, which does the reading) for a :class:`CostPatch` of a window around each leg's ends,
searches it with :func:`geonav.core.astar.search`, and, if a cheaper route could leave the window
(the search reached a window side that is not the raster's edge with a low enough bound), asks for a
window with twice the margin, up to the whole raster, and continues the same search there.

Ground metres in every CRS: the search's per-row step lengths are the grid's ground steps
(:meth:`geonav.grid.RasterGrid.step_lengths_m`, geodesic, averaged along each row of the whole raster),
so the optimal route is optimal in ground metres, not projected metres (Web Mercator's ``1/cos φ``).
The steps do not depend on the window, so when a window grows the search continues in the larger
window (:class:`geonav.core.astar.Frontier`) instead of starting again: one search per leg.
Per step ``i`` of a path: length ``len_i`` (ground metres, the geodesic between the two pixel centres,
:meth:`~geonav.grid.RasterGrid.segment_lengths_m`: ``length_m`` equals ``pyproj.Geod.line_length`` of the
written line),
edge cost ``cost_i`` (the search's metric), and mean cost per metre ``c_i = cost_i / len_i``. Then
``time_s = Σ len_i / speed(c_i)``, ``energy_kj = Σ len_i · energy_per_m(c_i)`` (the profile's
piecewise-linear tables), ``share_low_confidence`` = length share with ``|c_i - c_unknown| <=
unknown_band · c_unknown`` and ``share_high_cost`` = length share with ``c_i >= high_cost_per_m``.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from geonav.config import MobilityProfile
from geonav.core.astar import DIRECTIONS_16, SearchResult, search, _step_lengths
from geonav.errors import InputError, NoRouteError
from geonav.grid import RasterGrid, Window, ground_steps

log = logging.getLogger(__name__)

__all__ = ["CostPatch", "Leg", "Route", "plan_route", "measure_path", "leg_window"]


@dataclass(frozen=True)
class CostPatch:
    """Costs of a window, ready to search.

    cost : float32 (h, w) — cost per metre, ``inf`` where impassable for any reason.
    ground_blocked, excluded, outside_safety : bool (h, w) — why: nodata/impassable in the raster,
    inside or touching an exclusion zone, not wholly inside the safety zones.
    raw : float32 (h, w), optional — the raster's own cost (no zones, no soft margin); legs are measured
    on it, so time and energy do not depend on routing preferences. Default: ``cost``.
    """

    cost: np.ndarray
    ground_blocked: np.ndarray
    excluded: np.ndarray
    outside_safety: np.ndarray
    raw: np.ndarray | None = None


@dataclass(frozen=True)
class Leg:
    """One leg: pixel path (raster ``row, col``) and its measures."""

    index: int
    rows: np.ndarray
    cols: np.ndarray
    length_m: float
    cost: float
    time_s: float
    energy_kj: float
    share_low_confidence: float
    share_high_cost: float
    window: Window | None = None
    expanded: int = 0
    windows_grown: int = 0
    #: the risk report's properties (:class:`geonav.core.risk.LegRisk`), when there is one
    risk: dict | None = None

    def properties(self) -> dict:
        return {"leg": self.index, "name": f"leg {self.index}", "length_m": round(self.length_m, 3), "cost": round(self.cost, 3),
                "time_s": round(self.time_s, 2), "energy_kj": round(self.energy_kj, 3),
                "share_low_confidence": round(self.share_low_confidence, 4),
                "share_high_cost": round(self.share_high_cost, 4), **(self.risk or {})}


@dataclass(frozen=True)
class Route:
    """Legs in order; totals over the whole route (from :func:`geonav.route_on_array` and friends).

    Examples
    --------
    >>> import numpy as np
    >>> leg = Leg(1, np.array([0, 0]), np.array([0, 1]), 1.0, 2.0, 1.5, 0.4, 0.0, 0.0)
    >>> Route((leg,)).properties()["length_m"], Route((leg,)).total("cost")
    (1.0, 2.0)
    """

    legs: tuple[Leg, ...]
    battery_kj: float = math.inf
    usable_kj: float = math.inf
    meta: dict = field(default_factory=dict)
    #: the whole route's risk report properties (:class:`geonav.core.risk.LegRisk`), when there is one
    risk: dict | None = None

    @property
    def rows(self) -> np.ndarray:
        return np.concatenate([self.legs[0].rows] + [lg.rows[1:] for lg in self.legs[1:]])

    @property
    def cols(self) -> np.ndarray:
        return np.concatenate([self.legs[0].cols] + [lg.cols[1:] for lg in self.legs[1:]])

    def total(self, name: str) -> float:
        return float(sum(getattr(lg, name) for lg in self.legs))

    def share(self, name: str) -> float:
        L = self.total("length_m")
        return float(sum(getattr(lg, name) * lg.length_m for lg in self.legs) / L) if L > 0 else 0.0

    @property
    def battery_ok(self) -> bool:
        return self.total("energy_kj") <= self.usable_kj

    def properties(self) -> dict:
        return {"leg": 0, "name": "route", "length_m": round(self.total("length_m"), 3), "cost": round(self.total("cost"), 3),
                "time_s": round(self.total("time_s"), 2), "energy_kj": round(self.total("energy_kj"), 3),
                "share_low_confidence": round(self.share("share_low_confidence"), 4),
                "share_high_cost": round(self.share("share_high_cost"), 4),
                "battery_usable_kj": round(self.usable_kj, 1), "battery_ok": bool(self.battery_ok), **(self.risk or {})}


def measure_path(cost: np.ndarray, rows: np.ndarray, cols: np.ndarray, *, dx_m: np.ndarray, dy_m: np.ndarray,
                 mobility: MobilityProfile, c_unknown: float, index: int = 0, row_off: int = 0,
                 col_off: int = 0, step_m: np.ndarray | None = None) -> Leg:
    """Measure a pixel path on a cost grid (the search's metric, plus time, energy and shares).

    Parameters
    ----------
    cost : ndarray, shape (h, w)
        Cost per metre of the window the path lies in.
    rows, cols : ndarray of int, shape (n,)
        Path cells in the window, consecutive cells 8- or 16-neighbours.
    dx_m, dy_m : ndarray, shape (h,)
        Per-row step lengths of the window.
    row_off, col_off : int
        Window offset, added to the cells stored in the returned :class:`Leg`.
    step_m : ndarray, shape (n - 1,), optional
        Exact ground length of each step (:meth:`RasterGrid.segment_lengths_m`); default: from the
        per-row ``dx_m`` / ``dy_m`` (the search's metric).

    Raises
    ------
    InputError
        Consecutive cells are not neighbours, or a cell is impassable.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    dr, dc = np.diff(rows), np.diff(cols)
    dirs = np.array(DIRECTIONS_16, dtype=np.int64)
    code = {(int(a), int(b)): i for i, (a, b) in enumerate(DIRECTIONS_16)}
    try:
        d = np.array([code[(int(a), int(b))] for a, b in zip(dr, dc)], dtype=np.int64)
    except KeyError:
        raise InputError("route has consecutive vertices that are not neighbouring pixels of the cost raster; "
                         "was it planned on another raster?") from None
    lens_tab = _step_lengths(np.asarray(dx_m, float), np.asarray(dy_m, float), dirs)
    r0 = rows[:-1]
    length = lens_tab[d, r0] if d.size else np.zeros(0)
    if step_m is not None:
        step_m = np.asarray(step_m, dtype=np.float64)
        if step_m.shape != length.shape:
            raise InputError(f"step_m has shape {step_m.shape}; expected {length.shape} (one per step)")
        length = step_m
    cost = np.asarray(cost)

    def c(r, cc):  # the path's cells only, in float64 (never a float64 copy of the whole window)
        return cost[r, cc].astype(np.float64)

    cu, cv = c(rows[:-1], cols[:-1]), c(rows[1:], cols[1:])
    mean_c = (cu + cv) / 2
    knight = d >= 8
    if knight.any():
        kd = dirs[d[knight]]
        ru, cu_ = rows[:-1][knight], cols[:-1][knight]
        one_row = np.abs(kd[:, 0]) == 1
        a = np.where(one_row, c(ru, cu_ + kd[:, 1] // 2), c(ru + kd[:, 0] // 2, cu_))
        b = np.where(one_row, c(ru + kd[:, 0], cu_ + kd[:, 1] // 2), c(ru + kd[:, 0] // 2, cu_ + kd[:, 1]))
        mean_c[knight] = (cu[knight] + a + b + cv[knight]) / 4
    if not np.all(np.isfinite(mean_c)):
        raise InputError("route crosses impassable pixels of the cost raster (nodata, inf or a zone)")
    step_cost = length * mean_c
    L = float(length.sum())
    time_s = float(np.sum(length / mobility.speed_at(mean_c)))
    energy = float(np.sum(length * mobility.energy_per_m_at(mean_c)))
    low = np.abs(mean_c - c_unknown) <= mobility.unknown_band * abs(c_unknown)
    high = mean_c >= mobility.high_cost_per_m
    share_low = float(length[low].sum() / L) if L > 0 else 0.0
    share_high = float(length[high].sum() / L) if L > 0 else 0.0
    return Leg(index, rows + row_off, cols + col_off, L, float(step_cost.sum()), time_s, energy,
               share_low, share_high)


def leg_window(grid: RasterGrid, a: tuple[int, int], b: tuple[int, int], margin_px: int) -> Window:
    """The bounding window of two cells grown by ``margin_px``, clipped to the raster."""
    r0, r1 = min(a[0], b[0]) - margin_px, max(a[0], b[0]) + margin_px + 1
    c0, c1 = min(a[1], b[1]) - margin_px, max(a[1], b[1]) + margin_px + 1
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, grid.height), min(c1, grid.width)
    return Window(r0, c0, r1 - r0, c1 - c0)


def plan_route(grid: RasterGrid, waypoints: Sequence[tuple[int, int]], load: Callable[[Window], CostPatch], *,
               names: Sequence[str] | None = None, connectivity: int = 8, c_floor: float | None = None,
               mobility: MobilityProfile | None = None, c_unknown: float = 30.0, max_full_px: int = 16_000_000,
               margin_px: int | None = None, progress: Callable[[float, float], None] | None = None) -> Route:
    """Least-cost route through ``waypoints`` (raster cells), one leg per consecutive pair.

    Parameters
    ----------
    grid : RasterGrid
        The whole cost raster's grid (for per-row step lengths and window bounds).
    waypoints : sequence of (row, col)
        Start, via points, goal: at least two cells.
    load : callable(Window) -> CostPatch
        Returns the costs of a window (the pipeline reads the raster and applies the zones).
    names : sequence of str, optional
        How to name each waypoint in messages (e.g. ``"start (-66.1, 45.9)"``).
    connectivity : {8, 16}
    c_floor : float, optional
        Lower bound of any cost outside a read window; needed for windowed reads (default: the
        smallest cost of the window, which is exact only if the window holds the raster's minimum).
    mobility : MobilityProfile, optional
        Speed, energy and battery (default: the documented profile defaults).
    c_unknown : float
        The cost of unknown ground (for the low-confidence share).
    max_full_px : int
        Rasters up to this many pixels are read whole; larger ones by growing windows.
    margin_px : int, optional
        Initial window margin around a leg's ends (default: half the leg's extent, at least 128).

    Raises
    ------
    InputError
        Fewer than two waypoints.
    NoRouteError
        A leg's goal is unreachable; the message says which leg and what blocks it.
    """
    mobility = mobility or MobilityProfile()
    if len(waypoints) < 2:
        raise InputError("a route needs at least a start and a goal")
    names = list(names) if names is not None else [f"waypoint {i}" for i in range(len(waypoints))]
    dx_all, dy_all = grid.search_step_lengths_m()
    spread_all = ground_steps(grid, grid.full_window()).spread
    # lower bounds of the step lengths anywhere in the raster (for windows' certification)
    step_floor = (float(dx_all.min()) * (1 - spread_all), float(dy_all.min()) * (1 - spread_all))
    whole = grid.height * grid.width <= max_full_px
    legs = []
    n_legs = len(waypoints) - 1
    for i in range(n_legs):
        a, b = tuple(map(int, waypoints[i])), tuple(map(int, waypoints[i + 1]))
        extent = max(abs(a[0] - b[0]), abs(a[1] - b[1]))
        margin = margin_px if margin_px is not None else max(128, extent // 2)
        frontier, prev, grown = None, None, 0
        while True:
            win = grid.full_window() if whole else leg_window(grid, a, b, margin)
            patch = load(win)
            open_sides = (win.row_off > 0, win.row_off + win.height < grid.height,
                          win.col_off > 0, win.col_off + win.width < grid.width)
            # per-row steps of the whole raster (not of the window): a grown window's edges cost the same,
            # so the search carries on in it instead of starting again
            dx_w, dy_w = dx_all[win.row_off:win.row_off + win.height], dy_all[win.row_off:win.row_off + win.height]
            la = (a[0] - win.row_off, a[1] - win.col_off)
            lb = (b[0] - win.row_off, b[1] - win.col_off)
            at = (0, 0) if prev is None else (prev.row_off - win.row_off, prev.col_off - win.col_off)
            try:
                res: SearchResult = search(patch.cost, la, lb, dx_m=dx_w, dy_m=dy_w,
                                           connectivity=connectivity,
                                           c_floor=c_floor if any(open_sides) else None,
                                           step_floor_m=step_floor,
                                           open_sides=open_sides, keep_frontier=any(open_sides),
                                           resume=frontier, resume_at=at)
            except NoRouteError:
                raise NoRouteError(_unreachable_message(patch, la, lb, names[i], names[i + 1], i)) from None
            if res.certified or not any(open_sides):
                break
            log.info("leg %d: a cheaper route may leave window %s; growing it and continuing the search", i + 1, win)
            frontier, prev, grown = res.frontier, win, grown + 1
            res = patch = None  # the frontier keeps what the continuation needs
            margin *= 2
        if not res.reached:
            raise NoRouteError(_unreachable_message(patch, la, lb, names[i], names[i + 1], i))
        measured_on = patch.cost if patch.raw is None else patch.raw
        step_m = grid.segment_lengths_m(res.path[:, 0] + win.row_off, res.path[:, 1] + win.col_off)
        leg = measure_path(measured_on, res.path[:, 0], res.path[:, 1], dx_m=dx_w, dy_m=dy_w,
                           mobility=mobility, c_unknown=c_unknown, index=i + 1, row_off=win.row_off,
                           col_off=win.col_off, step_m=step_m)
        legs.append(dataclasses.replace(leg, window=win, expanded=res.expanded, windows_grown=grown))
        log.info("leg %d: %.0f m, cost %.1f, %d expansions in a %dx%d window", i + 1, leg.length_m, leg.cost,
                 res.expanded, win.height, win.width)
        if progress is not None:
            progress(i + 1, n_legs)
    battery = mobility.battery_kwh * 3600.0
    return Route(tuple(legs), battery, battery * (1 - mobility.reserve))


def _unreachable_message(patch: CostPatch, a, b, name_a: str, name_b: str, i: int) -> str:
    from scipy.ndimage import label
    eight = np.ones((3, 3), dtype=bool)

    def connected(blocked: np.ndarray) -> bool:
        lab, _ = label(~blocked, structure=eight)
        return lab[a] != 0 and lab[a] == lab[b]

    ground = patch.ground_blocked
    if not connected(ground):
        why = "impassable or nodata ground"
    elif not connected(ground | patch.excluded):
        why = "exclusion zones"
    elif not connected(ground | patch.excluded | patch.outside_safety):
        why = "the safety-zone limits (no connection stays inside them)"
    else:
        why = "impassable ground (knight moves need their four cells passable)"
    return (f"goal unreachable: blocked by {why} on leg {i + 1} from {name_a} to {name_b}; "
            "move the points, add a via point on the far side, or change the zones")
