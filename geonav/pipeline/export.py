"""``export``: a cost map and a route for the people and robots that act on them.

One function per target:

* :func:`export_nav2` -- a ROS 2 Nav2 map (``map.yaml`` + ``map.pgm``), a keepout filter mask, the route
  as poses (``waypoints.yaml``) and the frame that ties them to coordinates (``frame.json``);
* :func:`export_gpx` -- the route and its waypoints for a handheld GPS (GPX 1.1);
* :func:`export_kml` -- the route, waypoints, zones and a cost overlay for Google Earth (KML / KMZ).

The rules (cost -> occupancy, the local frame, yaw, PGM row order) are stated in
:mod:`geonav.core.occupancy` and :mod:`geonav.core.frames`, and for users in docs/guide-export.md.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from pyproj import CRS, Geod, Transformer

from geonav import __version__
from geonav.config import MissionProfile
from geonav.core.frames import (FRAME_ID, MapFrame, choose_frame_crs, covering_window, crs_label, drop_collinear,
                                is_metric_projected, metric_grid, path_poses)
from geonav.core.occupancy import (OCCUPIED, UNKNOWN, YAML_THRESHOLDS, OccupancyRule, cheapest_cost,
                                   occupancy_from_cost, occupancy_from_severity, pixels_from_occupancy,
                                   severity_from_occupancy, SEVERITY_UNKNOWN)
from geonav.errors import ExtentError, InputError, MissingCRS
from geonav.grid import RasterGrid, Window

log = logging.getLogger(__name__)

__all__ = ["Nav2Export", "export_nav2", "GpxExport", "export_gpx", "KmlExport", "export_kml", "NAV2_FILES",
           "DEFAULT_MAX_CELLS", "nav2_outputs", "check_nav2_outputs"]

ProgressFn = Callable[[float, float], None]

#: Nav2 loads a whole map into memory: maps above this many cells are refused unless ``max_cells`` is raised
DEFAULT_MAX_CELLS = 100_000_000
#: the files of a Nav2 export, by key (the map image is map.png in scale mode)
NAV2_FILES = {"map_yaml": "map.yaml", "map_image": "map.pgm", "keepout_yaml": "keepout.yaml",
              "keepout_image": "keepout.pgm", "waypoints": "waypoints.yaml", "frame": "frame.json"}
_WGS84 = CRS.from_epsg(4326)
_STRIP_CELLS = 2_000_000


def nav2_outputs(outdir: str | os.PathLike, *, mode: str = "trinary") -> dict[str, str]:
    """The paths a Nav2 export into ``outdir`` writes (for the overwrite check made before any work)."""
    names = dict(NAV2_FILES)
    if mode == "scale":
        names["map_image"] = "map.png"
    return {k: os.path.join(os.fspath(outdir), v) for k, v in names.items()}


def check_nav2_outputs(outdir: str | os.PathLike, inputs: dict, *, mode: str = "trinary") -> None:
    """Refuse, before any work, a Nav2 export whose files would replace an input, or whose folder is a file or
    cannot be created (a missing folder is created by :func:`export_nav2`).

    Raises
    ------
    InputError, OutputError
        Naming ``outdir``.
    """
    from geonav.io.atomic import refuse_overwrite
    from geonav.io.outputs import check_output_folder
    outdir = os.fspath(outdir)
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise InputError(f"`outdir` {outdir} is a file; a Nav2 export writes a folder of files: give a folder name",
                         param="outdir")
    if os.path.isdir(outdir):  # both modes' names: an export removes the other mode's map image
        names = list(nav2_outputs(outdir, mode=mode).values())
        names.append(nav2_outputs(outdir, mode="scale" if mode == "trinary" else "trinary")["map_image"])
        refuse_overwrite({"outdir": names}, inputs)
    else:
        parent = os.path.dirname(os.path.abspath(outdir))
        while parent and not os.path.isdir(parent) and os.path.dirname(parent) != parent:
            parent = os.path.dirname(parent)
        check_output_folder(os.path.join(parent, ".lrnav-nav2-probe"), param="outdir")


@dataclass(frozen=True)
class Nav2Export:
    """What :func:`export_nav2` wrote: the files, the frame, the rule, cell counts and route checks."""

    outdir: str
    files: dict[str, str]
    frame: MapFrame
    rule: OccupancyRule
    counts: dict[str, int]
    resampled: bool
    crs_reason: str
    route_vertices: dict[str, int] = field(default_factory=dict)
    n_waypoints: int = 0
    n_poses: int = 0
    notes: tuple[str, ...] = ()
    seconds: float = 0.0


def export_nav2(cost: str | os.PathLike, outdir: str | os.PathLike, *, route: str | os.PathLike | None = None,
                exclude: Sequence[str | os.PathLike] = (), safety: Sequence[str | os.PathLike] = (),
                zones_crs=None, mode: str = "trinary", free_cost: float | None = None,
                occupied_cost: float | None = None, profile: str | os.PathLike | MissionProfile | None = None,
                crs: str | CRS | None = "auto", resolution_m: float | None = None, spacing_m: float = 5.0,
                max_cells: int = DEFAULT_MAX_CELLS, progress: ProgressFn | None = None) -> Nav2Export:
    """Write a cost raster (and a route) as a ROS 2 Nav2 map, keepout mask and waypoint poses.

    Parameters
    ----------
    cost : path-like
        Cost-per-metre raster (from classify with a cost output, or costmap; NaN/nodata unknown, ``inf`` impassable).
    outdir : path-like
        Folder for ``map.yaml``, ``map.pgm`` (``map.png`` in scale mode), ``keepout.yaml``/``keepout.pgm``
        (with zones), ``waypoints.yaml`` (with a route) and ``frame.json``; created if missing.
    route : path-like, optional
        A route GeoJSON (``lrnav-geo route``): its waypoints and a path every ``spacing_m`` as poses.
    exclude, safety : sequence of path-like
        Exclusion zones and safety zones (any vector format and CRS): exclusion zones and the outside of the
        safety zones are occupied in the map and in the keepout mask.
    zones_crs : CRS-like, optional
        CRS to assume for zone files without one.
    mode : {"trinary", "scale"}
        Occupancy rule, :mod:`geonav.core.occupancy`.
    free_cost, occupied_cost : float, optional
        Costs per metre. Defaults: ``occupied_cost`` = the profile's ``high_cost_per_m``; ``free_cost`` =
        ``occupied_cost`` in trinary mode (every passable cell below it free) and the cheapest cost the
        cost raster's weights (else the profile's) give in scale mode.
    profile : path-like or MissionProfile, optional
    crs : "auto", "utm" or CRS-like
        The frame's CRS: ``auto`` keeps a projected cost raster in metres as it is (no resampling), else
        the UTM zone of its centre; ``utm`` always that zone; or a projected CRS in metres.
    resolution_m : float, optional
        Cell size; default: the raster's own (or its finer ground pixel size when it is reprojected).
    spacing_m : float
        Distance between path poses along the route.
    max_cells : int
        Refuse maps larger than this (Nav2 loads the whole map into memory).
    progress : callable(done, total), optional
        Called with rows of the map done.

    Returns
    -------
    Nav2Export

    Raises
    ------
    InputError
        Bad options, a map larger than ``max_cells``, a cost raster without CRS.
    ExtentError
        The route leaves the map; zones that miss it.
    RasterReadError, VectorReadError, ConfigError

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid
    >>> from geonav.io.geotiff import write_geotiff
    >>> tmp = tempfile.mkdtemp()
    >>> grid = RasterGrid(20, 30, Affine(1.0, 0, 500000.0, 0, -1.0, 5000020.0), CRS.from_epsg(32619))
    >>> cost = np.full((1, 20, 30), 5.0, np.float32); cost[0, 5:8, 10:20] = 60.0
    >>> write_geotiff(os.path.join(tmp, "cost.tif"), cost, grid)
    >>> res = export_nav2(os.path.join(tmp, "cost.tif"), os.path.join(tmp, "nav2"))
    >>> res.counts["occupied"], res.frame.origin_x, res.frame.origin_y
    (30, 500000.0, 5000000.0)
    """
    from geonav.io.atomic import ensure_folder
    from geonav.io.geojson import read_route
    from geonav.io.nav2 import (remove_stale, write_frame_json, write_map_yaml, write_pgm, write_png_grey_alpha,
                                write_waypoints_yaml)
    from geonav.io.profiles import load_profile
    from geonav.io.rasters import open_raster, read_window
    from geonav.io.costfile import check_cost_raster

    t0 = time.perf_counter()
    _check_count(max_cells, "max_cells")
    if not (isinstance(spacing_m, (int, float)) and math.isfinite(spacing_m) and spacing_m > 0):
        raise InputError(f"`spacing_m` {spacing_m!r} must be a distance in metres > 0, e.g. `spacing_m` 5",
                         param="spacing_m")
    if mode not in ("trinary", "scale"):
        raise InputError(f"`mode` {mode!r}; use trinary or scale", param="mode")
    prof = profile if isinstance(profile, MissionProfile) else load_profile(profile)
    cost = os.fspath(cost)
    outdir = os.fspath(outdir)
    notes: list[str] = []
    with contextlib.ExitStack() as stack:
        try:
            src = stack.enter_context(open_raster(cost, bands=[1]))
        except MissingCRS:
            raise MissingCRS(f"{cost} has no CRS; give it one first, e.g. gdal_edit.py -a_srs EPSG:xxxx "
                             f"{os.path.basename(cost)}") from None
        check_cost_raster(src.dataset, cost)
        grid = src.grid
        rule = _rule(mode, free_cost, occupied_cost, prof, src.dataset.tags())
        frame_crs, reason = choose_frame_crs(grid, crs)
        target, resampled = metric_grid(grid, frame_crs, resolution_m)
        cells = target.height * target.width
        if cells > max_cells:
            factor = math.sqrt(cells / max_cells)
            suggest = _round_up(target.res[0] * factor)
            raise InputError(f"the map of {cost} would be {target.width} x {target.height} = {cells / 1e6:.1f} million "
                             f"cells at {target.res[0]:g} m, more than `max_cells` {max_cells:,} (Nav2 loads the whole "
                             f"map into memory); coarsen it with `resolution_m` {suggest:g}, crop the cost raster, or "
                             f"raise `max_cells`", param="max_cells")
        if not is_metric_projected(grid.crs):
            kind = "lon/lat" if grid.crs.is_geographic else "not in metres"
            notes.append(f"{cost} is in {crs_label(grid.crs)} ({kind}): the map is reprojected to metres, "
                         f"{crs_label(frame_crs)} ({frame_crs.name}, {reason}), {target.res[0]:g} m cells")
        elif resampled:
            notes.append(f"{cost} is resampled from {crs_label(grid.crs)} at {grid.res[0]:g} m to "
                         f"{crs_label(frame_crs)} at {target.res[0]:g} m cells (each cell the most severe of the "
                         "cost pixels it covers)")
        for n in notes:
            log.info(n)
        excl_t = _zones(exclude, target, "exclusion", zones_crs)
        safe_t = _zones(safety, target, "safety", zones_crs)
        excl_s = _zones(exclude, grid, "exclusion", zones_crs) if resampled else None
        safe_s = _zones(safety, grid, "safety", zones_crs) if resampled else None
        has_zones = excl_t is not None or safe_t is not None

        frame = MapFrame.of_grid(target)
        route_xy = None
        rf = None
        if route is not None:
            rf = read_route(route)
            route_xy, note = _route_in_frame(rf, frame, grid.crs, os.fspath(route), cost)
            if note:
                notes.append(note)
                log.info(note)

        occ = np.empty(target.shape, dtype=np.int8)
        keep = np.zeros(target.shape, dtype=bool) if has_zones else None
        strip = max(1, _STRIP_CELLS // max(1, target.width))
        for r0 in range(0, target.height, strip):
            win = Window(r0, 0, min(strip, target.height - r0), target.width)
            sgrid = target.window_grid(win)
            blocked_t = _blocked(sgrid, excl_t, safe_t)
            blocked = blocked_t
            if not resampled:
                raw, valid = read_window(src.dataset, win, bands=[1])
                part = occupancy_from_cost(_cost_values(raw[0], valid), rule, blocked=blocked_t)
            else:
                part, moved = _resampled_strip(src.dataset, grid, sgrid, rule, excl_s, safe_s)
                if moved is not None:
                    blocked = moved if blocked is None else (blocked | moved)
                if blocked is not None:
                    part[blocked] = OCCUPIED
            occ[win.row_off:win.row_off + win.height] = part
            if keep is not None and blocked is not None:
                keep[win.row_off:win.row_off + win.height] = blocked
            if progress is not None:
                progress(win.row_off + win.height, target.height)

    ensure_folder(outdir)
    files = nav2_outputs(outdir, mode=mode)
    occ_t, free_t = YAML_THRESHOLDS[mode]
    head = [f"lrnav-geo {__version__} export nav2 of {os.path.basename(cost)} (docs/guide-export.md)",
            f"occupancy: {rule.describe()}",
            f"frame: {crs_label(frame.crs)} shifted by ({frame.origin_x!r}, {frame.origin_y!r}) m: see frame.json"]
    grey, alpha = pixels_from_occupancy(occ, mode)
    if mode == "scale":
        write_png_grey_alpha(files["map_image"], grey, alpha)
    else:
        write_pgm(files["map_image"], grey, comment=f"lrnav-geo {__version__} {frame.resolution_m:g} m/pix")
    written = {"map_image": files["map_image"]}
    if keep is not None:
        kgrey = np.where(keep, np.uint8(0), np.uint8(205))
        write_pgm(files["keepout_image"], kgrey, comment="lrnav-geo keepout mask: 0 keep out, 205 no filter")
        t_occ, t_free = YAML_THRESHOLDS["trinary"]
        write_map_yaml(files["keepout_yaml"], image=os.path.basename(files["keepout_image"]), mode="trinary",
                       resolution_m=frame.resolution_m, origin=(0.0, 0.0, 0.0), occupied_thresh=t_occ,
                       free_thresh=t_free,
                       comments=[f"lrnav-geo {__version__} keepout filter mask (costmap filter type 0, base 0.0, "
                                 "multiplier 1.0) on the grid of map.yaml",
                                 "black (occupied): exclusion zones and the outside of safety zones; grey (unknown): "
                                 "no effect on the costmap"])
        written.update(keepout_image=files["keepout_image"], keepout_yaml=files["keepout_yaml"])
    route_counts: dict[str, int] = {}
    n_wp = n_poses = 0
    if route_xy is not None:
        waypoints, poses = _route_poses(route_xy, rf, spacing_m)
        n_wp, n_poses = len(waypoints), len(poses)
        write_waypoints_yaml(files["waypoints"], waypoints=waypoints, poses=poses, spacing_m=float(spacing_m),
                             frame_id=FRAME_ID,
                             comments=[f"lrnav-geo {__version__} export nav2: {os.path.basename(os.fspath(route))} in "
                                       "the map frame of frame.json",
                                       "x, y: metres east and north of the map origin; yaw: radians counter-clockwise "
                                       "from +x (east), ROS REP 103",
                                       "waypoints: the Nav2 RViz panel's file (Load WayPoints); orientation is the "
                                       "quaternion [w, x, y, z], w first",
                                       f"path.poses: [x, y, yaw] every {float(spacing_m):g} m along the route "
                                       "(nav2_simple_commander followWaypoints / goThroughPoses)"])
        written["waypoints"] = files["waypoints"]
        route_counts = _vertex_classes(route_xy, occ, frame)
        bad = route_counts.get("occupied", 0) + route_counts.get("unknown", 0)
        if bad:
            msg = (f"{route_counts.get('occupied', 0)} of {sum(route_counts.values())} route vertices lie on occupied "
                   f"and {route_counts.get('unknown', 0)} on unknown cells of the map (cost >= `occupied_cost` "
                   f"{rule.occupied_cost:g}, a zone, or nodata): Nav2's planner will not follow the route there; raise "
                   "`occupied_cost` or check the route")
            notes.append(msg)
            log.info(msg)
    counts = _counts(occ)
    frame_doc = {**frame.as_dict(),
                 "axes": "x = X - origin_x (grid east), y = Y - origin_y (grid north), metres, in crs",
                 "yaw": "radians, counter-clockwise from +x (grid east), ROS REP 103",
                 "map_origin": [0.0, 0.0, 0.0],
                 "source": {"cost": os.path.basename(cost), "crs": crs_label(grid.crs), "resampled": resampled,
                            "frame_crs_from": reason},
                 "occupancy": {**rule.as_dict(), "occupied_thresh": occ_t, "free_thresh": free_t},
                 "files": {k: os.path.basename(v) for k, v in {**written, "map_yaml": files["map_yaml"]}.items()},
                 "notes": notes}
    other_image = nav2_outputs(outdir, mode="scale" if mode == "trinary" else "trinary")["map_image"]
    stale = [p for k, p in files.items() if p not in written.values() and k not in ("frame", "map_yaml")]
    stale.append(other_image)
    for p in remove_stale(stale):
        msg = f"removed {p}, left by an earlier export into {outdir} (this one does not write it)"
        notes.append(msg)
        log.info(msg)
    frame_doc["notes"] = notes
    write_frame_json(files["frame"], frame_doc)
    written["frame"] = files["frame"]
    write_map_yaml(files["map_yaml"], image=os.path.basename(files["map_image"]), mode=mode,
                   resolution_m=frame.resolution_m, origin=(0.0, 0.0, 0.0), occupied_thresh=occ_t,
                   free_thresh=free_t, comments=head)
    written["map_yaml"] = files["map_yaml"]
    return Nav2Export(outdir, written, frame, rule, counts, resampled, reason, route_counts, n_wp, n_poses,
                      tuple(notes), time.perf_counter() - t0)


def _resampled_strip(dataset, grid: RasterGrid, sgrid: RasterGrid, rule: OccupancyRule, excl, safe):
    """Occupancy of a strip of the map from the cost pixels it covers (each cell the most severe of them), and
    the strip's cells that overlap a zone pixel of the cost raster's own grid (the router's zone pixels)."""
    from geonav.io.rasters import read_window
    from geonav.io.warp import resample_max
    swin = covering_window(sgrid, grid)
    if swin.height == 0 or swin.width == 0:
        return np.full(sgrid.shape, UNKNOWN, dtype=np.int8), None
    wgrid = grid.window_grid(swin)
    raw, valid = read_window(dataset, swin, bands=[1])
    blocked = _blocked(wgrid, excl, safe)
    occ = occupancy_from_cost(_cost_values(raw[0], valid), rule, blocked=blocked)
    part = occupancy_from_severity(resample_max(severity_from_occupancy(occ), wgrid, sgrid, fill=SEVERITY_UNKNOWN))
    moved = None if blocked is None else resample_max(blocked.astype(np.uint8), wgrid, sgrid, fill=0).astype(bool)
    return part, moved


def _rule(mode: str, free_cost, occupied_cost, prof: MissionProfile, tags: dict) -> OccupancyRule:
    occ = prof.mobility.high_cost_per_m if occupied_cost is None else occupied_cost
    if free_cost is None:
        if mode == "trinary":
            free_cost = occ
        else:
            weights, c_unknown, c_min = list(prof.cost.weights.values()), prof.cost.c_unknown, prof.cost.c_min
            try:  # the weights the cost raster was made with (classify with a cost output and costmap record them)
                if "lrnav_weights" in tags:
                    weights = [float(kv.split("=", 1)[1]) for kv in tags["lrnav_weights"].split(",") if "=" in kv]
                    c_unknown, c_min = float(tags["lrnav_c_unknown"]), float(tags["lrnav_c_min"])
            except (KeyError, ValueError):
                pass
            free_cost = cheapest_cost(weights, c_unknown, c_min)
            if isinstance(occ, (int, float)) and free_cost >= occ:
                raise InputError(f"scale mode grades costs from the cheapest ({free_cost:g}) to `occupied_cost` "
                                 f"{occ:g}; give an `occupied_cost` above {free_cost:g} or a lower `free_cost`",
                                 param="occupied_cost")
    return OccupancyRule(mode=mode, free_cost=free_cost, occupied_cost=occ)


def _check_count(v, name: str) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise InputError(f"`{name}` {v!r} must be a whole number >= 1", param=name)


def _round_up(v: float) -> float:
    """A friendly cell size at least ``v``: 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 times a power of ten."""
    e = 10 ** math.floor(math.log10(v))
    for m in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10):
        if m * e >= v * (1 - 1e-9):
            return m * e
    return 10 * e


def _zones(paths, grid: RasterGrid, kind: str, zones_crs):
    if not paths:
        return None
    from geonav.io.zonefile import read_zones
    return np.concatenate([read_zones(p, grid, kind=kind, zones_crs=zones_crs) for p in paths])


def _blocked(grid: RasterGrid, excl, safe) -> np.ndarray | None:
    if excl is None and safe is None:
        return None
    from geonav.core.zones import rasterize_zones
    return rasterize_zones(grid, exclude=excl, safety=safe).blocked


def _cost_values(raw: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Cost with NaN where the raster has no data; ``+inf`` (impassable, which the reader also calls
    invalid) is kept, so that it becomes occupied rather than unknown."""
    c = raw.astype(np.float32, copy=False)
    keep = valid | np.isposinf(c)
    return np.where(keep, c, np.float32(np.nan))


def _counts(occ: np.ndarray) -> dict[str, int]:
    o = occ.astype(np.int16)
    return {"free": int(np.count_nonzero(o == 0)), "graded": int(np.count_nonzero((o > 0) & (o < 100))),
            "occupied": int(np.count_nonzero(o == 100)), "unknown": int(np.count_nonzero(o < 0))}


def _route_in_frame(rf, frame: MapFrame, cost_crs: CRS, route_path: str, cost_path: str):
    """The route's legs as vertex arrays in the map frame (metres), and a note when the route is in (or was
    planned on) another CRS than the cost raster's."""
    tr = Transformer.from_crs(_WGS84, frame.crs, always_xy=True)
    legs = []
    for lonlat, _props in rf.legs:
        X, Y = tr.transform(lonlat[:, 0], lonlat[:, 1])
        x, y = frame.to_local(X, Y)
        legs.append(np.column_stack([x, y]))
    allxy = np.vstack(legs)
    w, h = frame.width * frame.resolution_m, frame.height * frame.resolution_m
    with np.errstate(invalid="ignore"):
        out = ~((allxy[:, 0] >= 0) & (allxy[:, 0] < w) & (allxy[:, 1] >= 0) & (allxy[:, 1] < h))
    if out.any():
        raise ExtentError(f"{route_path}: {int(out.sum())} of {len(allxy)} route vertices lie outside the map of "
                          f"{cost_path}; export the cost raster the route was planned on")
    note = None
    if not rf.crs.equals(_WGS84, ignore_axis_order=True) and not _same(rf.crs, cost_crs):
        note = (f"{route_path} is in {crs_label(rf.crs)}, the cost map {cost_path} in {crs_label(cost_crs)}: the route "
                "is reprojected")
    elif rf.planned_crs is not None and not _same(rf.planned_crs, cost_crs):
        note = (f"{route_path} was planned on a raster in {crs_label(rf.planned_crs)}, the cost map {cost_path} is in "
                f"{crs_label(cost_crs)}: the route is reprojected")
    return legs, note


def _same(a: CRS, b: CRS) -> bool:
    ea, eb = a.to_epsg(), b.to_epsg()
    return a == b or (ea is not None and ea == eb)


def _waypoint_names(rf, n: int) -> list[str]:
    names = rf.meta.get("waypoints") if isinstance(rf.meta.get("waypoints"), list) else None
    if names and len(names) == n:
        return [str(s).split(" (")[0] for s in names]
    return ["start"] + [f"via {k}" for k in range(1, n - 1)] + ["goal"] if n > 1 else ["start"]


def _route_poses(legs: list[np.ndarray], rf, spacing_m: float):
    """Waypoints ``(name, x, y, yaw)`` (start, leg ends) and path poses ``(x, y, yaw)`` every ``spacing_m``."""
    names = _waypoint_names(rf, len(legs) + 1)
    pieces, yaws = [], []
    for k, xy in enumerate(legs):
        p, yaw = path_poses(xy, spacing_m)
        if k and len(pieces[-1]) and np.allclose(pieces[-1][-1], p[0]):
            pieces[-1], yaws[-1] = pieces[-1][:-1], yaws[-1][:-1]  # the joint once, facing the next leg
        pieces.append(p)
        yaws.append(yaw)
    poses = np.column_stack([np.vstack(pieces), np.concatenate(yaws)])
    waypoints = []
    for k, xy in enumerate(legs):
        p, yaw = path_poses(xy, spacing_m)
        waypoints.append((names[k], float(p[0, 0]), float(p[0, 1]), float(yaw[0])))
        if k == len(legs) - 1:
            waypoints.append((names[k + 1], float(p[-1, 0]), float(p[-1, 1]), float(yaw[-1])))
    return waypoints, poses


def _vertex_classes(legs: list[np.ndarray], occ: np.ndarray, frame: MapFrame) -> dict[str, int]:
    xy = np.vstack(legs)
    i, j = frame.cell_of(xy[:, 0], xy[:, 1])
    row = frame.height - 1 - j
    v = occ[np.clip(row, 0, frame.height - 1), np.clip(i, 0, frame.width - 1)].astype(np.int16)
    return {"free": int(np.count_nonzero(v == 0)), "graded": int(np.count_nonzero((v > 0) & (v < 100))),
            "occupied": int(np.count_nonzero(v == 100)), "unknown": int(np.count_nonzero(v < 0))}


# --- GPX ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GpxExport:
    """What :func:`export_gpx` wrote."""

    out_path: str
    waypoints: tuple[str, ...]
    n_points: int
    length_m: float
    leg_lengths_m: tuple[float, ...]


def _leg_lengths(rf) -> list[float]:
    geod = Geod(ellps="WGS84")
    out = []
    for lonlat, props in rf.legs:
        v = props.get("length_m")
        if isinstance(v, (int, float)) and math.isfinite(v):
            out.append(float(v))
        else:
            out.append(float(geod.line_length(lonlat[:, 0], lonlat[:, 1])) if len(lonlat) > 1 else 0.0)
    return out


def _whole_lonlat(rf) -> np.ndarray:
    if rf.whole is not None:
        return rf.whole[0]
    parts = [rf.legs[0][0]] + [lonlat[1:] if np.allclose(lonlat[0], prev[0][-1]) else lonlat
                               for lonlat, prev in zip([lg[0] for lg in rf.legs[1:]], rf.legs[:-1])]
    return np.vstack(parts)


def _essential(lonlat: np.ndarray) -> np.ndarray:
    """The route's vertices without the collinear ones (tested in metres, 1 mm): the same line, fewer points."""
    lon0, lat0 = float(np.mean(lonlat[:, 0])), float(np.mean(lonlat[:, 1]))
    aeqd = CRS.from_proj4(f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m")
    x, y = Transformer.from_crs(_WGS84, aeqd, always_xy=True).transform(lonlat[:, 0], lonlat[:, 1])
    return lonlat[drop_collinear(np.column_stack([x, y]), 0.001)]


def export_gpx(route: str | os.PathLike, output: str | os.PathLike) -> GpxExport:
    """Write a route GeoJSON as GPX 1.1: one ``wpt`` per waypoint, one ``rte`` with the route's points.

    No elevation is written. Lengths (metres, from the route's ``length_m``, else geodesic) are in the
    descriptions: the file's, the route's and each waypoint's (the leg that starts or ends there).

    Raises
    ------
    VectorReadError, InputError
        Not a route file.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, route_on_array, write_route
    >>> tmp = tempfile.mkdtemp()
    >>> grid = RasterGrid(20, 20, Affine(1.0, 0, 300000.0, 0, -1.0, 5000020.0), CRS.from_epsg(32619))
    >>> route = route_on_array(np.ones((20, 20), np.float32), grid, [grid.xy(0, 0), grid.xy(19, 19)])
    >>> _ = write_route(os.path.join(tmp, "route.geojson"), route, grid)
    >>> res = export_gpx(os.path.join(tmp, "route.geojson"), os.path.join(tmp, "route.gpx"))
    >>> res.waypoints, res.n_points
    (('start', 'goal'), 2)
    """
    from geonav.io.geojson import read_route
    from geonav.io.gpx import write_gpx

    route = os.fspath(route)
    rf = read_route(route)
    lengths = _leg_lengths(rf)
    total = float(sum(lengths))
    names = _waypoint_names(rf, len(rf.legs) + 1)
    wps = []
    for k, (lonlat, _props) in enumerate(rf.legs):
        nxt = names[k + 1]
        wps.append((float(lonlat[0, 0]), float(lonlat[0, 1]), names[k],
                    f"{names[k]}: leg {k + 1} to {nxt}, {lengths[k]:.1f} m; {sum(lengths[:k]):.1f} m from the start"))
    last = rf.legs[-1][0]
    wps.append((float(last[-1, 0]), float(last[-1, 1]), names[-1], f"{names[-1]}: {total:.1f} m from the start"))
    pts = _essential(_whole_lonlat(rf))
    legs_text = ", ".join(f"leg {k + 1} {v:.1f} m" for k, v in enumerate(lengths))
    desc = f"{len(lengths)} leg(s), {total:.1f} m in all: {legs_text}"
    base = os.path.splitext(os.path.basename(route))[0]
    write_gpx(output, waypoints=wps, route_lonlat=pts, route_name=base, route_desc=desc,
              name=f"{base} (lrnav-geo)", desc=f"lrnav-geo route {os.path.basename(route)}: {desc}",
              creator=f"lrnav-geo {__version__}")
    return GpxExport(os.fspath(output), tuple(w[2] for w in wps), len(pts), total, tuple(lengths))


# --- KML ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KmlExport:
    """What :func:`export_kml` wrote."""

    out_path: str
    files: tuple[str, ...]
    n_zones: int
    waypoints: tuple[str, ...]
    length_m: float
    overlay: bool


_STYLE_ROUTE = "PEN(c:#E61E1E,w:4px)"
_STYLE_WAYPOINT = "SYMBOL(c:#FFD700)"
_STYLE_EXCLUSION = "BRUSH(fc:#E61E1E66);PEN(c:#E61E1E,w:2px)"
_STYLE_SAFETY = "BRUSH(fc:#1EC81E33);PEN(c:#1EC81E,w:2px)"


def export_kml(route: str | os.PathLike, output: str | os.PathLike, *, zones: Sequence[str | os.PathLike] = (),
               safety: Sequence[str | os.PathLike] = (), zones_crs=None, cost: str | os.PathLike | None = None,
               overlay_px: int = 2048) -> KmlExport:
    """Write a mission plan for Google Earth: route, waypoints, zones and the cost as a ground overlay.

    Parameters
    ----------
    route : path-like
        Route GeoJSON.
    output : path-like
        ``.kml`` (the overlay image ``<stem>.cost.png`` beside it) or ``.kmz`` (image inside).
    zones, safety : sequence of path-like
        Exclusion zones (red) and safety zones (green), any vector format and CRS.
    cost : path-like, optional
        Cost raster drawn as a ground overlay (warped to lon/lat, at most ``overlay_px`` on a side).

    Raises
    ------
    VectorReadError, InputError, RasterReadError

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, route_on_array, write_route
    >>> from geonav.io.geotiff import write_geotiff
    >>> tmp = tempfile.mkdtemp()
    >>> grid = RasterGrid(20, 20, Affine(1.0, 0, 300000.0, 0, -1.0, 5000020.0), CRS.from_epsg(32619))
    >>> cost = np.full((20, 20), 2.0, np.float32)
    >>> write_geotiff(os.path.join(tmp, "cost.tif"), cost[None], grid)
    >>> _ = write_route(os.path.join(tmp, "route.geojson"), route_on_array(cost, grid, [grid.xy(0, 0), grid.xy(19, 19)]), grid)
    >>> res = export_kml(os.path.join(tmp, "route.geojson"), os.path.join(tmp, "plan.kmz"), cost=os.path.join(tmp, "cost.tif"))
    >>> res.waypoints, res.overlay, [os.path.basename(f) for f in res.files]
    (('start', 'goal'), True, ['plan.kmz'])
    """
    import shapely

    from geonav.io.geojson import read_route
    from geonav.io.kml import Placemark, render_cost_overlay, write_kml
    from geonav.io.zonefile import read_zone_polygons

    _check_count(overlay_px, "overlay_px")
    route = os.fspath(route)
    rf = read_route(route)
    lengths = _leg_lengths(rf)
    total = float(sum(lengths))
    names = _waypoint_names(rf, len(rf.legs) + 1)
    marks = []
    base = os.path.basename(route)
    legs_text = ", ".join(f"leg {k + 1} {v:.1f} m" for k, v in enumerate(lengths))
    n_zones = 0
    for paths, kind, style in ((zones, "exclusion", _STYLE_EXCLUSION), (safety, "safety", _STYLE_SAFETY)):
        for p in paths:
            polys = read_zone_polygons(p, _WGS84, kind=kind, zones_crs=zones_crs)
            for k, poly in enumerate(polys):
                n_zones += 1
                marks.append(Placemark(poly, f"{kind} zone {k + 1}", f"{kind} zone from {os.path.basename(os.fspath(p))}"
                                       + (": never entered" if kind == "exclusion" else ": travel only inside"), style))
    whole = _essential(_whole_lonlat(rf))
    marks.append(Placemark(shapely.linestrings(whole if len(whole) > 1 else np.vstack([whole, whole])), "route",
                           f"{base}: {len(lengths)} leg(s), {total:.1f} m in all ({legs_text})", _STYLE_ROUTE))
    for k, (lonlat, _props) in enumerate(rf.legs):
        marks.append(Placemark(shapely.points(lonlat[0]), names[k],
                               f"{names[k]}: leg {k + 1} to {names[k + 1]}, {lengths[k]:.1f} m", _STYLE_WAYPOINT))
    last = rf.legs[-1][0]
    marks.append(Placemark(shapely.points(last[-1]), names[-1], f"{names[-1]}: {total:.1f} m from the start",
                           _STYLE_WAYPOINT))
    overlay = render_cost_overlay(cost, max_side_px=int(overlay_px)) if cost is not None else None
    files = write_kml(output, marks, name=f"{os.path.splitext(base)[0]} (lrnav-geo)",
                      description=f"lrnav-geo plan: route {base}, {total:.1f} m"
                                  + (f", cost {os.path.basename(os.fspath(cost))}" if cost is not None else ""),
                      overlay=overlay)
    return KmlExport(os.fspath(output), tuple(files), n_zones, tuple(names), total, overlay is not None)
