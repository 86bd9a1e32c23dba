"""What a route risks: expected metres on each class, hazard probabilities met, the riskiest spots (pure numpy).

The route's cost is an expectation over the calibrated class probabilities; this report says where the
route gambles. For a route through pixel path ``u_0 .. u_n`` with steps ``i`` of ground length
``len_i`` (metres, :meth:`geonav.grid.RasterGrid.segment_lengths_m`: the geodesic between the pixel
centres, so the lengths add up to the route's ``length_m``) and a step's probability of class ``k``
taken as the router takes a step's cost (the mean over the cells the step crosses: its two ends, or
the four cells of a knight move, :mod:`geonav.core.astar`):

* **expected metres** on class ``k``: ``Σ_i len_i · p̄_k,i`` — the metres the route is expected to
  drive on that class (for exclusive classes they add up to the length);
* **hazard probability** of a pixel: the largest probability of any hazard class there (the
  profile's ``[cost.hazards]`` classes, or, when it names none, its classes of positive weight);
  ``hazard_p_max`` is the largest met on any cell the route crosses, and ``hazard_m_p10`` /
  ``hazard_m_p25`` / ``hazard_m_p50`` the metres of steps whose (mean) hazard probability is at least
  0.10 / 0.25 / 0.50;
* **share of low-confidence metres**: the route's ``share_low_confidence`` (cost near ``c_unknown``);
* **risk points**: the N riskiest spots along the route for the operator to check on the orthophoto:
  greedily the cell of highest hazard probability, then the highest at least ``points_apart_m``
  (default 20 m, ground distance) from every spot already taken, ... — local maxima of the hazard
  probability along the route, each with its probability, class, leg and distance along the route.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from geonav.core.route import Route
from geonav.errors import InputError
from geonav.grid import RasterGrid

__all__ = ["HAZARD_THRESHOLDS", "LegRisk", "RiskPoint", "RouteRisk", "route_risk", "hazard_classes",
           "path_steps", "with_risk"]

#: Hazard probabilities whose metres the report counts (``hazard_m_p10``, ``hazard_m_p25``, ``hazard_m_p50``).
HAZARD_THRESHOLDS = (0.1, 0.25, 0.5)

#: probabilities at pixel cells: ``sample(rows, cols) -> (K, n)`` float32 (NaN = nodata)
Sampler = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LegRisk:
    """The risk report of one leg (``leg`` >= 1) or of the whole route (``leg`` 0).

    Attributes
    ----------
    leg : int
    length_m : float
        Ground length (the leg's ``length_m``).
    expected_m : dict of str -> float
        Expected metres on each class.
    hazard_classes : tuple of str
        The classes counted as hazards (empty: no hazard figures).
    hazard_p_max : float or None
        Largest hazard probability on a cell the route crosses.
    hazard_m : dict of float -> float, or None
        Metres of steps with hazard probability >= each of :data:`HAZARD_THRESHOLDS`.
    share_low_confidence : float
        Share of the length over low-confidence ground (as in the route's properties).
    """

    leg: int
    length_m: float
    expected_m: dict
    hazard_classes: tuple[str, ...]
    hazard_p_max: float | None
    hazard_m: dict | None
    share_low_confidence: float

    def properties(self) -> dict:
        """The GeoJSON properties this report adds to its leg's (or the route's) feature."""
        d: dict = {f"expected_m_{n}": round(float(v), 2) for n, v in self.expected_m.items()}
        d["hazard_classes"] = ",".join(self.hazard_classes)
        if self.hazard_p_max is not None:  # no hazard classes: no hazard figures (not nulls: GeoPackage columns)
            d["hazard_p_max"] = round(float(self.hazard_p_max), 4)
            for t in HAZARD_THRESHOLDS:
                d[_m_key(t)] = round(float(self.hazard_m[t]), 2)
        return d


@dataclass(frozen=True)
class RiskPoint:
    """One of the riskiest spots along a route: pixel ``row``, ``col`` of the grid, its hazard
    ``probability`` and ``class_name``, the ``leg`` and the distance ``along_m`` from the route's start."""

    rank: int
    row: int
    col: int
    probability: float
    class_name: str
    leg: int
    along_m: float

    def properties(self) -> dict:
        return {"rank": self.rank, "hazard_p": round(float(self.probability), 4), "class": self.class_name,
                "leg": self.leg, "along_m": round(float(self.along_m), 1)}


@dataclass(frozen=True)
class RouteRisk:
    """The risk report of a route: ``legs`` (one :class:`LegRisk` each), ``route`` (the whole route,
    ``leg`` 0) and ``points`` (the riskiest spots, highest first)."""

    legs: tuple[LegRisk, ...]
    route: LegRisk
    points: tuple[RiskPoint, ...] = ()

    @property
    def hazard_classes(self) -> tuple[str, ...]:
        return self.route.hazard_classes


def hazard_classes(class_names: Sequence[str], *, hazards: Mapping[str, float] | Sequence[str] | None = None,
                   weights: Mapping[str, float] | None = None) -> tuple[str, ...]:
    """The classes a risk report counts as hazards: ``hazards`` if it names any, else the classes of
    positive weight in ``weights``, else none.

    Raises
    ------
    InputError
        A hazard class ``class_names`` lacks.

    Examples
    --------
    >>> hazard_classes(("building", "other"), weights={"building": 30.0, "other": -25.0})
    ('building',)
    >>> hazard_classes(("water", "road", "trees"), hazards={"water": 0.3, "trees": 0.8})
    ('water', 'trees')
    """
    names = tuple(class_names)
    chosen = list(hazards) if hazards else [n for n in names if weights and float(weights.get(n, 0.0)) > 0]
    unknown = [n for n in chosen if n not in names]
    if unknown:
        raise InputError(f"`hazards` names class(es) {unknown} that the probabilities do not have (they have "
                         f"{list(names)})", param="hazards")
    return tuple(n for n in names if n in chosen)


def path_steps(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cells each step of a pixel path crosses, as the router prices a step.

    Returns ``(cell_rows, cell_cols, members)``: the path's vertices first (``n``), then the two middle
    cells of each knight move; ``members`` (n − 1, 4) indexes, for each step, its cells in that list
    (two ends, then the two middle cells of a knight move, or the ends repeated for other steps, so a
    mean over the four is the step's mean either way).
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    n = rows.size
    dr, dc = np.diff(rows), np.diff(cols)
    steps = np.arange(n - 1)
    members = np.stack([steps, steps + 1, steps, steps + 1], axis=1)
    knight = (np.abs(dr) + np.abs(dc)) == 3
    if not knight.any():
        return rows, cols, members
    r0, c0, kr, kc = rows[:-1][knight], cols[:-1][knight], dr[knight], dc[knight]
    one_row = np.abs(kr) == 1
    ar = np.where(one_row, r0, r0 + kr // 2)
    ac = np.where(one_row, c0 + kc // 2, c0)
    br = np.where(one_row, r0 + kr, r0 + kr // 2)
    bc = np.where(one_row, c0 + kc // 2, c0 + kc)
    m = int(knight.sum())
    members[knight, 2] = n + np.arange(m)
    members[knight, 3] = n + m + np.arange(m)
    return np.concatenate([rows, ar, br]), np.concatenate([cols, ac, bc]), members


def route_risk(route: Route, probs, grid: RasterGrid, *, class_names: Sequence[str] | None = None,
               hazards: Mapping[str, float] | Sequence[str] | None = None, profile=None, points: int = 0,
               points_apart_m: float = 20.0) -> RouteRisk:
    """The risk report of a route (see the module docstring): per leg, for the whole route, risk points.

    Parameters
    ----------
    route : Route
        From :func:`geonav.route_on_array` (or any router of this package), on ``grid``.
    probs : Probabilities, ndarray (K, H, W) or callable
        The calibrated probabilities behind the route's cost, on ``grid``; or
        ``sample(rows, cols) -> (K, n)`` giving them at pixel cells (a reader of a probability raster).
    grid : RasterGrid
        The grid of the route's pixel rows and columns.
    class_names : sequence of str, optional
        Needed for a plain array or a sampler (a :class:`~geonav.core.cost.Probabilities` carries its own).
    hazards : mapping or sequence of str, optional
        The hazard classes (e.g. a profile's ``[cost.hazards]``); default: ``profile``'s hazards, or its
        classes of positive weight; without either, no hazard figures.
    profile : CostProfile or MissionProfile, optional
    points : int
        How many risk points to return (0: none).
    points_apart_m : float
        Least ground distance between two risk points, metres.

    Returns
    -------
    RouteRisk

    Raises
    ------
    InputError
        Probabilities of the wrong shape, NaN (nodata) on the route (not the probabilities behind its
        cost), unknown hazard classes, bad ``points``.

    Examples
    --------
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import Probabilities, RasterGrid, route_on_array
    >>> grid = RasterGrid(3, 41, Affine(1.0, 0, 500000.0, 0, -1.0, 5000003.0), CRS.from_epsg(32633))
    >>> b = np.zeros((3, 41), np.float32); b[:, 10] = 0.4; b[:, 30] = 0.2        # two doubtful columns
    >>> probs = Probabilities(np.stack([b, 1 - b]), ("building", "other"), method="B")
    >>> route = route_on_array(np.ones((3, 41), np.float32), grid, [grid.xy(1, 0), grid.xy(1, 40)])
    >>> risk = route_risk(route, probs, grid, hazards=["building"], points=2)
    >>> risk.route.expected_m                      # 40 m: 0.4 + 0.2 m expected on buildings
    {'building': 0.6..., 'other': 39.4...}
    >>> risk.route.hazard_p_max, round(risk.route.hazard_m[0.1], 1), risk.route.hazard_m[0.25]  # 4 steps >= 0.1
    (0.4..., 4.0, 0.0)
    >>> [(p.rank, round(p.probability, 2), p.class_name, round(p.along_m)) for p in risk.points]
    [(1, 0.4, 'building', 10), (2, 0.2, 'building', 30)]
    """
    names, sample = _sampler(probs, grid, class_names)
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 0:
        raise InputError(f"`risk_points` {points!r} must be a whole number >= 0", param="risk_points")
    if not (math.isfinite(points_apart_m) and points_apart_m >= 0):
        raise InputError(f"`points_apart_m` {points_apart_m!r} must be a distance >= 0 in metres")
    prof = getattr(profile, "cost", profile)
    if not hazards and prof is not None:
        hazards = dict(getattr(prof, "hazards", {}) or {})
    weights = dict(getattr(prof, "weights", {}) or {}) if prof is not None else None
    hz = hazard_classes(names, hazards=hazards, weights=weights)
    hz_idx = np.array([names.index(n) for n in hz], dtype=np.int64)
    legs, cand = [], []
    along0 = 0.0
    for lg in route.legs:
        rr, cc, members = path_steps(lg.rows, lg.cols)
        P = np.asarray(sample(rr, cc), dtype=np.float64)
        if P.shape != (len(names), rr.size):
            raise InputError(f"probability sampler returned shape {P.shape}; expected {(len(names), rr.size)}")
        if np.isnan(P).any():
            bad = int(np.isnan(P).any(axis=0).sum())
            raise InputError(f"the probabilities are nodata at {bad} pixel(s) the route crosses (e.g. row {int(rr[np.isnan(P).any(axis=0)][0])}, "
                             f"col {int(cc[np.isnan(P).any(axis=0)][0])}): they are not the probabilities behind the route's cost")
        step_m = grid.segment_lengths_m(lg.rows, lg.cols) if lg.rows.size > 1 else np.zeros(0)
        p_step = P[:, members].mean(axis=2) if members.size else np.zeros((len(names), 0))   # (K, steps)
        expected = {n: float(p_step[k] @ step_m) for k, n in enumerate(names)}
        if hz:
            h_cell = P[hz_idx].max(axis=0)
            h_step = h_cell[members].mean(axis=1) if members.size else np.zeros(0)
            h_max = float(h_cell.max())
            h_m = {t: float(step_m[h_step >= t].sum()) for t in HAZARD_THRESHOLDS}
            k_cell = hz_idx[np.argmax(P[hz_idx], axis=0)]
            cum = np.concatenate([[0.0], np.cumsum(step_m)])
            knight = members[:, 2] >= lg.rows.size
            mid = cum[:-1][knight] + step_m[knight] / 2          # a knight move's middle cells: half-way
            at = np.concatenate([cum, mid, mid])
            cand.append((rr, cc, h_cell, k_cell, np.full(rr.size, lg.index), along0 + at))
        else:
            h_max, h_m = None, None
        legs.append(LegRisk(int(lg.index), float(lg.length_m), expected, hz, h_max, h_m,
                            float(lg.share_low_confidence)))
        along0 += float(step_m.sum())
    whole = LegRisk(0, route.total("length_m"),
                    {n: float(sum(lr.expected_m[n] for lr in legs)) for n in names}, hz,
                    max(lr.hazard_p_max for lr in legs) if hz else None,
                    {t: float(sum(lr.hazard_m[t] for lr in legs)) for t in HAZARD_THRESHOLDS} if hz else None,
                    route.share("share_low_confidence"))
    pts = _risk_points(cand, names, grid, points, points_apart_m) if hz and points else ()
    return RouteRisk(tuple(legs), whole, pts)


def with_risk(route: Route, report: RouteRisk) -> Route:
    """The route with the report's properties on each leg and on the whole route (as the GeoJSON
    :func:`geonav.write_route` writes them)."""
    import dataclasses
    if len(report.legs) != len(route.legs):
        raise InputError(f"risk report of {len(report.legs)} legs for a route of {len(route.legs)}")
    legs = tuple(dataclasses.replace(lg, risk=lr.properties()) for lg, lr in zip(route.legs, report.legs))
    return dataclasses.replace(route, legs=legs, risk=report.route.properties())


def _risk_points(cand, names, grid: RasterGrid, n_points: int, apart_m: float) -> tuple[RiskPoint, ...]:
    rr = np.concatenate([c[0] for c in cand])
    cc = np.concatenate([c[1] for c in cand])
    h = np.concatenate([c[2] for c in cand])
    k = np.concatenate([c[3] for c in cand])
    leg = np.concatenate([c[4] for c in cand])
    along = np.concatenate([c[5] for c in cand])
    dx_all, dy_all = grid.step_lengths_m()
    order = np.lexsort((along, -h))       # highest probability first; the earliest along the route on ties
    alive = h > 0
    out: list[RiskPoint] = []
    for i in order:
        if len(out) >= n_points:
            break
        if not alive[i]:
            continue
        out.append(RiskPoint(len(out) + 1, int(rr[i]), int(cc[i]), float(h[i]), names[int(k[i])], int(leg[i]),
                             float(along[i])))
        dx, dy = float(dx_all[rr[i]]), float(dy_all[rr[i]])
        near = ((cc - cc[i]) * dx) ** 2 + ((rr - rr[i]) * dy) ** 2 < apart_m ** 2
        alive &= ~near
    return tuple(out)


def _sampler(probs, grid: RasterGrid, class_names) -> tuple[tuple[str, ...], Sampler]:
    from geonav.core.cost import Probabilities
    if isinstance(probs, Probabilities):
        names, values = probs.class_names, probs.values
    elif callable(probs):
        if class_names is None:
            raise InputError("`class_names` is needed with a probability sampler", param="class_names")
        return tuple(class_names), probs
    else:
        if class_names is None:
            raise InputError("`class_names` is needed for a plain probability array (or pass the Probabilities "
                             "that classify_array returns)", param="class_names")
        names, values = tuple(class_names), np.asarray(probs)
    if values.ndim != 3 or values.shape[0] != len(names) or values.shape[1:] != grid.shape:
        raise InputError(f"probabilities of shape {values.shape} do not fit {len(names)} classes on the route's "
                         f"{grid.shape} grid", param="probs")
    return tuple(names), lambda r, c: values[:, r, c]


def _m_key(t: float) -> str:
    return f"hazard_m_p{int(round(t * 100)):02d}"
