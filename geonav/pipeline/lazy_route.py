"""Routing from imagery: plan straight from imagery, classifying only the processing blocks the route needs.

Chains :func:`geonav.pipeline.classify.open_image_for` (the image fits the model),
:class:`geonav.pipeline.classify.BlockEngine` (the CNN on one processing block, halo included) with the
block cache of ``classify`` (the same keys, :func:`geonav.pipeline.classify.task_cache_key`, so blocks
are shared both ways), :class:`geonav.core.cost.Pricing` (risk and hazards included), the zones of ``route``
(:func:`geonav.pipeline.route.zoned_patch`) and :func:`geonav.core.lazy.route_lazily` (exact: the same
route and cost as classifying the whole image with a cost output followed by ``route``; see
:mod:`geonav.core.lazy`). Optionally writes a coverage GeoTIFF (one pixel per processing block: 0 not
classified, 1 classified by this run, 2 taken from the cache) and a quicklook PNG of it with the route.
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from affine import Affine
from pyproj import CRS

from geonav.config import MissionProfile
from geonav.core.lazy import NO_ZONES, LazyCost, LazyStats, WindowZones, cost_floor, probability_range, route_lazily
from geonav.errors import ConfigError, GeonavError, InputError, with_param_renamed
from geonav.grid import RasterGrid, Window
from geonav.io.profiles import load_profile
from geonav.pipeline.cache import DEFAULT_CACHE_LIMIT_BYTES, BlockCache

log = logging.getLogger(__name__)

__all__ = ["LazyRouteSummary", "route_from_image", "model_cost_floor", "window_zones", "summary_round_rows",
           "DEFAULT_ROUTE_BLOCK_PX"]

#: processing block side of a route from imagery in output pixels (rounded up to whole compute tiles)
DEFAULT_ROUTE_BLOCK_PX = 128

#: coverage raster values
NOT_CLASSIFIED, CLASSIFIED, FROM_CACHE = 0, 1, 2


@dataclass(frozen=True)
class LazyRouteSummary:
    """What :func:`route_from_image` computed and wrote.

    ``route``, ``grid`` (the cost grid: the image grid in dense mode), ``waypoint_names``, output
    paths, and ``stats`` (:class:`geonav.core.lazy.LazyStats`); ``classified_share`` is the share of the
    grid's pixels that were classified (now or from the cache); ``floor`` the cost per metre assumed
    for unclassified pixels.
    """

    route: object
    grid: RasterGrid
    waypoint_names: tuple[str, ...]
    stats: LazyStats
    blocks_classified: int
    blocks_from_cache: int
    classified_share: float
    floor: float
    block_px: int
    precision: str = "fp32"
    precision_reason: str = ""
    out_path: str | None = None
    gpkg_path: str | None = None
    coverage_path: str | None = None
    quicklook_path: str | None = None
    #: the risk report (:class:`geonav.core.risk.RouteRisk`) from the classified blocks' probabilities
    risk: object | None = None
    risk_points_path: str | None = None
    risk_note: str = ""

    def report(self) -> dict:
        """The figures recorded in the GeoJSON (``lrnav.lazy``) and printed by the CLI.

        ``classify_s_per_block``: the measured seconds per classified block (None when every block came
        from the cache); ``classify_all_estimate_s``: that rate times every block of the grid, an
        estimate of classifying the whole image first; ``per_round``: blocks, classify and search
        seconds of each search round."""
        s = self.stats
        per_block = s.classify_s / self.blocks_classified if self.blocks_classified else None
        return {"classified_share": round(self.classified_share, 5), "blocks_total": s.blocks_total,
                "blocks_classified": self.blocks_classified, "blocks_from_cache": self.blocks_from_cache,
                "block_px": self.block_px, "floor_cost_per_m": round(self.floor, 6), "rounds": s.rounds,
                "seconds": round(s.seconds, 2), "classify_s": round(s.classify_s, 2),
                "search_s": round(s.search_s, 2),
                "classify_s_per_block": round(per_block, 4) if per_block is not None else None,
                "classify_all_estimate_s": round(per_block * s.blocks_total, 1) if per_block is not None else None,
                "per_round": summary_round_rows(s)}


def summary_round_rows(stats: LazyStats) -> list[dict]:
    """One row per search round: leg, round, blocks classified after it, classify and search seconds."""
    return [{"round": r["round"], "leg": r["leg"], "blocks": r["new_blocks"], "classify_s": round(r["classify_s"], 3),
             "search_s": round(r["search_s"], 3), "expanded": r["expanded"]} for r in stats.per_round]


def window_zones(grid: RasterGrid, win: Window, excl, safe, margin_m: float) -> WindowZones:
    """The zones of a search window exactly as :func:`geonav.pipeline.route.zoned_patch` applies them
    (exclusion and safety polygons in the grid CRS, or None; the soft margin in metres)."""
    if excl is None and safe is None:
        return NO_ZONES
    from geonav.core.zones import rasterize_zones, window_margin_factor
    zones = rasterize_zones(grid.window_grid(win), exclude=excl, safety=safe)
    factor = window_margin_factor(grid, win, excl, margin_m) if margin_m > 0 and excl is not None else None
    return WindowZones(zones.excluded, zones.outside_safety, factor)


def model_cost_floor(bundle, weights: np.ndarray, c_unknown: float, c_min: float, *, risk: float = 0.0,
                     hazard_limits: np.ndarray | None = None) -> float:
    """The tightest cost per metre the model and profile allow for a pixel not classified yet.

    Exclusive calibrations (Method B) give probabilities that sum to 1; the calibration tables' extreme
    values bound each probability (:func:`geonav.core.lazy.probability_range`). An uncalibrated model
    (or one without tables) is bounded by ``[0, 1]`` per class, independently. A risk λ > 0 and hazard
    limits tighten it (:func:`geonav.core.lazy.cost_floor`).
    """
    cal = bundle.calibration
    table = getattr(cal, "table", None) if cal is not None else None
    exclusive = bool(getattr(cal, "exclusive", False)) if table is not None else False
    lo, hi = probability_range(table, bundle.n_classes, exclusive=exclusive)
    return cost_floor(weights, c_unknown, c_min, exclusive=exclusive, p_lo=lo, p_hi=hi, risk=risk,
                      method=bundle.method, hazard_limits=hazard_limits)


def route_from_image(model, image_path: str | os.PathLike, *, start: tuple[float, float] | None = None,
                     goal: tuple[float, float] | None = None, via: Sequence[tuple[float, float]] = (),
                     crs: str | CRS = "EPSG:4326", points: str | os.PathLike | None = None,
                     order_field: str | None = None, exclude: Sequence[str | os.PathLike] = (),
                     safety: Sequence[str | os.PathLike] = (), zones_crs=None, margin_m: float = 0.0,
                     profile: str | os.PathLike | MissionProfile | None = None, connectivity: int = 8,
                     mode: str = "dense", block_px: int = DEFAULT_ROUTE_BLOCK_PX,
                     cache_dir: str | os.PathLike | None = None,
                     cache_limit_bytes: int = DEFAULT_CACHE_LIMIT_BYTES, device: str = "auto",
                     image_crs: str | None = None, tile_px: int | None = None, precision: str = "fp32",
                     out: str | os.PathLike | None = None, gpkg: str | os.PathLike | None = None,
                     coverage: str | os.PathLike | None = None, max_full_px: int = 16_000_000,
                     progress: Callable[[float, float], None] | None = None, engine=None,
                     rescale: str | float | None = None, resample: bool = True, repair: bool = True,
                     eps: float = 1.0, risk: float | None = None, risk_points: int = 0) -> LazyRouteSummary:
    """Least-cost route through waypoints, classifying only the blocks of ``image_path`` it needs.

    Exact: the same route and cost as :func:`geonav.pipeline.classify.classify_image` with a cost raster
    (float32 probabilities, same ``mode``) followed by :func:`geonav.pipeline.route.route_on_raster`.

    Parameters
    ----------
    model : path-like or ModelBundle
        The trained model (:func:`geonav.io.modelfile.load_model`).
    image_path : path-like
        The image (GeoTIFF or VRT) with the model's bands and a CRS.
    start, goal, via, crs, points, order_field, exclude, safety, zones_crs, margin_m, connectivity
        As :func:`geonav.pipeline.route.route_on_raster`.
    profile : path-like or MissionProfile, optional
        Must weigh exactly the model's classes.
    mode : {"dense", "fast"}
        Cost grid of ``classify`` in that mode (fast: stride 4, a 4x coarser grid).
    block_px : int
        Processing block side in output pixels (rounded up to whole compute tiles).
    cache_dir : path-like, optional
        Block cache shared with ``classify`` / ``batch`` (same keys): a killed run resumes from it.
    device, image_crs, tile_px, precision
        As :func:`geonav.pipeline.classify.classify_image` (``crs`` there); the route equals that of
        ``classify`` run with the same precision (it is part of the block-cache key).
    out, gpkg : path-like, optional
        Route GeoJSON (EPSG:4326; ``lrnav.lazy`` records share, blocks and seconds) and GeoPackage.
    coverage : path-like, optional
        Coverage GeoTIFF of the processing blocks (and a ``.png`` quicklook beside it).
    progress : callable(done, total), optional
        Legs done and total.
    engine : BlockEngine, optional
        Reuse an engine built for the model and ``mode``.
    rescale, resample
        As :func:`geonav.pipeline.classify.classify_image`: the image is checked and normalised by
        :func:`geonav.pipeline.classify.prepare_input` (value range, ``rescale``, a per-image model's
        statistics, the model's GSD), so the route is the one on ``classify``'s cost raster.
    repair, eps
        As :func:`geonav.core.lazy.route_lazily` (the search continued from round to round; its
        heuristic weight in the rounds before the exact ones).
    risk : float, optional
        Risk λ >= 0 of the cost instead of the profile's ``risk`` (the same route as ``classify`` with
        this ``risk`` followed by ``route``).
    risk_points : int
        Also write the ``risk_points`` riskiest spots of the route (``<out>_risk.geojson`` + ``.qml``).

    Every route carries a risk report (:mod:`geonav.core.risk`) from the probabilities of the blocks
    it classified.

    Returns
    -------
    LazyRouteSummary

    Raises
    ------
    ModelFileError
        The image lacks bands the model reads.
    ConfigError
        The profile has no weight for a class of the model (or weighs a class it lacks).
    ExtentError, InputError
        A waypoint outside the image, on nodata, in a zone; bad options.
    NoRouteError
    """
    from geonav.io.gdalenv import bounded_gdal_cache

    with bounded_gdal_cache():
        return _route(model, image_path, start=start, goal=goal, via=via, crs=crs, points=points,
                      order_field=order_field, exclude=exclude, safety=safety, zones_crs=zones_crs,
                      margin_m=margin_m, profile=profile, connectivity=connectivity, mode=mode, block_px=block_px,
                      cache_dir=cache_dir, cache_limit_bytes=cache_limit_bytes, device=device,
                      image_crs=image_crs, tile_px=tile_px, precision=precision, out=out, gpkg=gpkg, coverage=coverage,
                      max_full_px=max_full_px, progress=progress, engine=engine, rescale=rescale, resample=resample,
                      repair=repair, eps=eps, risk=risk, risk_points=risk_points)


def _route(model, image_path, *, start, goal, via, crs, points, order_field, exclude, safety, zones_crs, margin_m,
           profile, connectivity, mode, block_px, cache_dir, cache_limit_bytes, device, image_crs, tile_px, precision, out,
           gpkg, coverage, max_full_px, progress, engine, rescale, resample, repair, eps, risk=None,
           risk_points=0) -> LazyRouteSummary:
    import math

    from geonav.core.cost import Pricing
    from geonav.io.geojson import risk_points_path, write_risk_points, write_route
    from geonav.pipeline.classify import BlockEngine, open_image_for, plan_tasks, prepare_input, task_cache_key
    from geonav.pipeline.risk import BlockProbs, report_risk
    from geonav.pipeline.route import _check_risk_points, _crs_name, _zones, hazard_hint, to_cells, waypoints_from, warn_margin

    t_start = time.perf_counter()
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    if connectivity not in (8, 16):
        raise InputError(f"`connectivity` {connectivity!r}; use 8 or 16", param="connectivity")
    if not (margin_m >= 0 and math.isfinite(margin_m)):
        raise InputError(f"`margin_m` {margin_m:g} must be a distance >= 0 in metres, e.g. `margin_m` 20",
                         param="margin_m")
    if block_px < 1:
        raise InputError(f"`block_px` {block_px!r} must be a positive number of pixels, e.g. `block_px` 128",
                         param="block_px")
    if isinstance(model, (str, os.PathLike)):
        from geonav.ml.bundle import load_model
        model_name = os.path.basename(os.fspath(model))
        bundle = load_model(model)
    else:
        model_name, bundle = "the model", model
    image_path = os.fspath(image_path)
    names_k = tuple(bundle.class_names)
    _check_risk_points(risk_points, out)
    source = f"{model_name} (classes {', '.join(names_k)})"
    weights = prof.cost.weights_for(names_k, source=source)
    try:
        pricing = Pricing.of(prof.cost, names_k, method=bundle.method, risk=risk, source=source)
    except ConfigError as exc:  # name the profile file
        if str(exc).startswith(str(prof.source)):
            raise
        raise ConfigError(f"{prof.source}: {exc}", param=exc.param) from None
    xy, pts_crs, names = waypoints_from(start=start, goal=goal, via=via, crs=crs, points=points,
                                        order_field=order_field, zones_crs=zones_crs)
    if engine is None or engine.bundle is not bundle or engine.geometry.mode != mode:
        engine = BlockEngine(bundle, mode=mode, device=device, tile_px=tile_px, precision=precision)
    # value range, rescale, per-image statistics and GSD exactly as classify decides them
    try:
        plan = prepare_input(bundle, image_path, crs=image_crs, rescale=rescale, resample=resample)
    except GeonavError as exc:  # the image's `crs` is this function's `image_crs` (its `crs` is the waypoints')
        raise with_param_renamed(exc, "crs", "image_crs") from None
    engine.normalise_as(plan.mean, plan.std)  # (prepare_input has logged its notes)
    cache = BlockCache(cache_dir, limit_bytes=cache_limit_bytes) if cache_dir is not None else None
    c_u, c_min = prof.cost.c_unknown, prof.cost.c_min
    floor = model_cost_floor(bundle, weights, c_u, c_min, risk=pricing.risk, hazard_limits=pricing.hazard_limits)
    T = engine.geometry.tile_px
    bs = -(-int(block_px) // T) * T
    stats = LazyStats()
    counts = {CLASSIFIED: 0, FROM_CACHE: 0}
    with open_image_for(bundle, image_path, crs=image_crs, gsd_m=plan.gsd_m) as src:
        grid, tasks = plan_tasks(src.grid, engine.geometry, block_px=bs, image_path=src.path, bands=src.bands)
        nbw = -(-grid.width // bs)
        status = np.zeros((-(-grid.height // bs), nbw), dtype=np.uint8)
        block_probs = BlockProbs(bs, bundle.n_classes)  # the classified blocks' probabilities: the risk report
        shape_of = lambda t: (bundle.n_classes, t.window.height, t.window.width)  # noqa: E731

        def read(task):
            pixels, valid = task.read(src.dataset)
            key = task_cache_key(engine, task, pixels, valid) if cache is not None else None
            cached = cache.get(key, shape=shape_of(task)) if cache is not None else None
            return pixels, valid, key, cached

        def classify(windows: Sequence[Window]) -> list[np.ndarray]:
            todo = [tasks[(w.row_off // bs) * nbw + w.col_off // bs] for w in windows]
            for t, w in zip(todo, windows):
                if t.window != w:
                    raise InputError(f"processing block {w} does not match the classification block {t.window}")
            with ThreadPoolExecutor(1, "lrnav-read") as pool:  # reads run in a thread beside the main one
                read_back = list(pool.map(read, todo))
            # the round's uncached blocks go through the CNN together (their compute tiles share the threads);
            # each is cached as soon as it is done, so a kill mid-round loses no finished block
            probs_of = {i: r[3] for i, r in enumerate(read_back) if r[3] is not None}
            fresh = [i for i in range(len(todo)) if i not in probs_of]
            for j, probs in engine.compute_iter([(todo[i], read_back[i][0], read_back[i][1]) for i in fresh]):
                if cache is not None:
                    cache.put(read_back[fresh[j]][2], probs)
                probs_of[fresh[j]] = probs
            out_costs = []
            for i, t in enumerate(todo):
                bi, bj = t.window.row_off // bs, t.window.col_off // bs
                status[bi, bj] = FROM_CACHE if read_back[i][3] is not None else CLASSIFIED
                counts[int(status[bi, bj])] += 1
                probs = probs_of.pop(i)
                block_probs.put(t.window, probs)
                cost = pricing.cost(probs)
                out_costs.append(np.where(np.isnan(cost), np.float32(np.inf), cost))
            return out_costs

        lazy = LazyCost(grid.shape, block_px=bs, floor=floor, classify=classify)
        excl = _zones(exclude, grid, "exclusion", zones_crs)
        safe = _zones(safety, grid, "safety", zones_crs)

        def zones_of(win: Window) -> WindowZones:
            return window_zones(grid, win, excl, safe, margin_m)

        def load_point(win: Window):
            lazy.ensure(lazy.blocks_of(np.array([win.row_off]), np.array([win.col_off])))
            return zones_of(win).patch(lazy.cost[win.slices])

        t0 = time.perf_counter()
        with hazard_hint(pricing.hazards):
            cells = to_cells(xy, pts_crs, grid, names, image_path, load_point, what="the image")
            stats.classify_s += time.perf_counter() - t0
            warn_margin(margin_m, grid, excl, cells)
            route = route_lazily(grid, cells, lazy, zones_of=zones_of, names=names, connectivity=connectivity,
                                 mobility=prof.mobility, c_unknown=c_u, max_full_px=max_full_px, progress=progress,
                                 stats=stats, repair=repair, eps=eps)
        if lazy.violations:
            raise InputError(f"{model_name}: {lazy.violations} classified pixel(s) cost less than the assumed floor "
                             f"{floor:g} per metre, so the route may not be the least-cost one; this is a bug, please report it")
        route, risk_report = report_risk(route, block_probs, names_k, grid, hazards=pricing.hazards,
                                         weights=dict(zip(names_k, pricing.weights.tolist())), points=risk_points)
        stats.seconds = time.perf_counter() - t_start
        share = lazy.coverage()
        summary_kw = dict(route=route, grid=grid, waypoint_names=tuple(names), stats=stats, classified_share=share,
                          floor=floor, block_px=bs, blocks_classified=counts[CLASSIFIED],
                          blocks_from_cache=counts[FROM_CACHE])
        cov_path = png_path = None
        if coverage is not None:
            from geonav.io.coverage import write_coverage
            cov_path, png_path = write_coverage(coverage, status, grid, bs, src, engine.geometry, route,
                                                rounds=lazy.round_of, per_round=summary_round_rows(stats))
    meta = {"image": os.path.basename(image_path), "model": model_name, "mode": mode,
            "precision": engine.precision.name, "raster_crs": _crs_name(grid.crs),
            "connectivity": connectivity, "profile": prof.source, "waypoints": names,
            "exclude": [os.path.basename(os.fspath(p)) for p in exclude],
            "safety": [os.path.basename(os.fspath(p)) for p in safety], "margin_m": margin_m}
    if pricing.risk > 0 or pricing.hazards:
        meta["risk"] = pricing.risk
        meta["hazards"] = pricing.hazards
    meta["risk_report"] = {"probs": "classified blocks", "hazard_classes": list(risk_report.hazard_classes)}
    pts_path = risk_points_path(out) if (out is not None and risk_points) else None
    summary = LazyRouteSummary(**summary_kw, precision=engine.precision.name,
                               precision_reason=getattr(engine.precision, "reason", ""), out_path=os.fspath(out) if out else None,
                               gpkg_path=os.fspath(gpkg) if gpkg else None, coverage_path=cov_path,
                               quicklook_path=png_path, risk=risk_report, risk_points_path=pts_path)
    meta["lazy"] = summary.report()
    if out is not None:
        write_route(out, route, grid, meta=meta, gpkg=gpkg)
        if pts_path is not None:
            write_risk_points(pts_path, risk_report.points, grid,
                              meta={"route": os.path.basename(os.fspath(out)), **meta["risk_report"]})
    log.info("route from %s: %.1f %% of the image classified (%d blocks now, %d from the cache) in %.1f s",
             image_path, 100 * share, counts[CLASSIFIED], counts[FROM_CACHE], stats.seconds)
    return summary

