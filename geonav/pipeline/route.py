"""``route`` and ``estimate``: a cost GeoTIFF + waypoints + zones -> route GeoJSON with time and energy.

:func:`route_on_raster` is the one call the CLI (and the demo) makes to plan a route;
:func:`estimate_route` re-measures a written route on a cost raster with a (possibly different) profile.

Chains :func:`geonav.io.rasters.open_raster` (windowed reads of the cost raster),
:func:`geonav.io.zonefile.read_zones` (zones in the raster CRS), :func:`geonav.core.zones.rasterize_zones`
and :func:`geonav.core.zones.apply_zones` (per window), :func:`geonav.core.route.plan_route` (exact search
per leg, windows grown on demand) and :func:`geonav.io.geojson.write_route`.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from pyproj import CRS, Transformer

import contextlib

from geonav.config import MissionProfile, check_risk
from geonav.io.costfile import pricing_of_tags
from geonav.io.profiles import load_profile
from geonav.core.blocks import read_array_window
from geonav.core.route import CostPatch, Leg, Route, measure_path, plan_route
from geonav.errors import ExtentError, InputError, NoRouteError
from geonav.grid import RasterGrid, Window
from geonav.io.geojson import read_route, risk_points_path, write_risk_points, write_route
from geonav.io.costfile import check_cost_raster as _check_cost_raster
from geonav.io.rasters import open_raster, read_window
from geonav.pipeline.risk import ProbsRaster, check_behind, find_probs, read_cells, report_risk

log = logging.getLogger(__name__)

__all__ = ["RouteSummary", "route_on_raster", "route_on_array", "estimate_route", "parse_xy", "read_points",
           "waypoints_from", "zoned_patch", "to_cells"]

ProgressFn = Callable[[float, float], None]


@dataclass(frozen=True)
class RouteSummary:
    """What :func:`route_on_raster` / :func:`estimate_route` computed (and wrote, if ``out_path``)."""

    route: Route
    grid: RasterGrid
    waypoint_names: tuple[str, ...]
    out_path: str | None = None
    gpkg_path: str | None = None
    read_px: int = 0
    #: the risk report (:class:`geonav.core.risk.RouteRisk`), or None with ``risk_note`` saying why
    risk: object | None = None
    risk_note: str = ""
    risk_points_path: str | None = None
    probs_path: str | None = None


def parse_xy(text: str, param: str) -> tuple[float, float]:
    """``"X,Y"`` -> ``(x, y)``; refuse anything else, naming the parameter (``start``, ``via``, ``goal``)."""
    parts = str(text).replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError
    except ValueError:
        raise InputError(f"`{param}` {text!r} is not X,Y; give two numbers in `crs` order, e.g. `{param}` -66.65,45.95 "
                         "(lon,lat for EPSG:4326)", param=param) from None
    return x, y


def read_points(path: str | os.PathLike, order_field: str, *, points_crs=None) -> tuple[list[tuple[float, float]], CRS, list[str]]:
    """Waypoints from a point file ordered by ``order_field`` (ascending): ``(xy list, crs, names)``."""
    from geonav.io.vectors import missing_field_message, read_layer
    import shapely
    path = os.fspath(path)
    geoms, attrs, crs, fields = read_layer(path, labels_crs=points_crs, crs_param="zones_crs")
    if order_field not in fields:
        raise InputError(missing_field_message(path, order_field, fields, "pass `order_field` FIELD"),
                         param="order_field")
    types = shapely.get_type_id(geoms)
    if geoms.size < 2 or not np.all(types == 0):
        raise InputError(f"{path}: waypoints must be at least two Point features (found {geoms.size} feature(s) "
                         f"of types {sorted(set(shapely.get_type_id(geoms).tolist()))}); give a point layer")
    try:
        order = np.asarray(attrs[order_field], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: field {order_field!r} must hold numbers (the visiting order)") from None
    if np.isnan(order).any() or len(set(order.tolist())) != order.size:
        raise InputError(f"{path}: field {order_field!r} has empty or repeated values; give each point its own order number")
    idx = np.argsort(order, kind="stable")
    xy = [(float(shapely.get_x(geoms[i])), float(shapely.get_y(geoms[i]))) for i in idx]
    names = [f"point {order_field}={order[i]:g}" for i in idx]
    return xy, crs, names


def waypoints_from(*, start=None, goal=None, via=(), crs="EPSG:4326", points=None, order_field=None,
                   zones_crs=None) -> tuple[list[tuple[float, float]], CRS, list[str]]:
    """Waypoints ``(xy list, crs, names)`` from ``start``/``via``/``goal`` in ``crs`` or a point file.

    Raises
    ------
    InputError
        Both or neither forms given, a missing ``order_field``, an unknown CRS.
    """
    if points is not None:
        if start is not None or goal is not None or via:
            raise InputError("give either `points` FILE `order_field` F or `start`/`via`/`goal`, not both")
        if not order_field:
            raise InputError(f"`points` {points} needs `order_field` FIELD (the visiting order)")
        xy, pts_crs, names = read_points(points, order_field, points_crs=zones_crs)
    else:
        if start is None or goal is None:
            raise InputError("a route needs `start` X,Y and `goal` X,Y (or `points` FILE `order_field` F)")
        xy = [tuple(start)] + [tuple(v) for v in via] + [tuple(goal)]
        names = ([f"start {_fmt_xy(start)}"] + [f"via {i + 1} {_fmt_xy(v)}" for i, v in enumerate(via)]
                 + [f"goal {_fmt_xy(goal)}"])
        try:
            pts_crs = CRS.from_user_input(crs)
        except Exception:
            raise InputError(f"`crs` {crs!r} is not a CRS pyproj understands; use e.g. `crs` EPSG:4326") from None
    return xy, pts_crs, names


def route_on_raster(cost_path: str | os.PathLike, *, start: tuple[float, float] | None = None,
                    goal: tuple[float, float] | None = None, via: Sequence[tuple[float, float]] = (),
                    crs: str | CRS = "EPSG:4326", points: str | os.PathLike | None = None,
                    order_field: str | None = None, exclude: Sequence[str | os.PathLike] = (),
                    safety: Sequence[str | os.PathLike] = (), zones_crs=None, margin_m: float = 0.0,
                    profile: str | os.PathLike | MissionProfile | None = None, connectivity: int = 8,
                    out: str | os.PathLike | None = None, gpkg: str | os.PathLike | None = None,
                    max_full_px: int = 16_000_000, allow_low_cost: bool = False,
                    progress: ProgressFn | None = None, probs: str | os.PathLike | None = None,
                    risk: float | None = None, risk_points: int = 0) -> RouteSummary:
    """Plan the least-cost route through waypoints on a cost GeoTIFF and write it as GeoJSON.

    With the probabilities behind the cost raster (``probs``, or the probability GeoTIFF its
    ``lrnav_probs`` tag names, which classify with ``cost_path`` and ``costmap`` record) every leg and the
    route carry a risk report (:mod:`geonav.core.risk`); without them the route is planned as always
    and ``risk_note`` says why there is none.

    Parameters
    ----------
    cost_path : path-like
        Float cost-per-metre GeoTIFF; nodata, ``inf`` and ``NaN`` pixels are impassable.
    start, goal, via : (x, y) in ``crs``
        Waypoints (``via`` in visiting order). Alternatively ``points`` + ``order_field``.
    crs : CRS-like
        CRS of ``start``/``goal``/``via`` (default EPSG:4326, x = lon, y = lat).
    points, order_field : path-like, str
        A point file whose features, sorted by ``order_field``, are start, vias, goal.
    exclude, safety : sequence of path-like
        Vector files of exclusion zones (never entered) and safety zones (travel only inside their union).
    zones_crs : CRS-like, optional
        CRS to assume for zone or point files that have none.
    margin_m : float
        Soft margin around exclusion zones, metres (cost raised there; see :mod:`geonav.core.zones`).
    profile : path-like or MissionProfile, optional
        Mission profile: ``c_unknown``, ``c_min`` (the cost floor) and mobility (time, energy, battery).
    connectivity : {8, 16}
    out, gpkg : path-like, optional
        Route GeoJSON (EPSG:4326) and optional GeoPackage (raster CRS), written atomically.
    max_full_px : int
        Rasters up to this size are read whole; larger ones in windows grown around each leg.
    allow_low_cost : bool
        Accept a cost raster whose values all lie in [0, 1] with some below ``c_min`` (by default refused:
        it looks like a probability raster).
    probs : path-like, optional
        The probability GeoTIFF the cost raster was made from (default: the one it records).
    risk : float, optional
        Re-price with this risk λ >= 0: the costs come from the probabilities behind the cost raster,
        priced with its recorded weights, ``c_unknown``, ``c_min`` and hazard limits and this λ (the
        route ``costmap`` with ``risk`` would give, without writing a cost raster).
    risk_points : int
        Also write the ``risk_points`` riskiest spots of the route (``<out>_risk.geojson`` and its QGIS
        ``.qml``; needs ``out`` and the probabilities).

    Returns
    -------
    RouteSummary

    Raises
    ------
    InputError
        Bad points (outside the raster, on impassable ground, in an exclusion zone, outside the safety
        zones), bad options; ``risk`` or ``risk_points`` with a cost raster that has no probabilities
        behind it. The message names the point and the reason.
    NoRouteError
        ``goal unreachable: blocked by ...``.
    RasterReadError, VectorReadError, MissingCRS, ConfigError

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, route_on_raster
    >>> from geonav.io.geotiff import write_geotiff
    >>> tmp = tempfile.mkdtemp()
    >>> grid = RasterGrid(40, 60, Affine(1.0, 0, 500000.0, 0, -1.0, 5000040.0), CRS.from_epsg(32619))
    >>> write_geotiff(os.path.join(tmp, "cost.tif"), np.full((1, 40, 60), 2.0, np.float32), grid)
    >>> summary = route_on_raster(os.path.join(tmp, "cost.tif"), start=grid.xy(20, 0), goal=grid.xy(20, 59),
    ...                           crs="EPSG:32619", out=os.path.join(tmp, "route.geojson"))
    >>> round(summary.route.total("length_m"), 1), round(summary.route.total("cost"), 0)   # ~1 m steps, cost 2/m
    (59.0, 118.0)
    """
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    if connectivity not in (8, 16):
        raise InputError(f"`connectivity` {connectivity!r}; use 8 or 16")
    if not (margin_m >= 0 and math.isfinite(margin_m)):
        raise InputError(f"`margin_m` {margin_m:g} must be a distance >= 0 in metres, e.g. `margin_m` 20")
    if risk is not None:
        check_risk(risk, error=InputError)
    _check_risk_points(risk_points, out)
    cost_path = os.fspath(cost_path)
    xy, pts_crs, names = waypoints_from(start=start, goal=goal, via=via, crs=crs, points=points,
                                        order_field=order_field, zones_crs=zones_crs)
    _warm_up_search()  # not joined: the first search waits on numba's compiler lock if it must
    with open_raster(cost_path, bands=[1]) as src, contextlib.ExitStack() as stack:
        grid = src.grid
        # a raster searched whole is read once: the check judges those pixels (no decimated second
        # decode of the file) and every leg's search gets them (read straight into a search buffer)
        whole = read_whole(src.dataset, grid, max_full_px, risk)
        _check_cost_raster(src.dataset, cost_path, c_min=prof.cost.c_min, allow_low_cost=allow_low_cost,
                           values=None if whole is None else whole[0][0], valid=None if whole is None else whole[1])
        tags = src.dataset.tags()
        try:
            recorded = pricing_of_tags(tags)
        except InputError as exc:  # hand-edited tags: route as before, without their pricing
            log.warning("%s: %s", cost_path, exc)
            recorded = None
        probs_path, how = find_probs(cost_path, tags, probs)
        if probs_path is None and (risk is not None or risk_points):
            which = "`risk`" if risk is not None else "`risk_points`"
            raise InputError(f"{which} needs the probabilities behind {cost_path}, but {how}; pass `probs` PROBS.tif "
                             "(the probability GeoTIFF classify wrote), or plan from imagery (`model` and `image`)",
                             param="risk" if risk is not None else "risk_points")
        sampler = None
        if probs_path is not None:
            try:
                sampler = stack.enter_context(ProbsRaster(probs_path, grid, what=cost_path))
            except InputError as exc:  # a recorded file that no longer fits: plan without a report
                if how == "given" or risk is not None or risk_points:
                    raise
                log.warning("no risk report: %s", exc)
                probs_path, how = None, str(exc)
        pricing = None
        if risk is not None:
            if recorded is None:
                raise InputError(f"{cost_path} does not record the profile it was priced with (lrnav_weights, ...), so "
                                 f"`risk` cannot re-price it; make it with 'lrnav-geo costmap PROBS `risk` ...'",
                                 param="risk")
            pricing = pricing_of_tags(tags, risk=risk, method=_method_for(sampler, risk))
        excl = _zones(exclude, grid, "exclusion", zones_crs)
        safe = _zones(safety, grid, "safety", zones_crs)
        read_px = [0]

        def load(win: Window) -> CostPatch:
            read_px[0] += win.height * win.width
            if pricing is not None:  # re-priced from the probabilities behind the cost raster
                return _patch(lambda w: sampler.window_cost(pricing, w), grid, cost_path, win, excl, safe, margin_m)
            if whole is not None and win == grid.full_window():
                return _patch(lambda w, out=None: whole, grid, cost_path, win, excl, safe, margin_m, finite_valid=True)
            return _patch(lambda w, out=None: read_window(src.dataset, w, bands=[1], out=out), grid, cost_path,
                          win, excl, safe, margin_m, into_buffer=src.dataset.dtypes[0] == "float32", finite_valid=True)

        hazards_on = (pricing or recorded).hazards if (pricing or recorded) is not None else {}
        with hazard_hint(hazards_on):
            cells = to_cells(xy, pts_crs, grid, names, cost_path, load)
            warn_margin(margin_m, grid, excl, cells)
            c_floor = _cost_floor(src.dataset, prof.cost.c_min) if pricing is None else pricing_floor(pricing)
            route = plan_route(grid, cells, load, names=names, connectivity=connectivity, c_floor=c_floor,
                               mobility=prof.mobility, c_unknown=prof.cost.c_unknown, max_full_px=max_full_px,
                               progress=progress)
        report, note = None, ("" if sampler is not None else how)
        if sampler is not None:
            base = recorded if recorded is not None else pricing
            why = None
            if base is not None:
                why = check_behind(sampler, sampler.class_names, base,
                                   lambda r, c: read_cells(src.dataset, [1], grid, r, c)[0], route,
                                   probs_path=probs_path, cost_path=cost_path)
            if why is not None and (how == "given" or risk is not None or risk_points):
                raise InputError(why + "; pass the right `probs`", param="probs")
            if why is not None:
                log.warning("no risk report: %s", why)
                note = why
            else:
                used = pricing or recorded
                if used is not None:
                    weights, hazards = dict(zip(used.class_names, used.weights.tolist())), used.hazards
                else:  # a cost raster that records no pricing: the profile's classes, where the file has them
                    weights = {k: v for k, v in prof.cost.weights.items() if k in sampler.class_names}
                    hazards = {k: v for k, v in prof.cost.hazards.items() if k in sampler.class_names}
                route, report = report_risk(route, sampler, sampler.class_names, grid, hazards=hazards,
                                            weights=weights, points=risk_points)
    meta = {"cost_raster": os.path.basename(cost_path), "raster_crs": _crs_name(grid.crs),
            "connectivity": connectivity, "profile": prof.source, "waypoints": names,
            "exclude": [os.path.basename(os.fspath(p)) for p in exclude],
            "safety": [os.path.basename(os.fspath(p)) for p in safety], "margin_m": margin_m}
    if pricing is not None:
        meta["risk"] = pricing.risk
        meta["hazards"] = pricing.hazards
    if report is not None:
        meta["risk_report"] = {"probs": os.path.basename(probs_path), "hazard_classes": list(report.hazard_classes)}
    pts_path = None
    if out is not None:
        write_route(out, route, grid, meta=meta, gpkg=gpkg)
        if risk_points and report is not None:
            pts_path, _ = write_risk_points(risk_points_path(out), report.points, grid,
                                            meta={"route": os.path.basename(os.fspath(out)), **meta["risk_report"]})
    return RouteSummary(route, grid, tuple(names), os.fspath(out) if out else None,
                        os.fspath(gpkg) if gpkg else None, read_px[0], report, note, pts_path, probs_path)


def route_on_array(cost: np.ndarray, grid: RasterGrid, waypoints: Sequence[tuple[float, float]], *,
                   exclude: Sequence | None = None, safety: Sequence | None = None, margin_m: float = 0.0,
                   connectivity: int = 8, profile: MissionProfile | str | os.PathLike | None = None,
                   waypoints_crs=None, names: Sequence[str] | None = None,
                   progress: ProgressFn | None = None) -> Route:
    """The exact least-cost route through waypoints on an in-memory cost array: no file, no option names.

    The same search, zones and measures as :func:`route_on_raster` (which reads the array from a
    cost GeoTIFF): step length in metres x mean of the two cells' costs.

    Parameters
    ----------
    cost : ndarray, shape (H, W)
        Cost per metre on ``grid`` (> 0); NaN and inf are impassable.
    grid : RasterGrid
        Georeferencing of ``cost``.
    waypoints : sequence of (x, y)
        Start, via points in order, goal, in ``grid.crs`` (or ``waypoints_crs``).
    exclude, safety : sequence of shapely geometries, optional
        Exclusion zones (never entered, nor any pixel touching them) and safety zones (travel only
        on pixels wholly inside their union), in ``grid.crs``.
    margin_m : float
        Soft margin around exclusion zones in metres: the cost rises up to x2 near them.
    connectivity : {8, 16}
    profile : MissionProfile or path-like, optional
        ``c_unknown`` and mobility for the time, energy and battery figures (default: the documented one).
    waypoints_crs : CRS-like, optional
        CRS of ``waypoints`` when it is not ``grid.crs`` (e.g. ``"EPSG:4326"``, x = lon, y = lat).
    names : sequence of str, optional
        Waypoint names for messages.

    Returns
    -------
    Route
        ``.legs`` (pixel ``rows``/``cols``, ``length_m``, ``cost``, ``time_s``, ``energy_kj``, ...),
        ``.rows``/``.cols`` of the whole route; write it with :func:`geonav.write_route`.

    Raises
    ------
    InputError
        A waypoint on impassable ground, in an exclusion zone or outside the safety zones; cost <= 0;
        bad parameters (named in ``param``).
    ExtentError
        A waypoint outside the grid.
    NoRouteError
        A leg's goal is unreachable.

    Examples
    --------
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, route_on_array
    >>> grid = RasterGrid(50, 50, Affine(1.0, 0, 500000.0, 0, -1.0, 5000050.0), CRS.from_epsg(32633))
    >>> cost = np.ones((50, 50), np.float32)
    >>> route = route_on_array(cost, grid, [grid.xy(0, 0), grid.xy(0, 49)])   # along the top row
    >>> round(route.legs[0].length_m, 1), int(route.rows.max())                 # 49 steps of ~1 m ground
    (49.0, 0)
    """
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    if connectivity not in (8, 16):
        raise InputError(f"`connectivity` {connectivity!r}; use 8 or 16", param="connectivity")
    if not (margin_m >= 0 and math.isfinite(margin_m)):
        raise InputError(f"`margin_m` {margin_m:g} must be a distance >= 0 in metres, e.g. `margin_m` 20",
                         param="margin_m")
    cost = np.asarray(cost)
    if cost.shape != grid.shape:
        raise InputError(f"`cost` of shape {cost.shape} does not match the grid's {grid.shape}", param="cost")
    if len(waypoints) < 2:
        raise InputError("`waypoints` needs at least a start and a goal", param="waypoints")
    pts_crs = grid.crs if waypoints_crs is None else CRS.from_user_input(waypoints_crs)
    xy = [(float(x), float(y)) for x, y in waypoints]
    if names is None:
        names = ([f"start {_fmt_xy(xy[0])}"] + [f"via {i + 1} {_fmt_xy(v)}" for i, v in enumerate(xy[1:-1])]
                 + [f"goal {_fmt_xy(xy[-1])}"])
    excl = np.asarray(list(exclude), dtype=object) if exclude is not None and len(exclude) else None
    safe = np.asarray(list(safety), dtype=object) if safety is not None and len(safety) else None
    data = cost.astype(np.float32, copy=False)[None]
    valid = np.ones(grid.shape, dtype=bool)

    def load(win: Window) -> CostPatch:
        return _patch(lambda w: read_array_window(data, valid, w), grid, "the cost array", win, excl, safe,
                      margin_m)

    cells = to_cells(xy, pts_crs, grid, names, "the cost array", load)
    warn_margin(margin_m, grid, excl, cells)
    finite = data[0][np.isfinite(data[0]) & (data[0] > 0)]
    c_floor = float(min(prof.cost.c_min, finite.min())) if finite.size else float(prof.cost.c_min)
    return plan_route(grid, cells, load, names=names, connectivity=connectivity, c_floor=c_floor,
                      mobility=prof.mobility, c_unknown=prof.cost.c_unknown, progress=progress)


def estimate_route(route_path: str | os.PathLike, cost_path: str | os.PathLike, *,
                   profile: str | os.PathLike | MissionProfile | None = None,
                   out: str | os.PathLike | None = None, allow_low_cost: bool = False) -> RouteSummary:
    """Time, energy and battery check of a written route on a cost raster, with a mission profile.

    Reads only the windows the legs cover. Optionally writes the route again with the new numbers.

    Raises
    ------
    VectorReadError, InputError
        Not a route file, or the route does not lie on this raster's pixel centres.
    ExtentError
        The route leaves the raster.
    """
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    rf = read_route(route_path)
    cost_path = os.fspath(cost_path)
    legs: list[Leg] = []
    with open_raster(cost_path, bands=[1]) as src:
        _check_cost_raster(src.dataset, cost_path, c_min=prof.cost.c_min, allow_low_cost=allow_low_cost)
        grid = src.grid
        tr = Transformer.from_crs(CRS.from_epsg(4326), grid.crs, always_xy=True)
        for i, (lonlat, props) in enumerate(rf.legs):
            x, y = tr.transform(lonlat[:, 0], lonlat[:, 1])
            rows, cols = grid.rowcol(x, y)
            if not np.all(grid.contains_rowcol(rows, cols)):
                raise ExtentError(f"{route_path}: leg {i + 1} leaves the cost raster {cost_path}; "
                                  "estimate it on the raster it was planned on")
            keep = np.ones(rows.size, dtype=bool)
            keep[1:] = (np.diff(rows) != 0) | (np.diff(cols) != 0)
            rows, cols = rows[keep], cols[keep]
            win = Window(max(rows.min() - 2, 0), max(cols.min() - 2, 0), 0, 0)
            win = Window(win.row_off, win.col_off, min(rows.max() + 3, grid.height) - win.row_off,
                         min(cols.max() + 3, grid.width) - win.col_off)
            data, valid = read_window(src.dataset, win, bands=[1])
            c = np.where(valid, data[0].astype(np.float32), np.float32(np.inf))
            dx, dy = grid.step_lengths_m(win)
            try:
                leg = measure_path(c, rows - win.row_off, cols - win.col_off, dx_m=dx, dy_m=dy,
                                   mobility=prof.mobility, c_unknown=prof.cost.c_unknown,
                                   index=int(props.get("leg", i + 1)) if str(props.get("leg", "")).isdigit() else i + 1,
                                   row_off=win.row_off, col_off=win.col_off,
                                   step_m=grid.segment_lengths_m(rows, cols))
            except InputError as exc:
                raise InputError(f"{route_path} on {cost_path}: {exc}") from None
            legs.append(leg)
    battery = prof.mobility.battery_kwh * 3600.0
    route = Route(tuple(legs), battery, battery * (1 - prof.mobility.reserve))
    if out is not None:
        meta = dict(rf.meta)
        meta["profile"] = prof.source
        write_route(out, route, grid, meta=meta)
    return RouteSummary(route, grid, tuple(), os.fspath(out) if out else None)


# --- helpers -------------------------------------------------------------------------------------
def _check_risk_points(risk_points, out) -> None:
    if isinstance(risk_points, bool) or not isinstance(risk_points, (int, np.integer)) or risk_points < 0:
        raise InputError(f"`risk_points` {risk_points!r} must be a whole number >= 0 (how many spots to write)",
                         param="risk_points")
    if risk_points and out is None:
        raise InputError("`risk_points` writes a layer beside the route file; give `output`", param="risk_points")


def _method_for(sampler, risk: float) -> str | None:
    """The method (A / B) the probabilities record, needed to re-price with ``risk`` > 0."""
    from geonav.pipeline.costmap import probs_method
    return probs_method(sampler.dataset.tags(), sampler.path, risk=risk)


def pricing_floor(pricing) -> float:
    """Lower bound of a pricing's costs for probabilities in [0, 1] (no calibration tables known): the
    floor of :func:`geonav.core.lazy.cost_floor` for independent bounds, with its risk and hazards."""
    from geonav.core.lazy import cost_floor
    return cost_floor(pricing.weights, pricing.c_unknown, pricing.c_min, exclusive=False, risk=pricing.risk,
                      method=pricing.method, hazard_limits=pricing.hazard_limits)


@contextlib.contextmanager
def hazard_hint(hazards: dict):
    """Add to "impassable ground" refusals that hazard pixels are impassable ground too."""
    try:
        yield
    except (InputError, NoRouteError) as exc:
        msg = str(exc)
        if not hazards or "impassable" not in msg:
            raise
        limits = ", ".join(f"{n} p >= {v:g}" for n, v in hazards.items())
        raise type(exc)(f"{msg} (hazard pixels, {limits}, are impassable ground too; raise the limit in the "
                        "profile's [cost.hazards] if that is too strict)", param=getattr(exc, "param", None)) from None


def warn_margin(margin_m: float, grid: RasterGrid, excl, cells) -> None:
    """Warn (once, naming the value) when the soft margin exceeds the raster's extent or the distance
    from the exclusion zones to the farthest waypoint: the margin then raises the cost of nearly every
    pixel on the way (up to x2), most likely a unit slip (100000 for 100 m)."""
    if not margin_m > 0 or excl is None or len(excl) == 0:
        return
    import shapely
    dx, dy = grid.step_lengths_m()
    extent_m = math.hypot(grid.width * float(np.mean(dx)), grid.height * float(np.mean(dy)))
    m_per_unit = float(np.mean(dx)) / abs(grid.res[0])
    x, y = grid.xy(np.array([c[0] for c in cells]), np.array([c[1] for c in cells]))
    zone = shapely.union_all(np.asarray(excl, dtype=object))
    far_m = float(np.max(shapely.distance(zone, shapely.points(np.asarray(x), np.asarray(y))))) * m_per_unit
    limits = [("the raster's extent", extent_m), ("the distance from the exclusion zones to the farthest waypoint", far_m)]
    over = [(what, v) for what, v in limits if margin_m > v]
    if over:
        what = " and ".join(f"{w} ({_fmt_m(v)})" for w, v in over)
        log.warning("`margin_m` %g m exceeds %s: the soft margin raises the cost of nearly every pixel on the "
                    "way (up to x2); is it in metres? (e.g. `margin_m` 20)", margin_m, what)


def _fmt_m(v: float) -> str:
    return f"{v / 1000:.1f} km" if v >= 1000 else f"{v:.0f} m"


def read_whole(dataset, grid: RasterGrid, max_full_px: int, risk):
    """``(data (1, H, W), valid)`` of a cost raster that :func:`plan_route` will search whole (at most
    ``max_full_px`` pixels, costs taken as they are: no ``risk`` re-pricing), read once into a search
    buffer for a float32 raster; else None (windows are read per leg)."""
    if risk is not None or grid.height * grid.width > max_full_px:
        return None
    out = None
    if dataset.dtypes[0] == "float32":
        from geonav.core.astar import cost_buffer
        out = cost_buffer(grid.height, grid.width)[None]
    return read_window(dataset, grid.full_window(), bands=[1], out=out)


def _warm_up_search():
    """Load the search's compiled kernels in a thread while the cost raster is opened and read."""
    import threading
    from geonav.core.astar import warm_up
    t = threading.Thread(target=warm_up, name="lrnav-numba-warm-up", daemon=True)
    t.start()
    return t


def _zones(paths, grid: RasterGrid, kind: str, zones_crs) -> np.ndarray | None:
    if not paths:
        return None
    from geonav.io.zonefile import read_zones  # shapely and the vector readers only when zones are given
    return np.concatenate([read_zones(p, grid, kind=kind, zones_crs=zones_crs) for p in paths])


def _patch(read, grid: RasterGrid, cost_path: str, win: Window, excl, safe, margin_m: float, *,
           into_buffer: bool = False, finite_valid: bool = False) -> CostPatch:
    """The searchable costs of a window: ``read(win[, out]) -> (data (1, h, w), valid (h, w))`` boundless.

    ``into_buffer``: a float32 raster is read straight into a search :func:`~geonav.core.astar.cost_buffer`
    (``read`` takes ``out=``), so the search needs no padded copy of it. ``finite_valid``: ``valid`` is
    False on every non-finite pixel already (:func:`~geonav.io.rasters.read_window`'s is)."""
    if into_buffer:
        from geonav.core.astar import cost_buffer
        data, valid = read(win, out=cost_buffer(win.height, win.width)[None])
    else:
        data, valid = read(win)
    raw = data[0] if data.dtype == np.float32 else data[0].astype(np.float32)
    ground = ~valid
    if not finite_valid:
        ground |= ~np.isfinite(raw)
    bad = valid & (raw <= 0)
    if bad.any():
        return zoned_patch(raw, ground, grid, win, excl, safe, margin_m, source=cost_path)  # raises, naming them
    if ground.any():
        np.copyto(raw, np.float32(np.inf), where=ground)  # our own buffer: no copy
    return zoned_patch(raw, ground, grid, win, excl, safe, margin_m, source=cost_path, checked=True)


def zoned_patch(raw: np.ndarray, ground: np.ndarray, grid: RasterGrid, win: Window, excl, safe, margin_m: float, *,
                source: str = "the cost raster", checked: bool = False) -> CostPatch:
    """The searchable :class:`CostPatch` of window ``win`` of ``grid``: raw costs ``(h, w)`` float32 with
    ``ground`` (h, w) impassable, exclusion/safety polygons (in the grid CRS) and the soft margin applied.
    ``raw`` is not modified (it may be a view of a larger array). ``checked``: the caller has made sure
    that no passable cost is <= 0 and that ``raw`` is ``inf`` wherever ``ground`` is (skips both passes).

    Raises
    ------
    InputError
        A passable cost <= 0.
    """
    bad = None if checked else ~ground & (raw <= 0)
    if bad is not None and bad.any():
        r, c = (int(v[0]) for v in np.nonzero(bad))
        raise InputError(f"{source}: cost <= 0 at {int(bad.sum())} pixel(s) of the part read for the route "
                         f"(smallest {float(raw[bad].min()):g}, e.g. row {win.row_off + r}, col {win.col_off + c}); "
                         "costs must be > 0 per metre: rebuild it with a cost floor c_min (lrnav-geo costmap applies it) or set them to nodata")
    if not checked and ground.any() and not np.all(np.isposinf(raw[ground])):
        raw = np.where(ground, np.float32(np.inf), raw).astype(np.float32, copy=False)
    if excl is None and safe is None:  # no zones: the raster's cost as it is, no copies
        none = np.broadcast_to(np.False_, raw.shape)
        return CostPatch(raw, ground, none, none, raw)
    from geonav.core.zones import apply_zones, rasterize_zones, window_margin_factor
    wgrid = grid.window_grid(win)
    zones = rasterize_zones(wgrid, exclude=excl, safety=safe)
    if margin_m > 0 and excl is not None:
        # zones up to margin_m outside the window count too; bounded memory whatever the margin
        cost = apply_zones(raw * window_margin_factor(grid, win, excl, margin_m), zones, grid=wgrid)
    else:
        cost = apply_zones(raw, zones, grid=wgrid)
    return CostPatch(cost, ground, zones.excluded, zones.outside_safety, raw)


def to_cells(xy, pts_crs: CRS, grid: RasterGrid, names, cost_path: str, load, *,
             what: str = "the cost raster") -> list[tuple[int, int]]:
    """Raster cells of the waypoints; refuse points outside ``grid``, on impassable ground or in zones."""
    tr = Transformer.from_crs(pts_crs, grid.crs, always_xy=True)
    cells = []
    for (x, y), name in zip(xy, names):
        if pts_crs.is_geographic and not (-180 <= x <= 360 and -90 <= y <= 90):
            hint = (f"if they are the raster's own coordinates, add `crs` {_crs_name(grid.crs)}"
                    if not grid.crs.is_geographic else "check the x,y order (lon,lat)")
            raise ExtentError(f"{name} is not a longitude,latitude (`crs` {_crs_name(pts_crs)} is in degrees: "
                              f"longitude within ±180, latitude within ±90); {hint}", param="crs")
        with np.errstate(invalid="ignore", over="ignore"):
            gx, gy = tr.transform(x, y)
        if not (math.isfinite(gx) and math.isfinite(gy)):
            raise ExtentError(f"{name} cannot be placed in the raster CRS {_crs_name(grid.crs)} (the point is outside "
                              f"where {_crs_name(pts_crs)} maps to it); check `crs` and the x,y order", param="crs")
        r, c = grid.rowcol(gx, gy)
        r, c = int(r), int(c)
        if not grid.contains_rowcol(r, c):
            b = grid.bounds
            where = f"{what} {cost_path}" if what else cost_path
            raise ExtentError(f"{name} is outside {where} (raster bounds {tuple(round(v, 1) for v in b)} "
                              f"in {_crs_name(grid.crs)}; the point is ({gx:.1f}, {gy:.1f}) there); check `crs` and the x,y order")
        p = load(Window(r, c, 1, 1))
        if p.ground_blocked[0, 0]:
            raise InputError(f"{name} is on nodata or impassable ground of {cost_path} (pixel row {r}, col {c}); move it")
        if p.excluded[0, 0]:
            raise InputError(f"{name} is inside an exclusion zone (pixel row {r}, col {c} touches it); move it out of the zone")
        if p.outside_safety[0, 0]:
            raise InputError(f"{name} is outside the safety zones (pixel row {r}, col {c} is not wholly inside them); move it inside")
        cells.append((r, c))
    return cells


def _cost_floor(dataset, c_min: float) -> float:
    """Lower bound of the raster's costs outside a read window.

    The profile's cost floor ``c_min``, or, for a cost raster written while classifying (``cost_path``) or by
    ``costmap`` (which record their weights, ``c_unknown``, ``c_min``, risk and hazards), the tightest bound
    those allow (:func:`pricing_floor`: ``c_unknown + Σ min(0, w_k)`` for probabilities in [0, 1] and no
    risk); lowered to the raster's recorded minimum (``STATISTICS_MINIMUM``) if that is lower."""
    floor = float(c_min)
    tags = dataset.tags()
    try:
        recorded = pricing_of_tags(tags)
        if recorded is not None:
            floor = pricing_floor(recorded)
    except (ValueError, TypeError, KeyError, InputError):
        floor = float(c_min)
    try:
        tag = dataset.tags(1).get("STATISTICS_MINIMUM")
        if tag is not None and 0 < float(tag) < floor:
            floor = float(tag)
    except (ValueError, TypeError):
        pass
    return floor


def _crs_name(crs: CRS) -> str:
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.name


def _fmt_xy(p) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"
