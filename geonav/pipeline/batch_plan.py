"""Planning a batch: which tiles, on which mosaic grids, and which output pixels each tile owns (no Dask).

Tiles that share a CRS, a pixel size and a pixel phase (their origins differ by whole pixels), a band
count, a dtype and a nodata value form one **group**: one seamless mosaic, read through a GDAL VRT of
all its tiles, so each tile's halo comes from its neighbours. A user's VRT is a group of its own, its
tiles being its sources' rectangles.

Which output pixels a tile owns, on the group's output grid (see :mod:`geonav.core.blocks`): output
pixel ``i`` is centred on input pixel ``s*i + c0`` (dense ``s = 1, c0 = 0``; fast ``s = 4, c0 = P//2``);
a tile covering input rows ``[r0, r1)`` owns the output rows whose centre lies in them,
``ceil((r0 - c0) / s) <= i < ceil((r1 - c0) / s)``, clipped to the output grid, the first and last
tiles of the mosaic reaching its edges. An edge that two tiles share exactly (a regular tiling) is then
moved, for both, to the nearest multiple of the compute tile ``T`` (where both own at least ``2T``
across it), so that no compute tile straddles a seam (it would be computed by both tiles): a tile's
output then covers its footprint shifted by at most ``T/2`` output pixels at such seams. The tiles' outputs still partition the output grid, and every
pixel is computed from the mosaic, so the mosaic is unchanged.

A group at another GSD than the model's is planned on its mosaic *resampled* to the model's GSD (the
grid ``classify`` resamples the merged image to, :func:`geonav.core.gsd.grid_at_gsd`): each tile's
footprint is scaled onto it, a shared edge rounding to the same row or column for both tiles, and the
rules above apply there; the workers read the group's VRT through a warped VRT at that GSD.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
from dataclasses import dataclass, field

from affine import Affine

from geonav.core.blocks import ModeGeometry, output_grid
from geonav.errors import GeonavError, InputError, MissingCRS, RasterReadError
from geonav.grid import RasterGrid, Window
from geonav.io.manifest import file_fingerprint
from geonav.io.rasters import open_raster
from geonav.io.vrt import VrtSource, vrt_tiles, write_vrt

log = logging.getLogger(__name__)

__all__ = ["BatchTile", "TileGroup", "UnreadableTile", "plan_groups", "write_group_mosaic", "safe_name"]

_PHASE_TOL = 1e-6


@dataclass(frozen=True)
class BatchTile:
    """One input tile and the output pixels it owns.

    Attributes
    ----------
    name : str
        Output stem under ``OUTDIR/tiles/`` (unique in the batch, only ``[A-Za-z0-9._-]``).
    source : str
        The input file (for the record and its fingerprint).
    window : Window
        The tile's input pixels on the group's mosaic grid (the resampled grid of a resampled group).
    out_window : Window
        The output pixels it owns on the group's output grid (may be empty for a sliver).
    area_km2 : float
        Output area owned.
    native_window : Window or None
        Its pixels on the group's native mosaic grid (the VRT), for a resampled group; else None
        (``window``).
    """

    name: str
    source: str
    window: Window
    out_window: Window
    area_km2: float
    native_window: Window | None = None


@dataclass
class TileGroup:
    """Tiles forming one seamless mosaic."""

    label: str
    grid: RasterGrid
    out_grid: RasterGrid
    tiles: list[BatchTile]
    count: int
    dtype: str
    nodata: float | None
    color_interp: tuple[str, ...]
    user_vrt: str | None = None
    mosaic_path: str = ""
    fingerprints: dict[str, str] = field(default_factory=dict)
    #: a resampled group: the GSD (ground m) its mosaic is read at, and the tiles' own mosaic grid
    gsd_m: float | None = None
    native_grid: RasterGrid | None = None

    @property
    def area_km2(self) -> float:
        return sum(t.area_km2 for t in self.tiles)

    def describe(self) -> str:
        epsg = self.grid.crs.to_epsg()
        crs = f"EPSG:{epsg}" if epsg else self.grid.crs.name
        resampled = "" if self.native_grid is None else (
            f" (resampled from {self.native_grid.res[0]:g} m pixels to the model's {self.gsd_m:g} m GSD)")
        return (f"{self.label}: {len(self.tiles)} tile(s), {crs}, {self.grid.res[0]:g} m pixels{resampled}, "
                f"{self.grid.width}x{self.grid.height} px mosaic, {self.area_km2:.3f} km²")

    def inputs_key(self, tile: BatchTile, geometry: ModeGeometry) -> str:
        """Fingerprint of everything a tile's output depends on: the input tiles under its windows'
        halos, its place on the output grid (compute tiles are aligned on it) and the mode geometry."""
        need = geometry.input_window(tile.out_window) if tile.out_window.height and tile.out_window.width else tile.window
        if self.native_grid is not None:  # a resampled pixel also reads its native neighbours
            need = need.grow(2)
        deps = sorted((t.name, self.fingerprints.get(t.name, "")) for t in self.tiles
                      if _overlaps(t.window, need))
        doc = {"deps": deps, "out_window": list(_w(tile.out_window)), "out_transform": list(self.out_grid.transform)[:6],
               "out_shape": list(self.out_grid.shape), "crs": self.grid.crs.to_wkt(), "mosaic": self.user_vrt and
               self.fingerprints.get("__vrt__", ""), "geometry": [geometry.mode, geometry.patch_px, geometry.tile_px]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class UnreadableTile:
    """An input GDAL cannot open: recorded as failed, the others go on."""

    name: str
    source: str
    error: str


def _w(w: Window) -> tuple[int, int, int, int]:
    return (w.row_off, w.col_off, w.height, w.width)


def _overlaps(a: Window, b: Window) -> bool:
    i = a.intersection(b)
    return i.height > 0 and i.width > 0


def safe_name(path: str) -> str:
    """An output stem from a file name: the base name without extension, other characters as ``_``.

    A name is never a path: ``../../x.tif`` gives ``x``, so nothing read from a list, a VRT or a
    manifest can place an output outside the output folder.
    """
    stem = os.path.splitext(os.path.basename(path.replace("\\", "/")))[0]
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", stem).lstrip(".")
    return stem or "tile"


def _unique(names: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    taken = set(names)
    for n in names:
        if n in seen:
            k = seen[n] + 1
            while f"{n}_{k}" in taken:
                k += 1
            seen[n] = k
            taken.add(f"{n}_{k}")
            out.append(f"{n}_{k}")
        else:
            seen[n] = 1
            out.append(n)
    return out


@dataclass
class _Info:
    path: str
    grid: RasterGrid
    count: int
    dtype: str
    nodata: float | None
    color_interp: tuple[str, ...]
    vrt_tiles: list[tuple[str, Window]] | None = None


def _inspect(path: str) -> _Info:
    with open_raster(path) as src:
        ds = src.dataset
        nodatas = {v for v in ds.nodatavals}
        if len(nodatas) > 1:
            raise InputError(f"{path}: bands have different nodata values {sorted(map(str, nodatas))}; give every "
                             f"band the same one (gdal_edit.py -a_nodata V {path})")
        nd = ds.nodatavals[0] if ds.count else None
        ci = tuple(c.name.capitalize() if c is not None else "" for c in (ds.colorinterp or ()))
        tiles = vrt_tiles(path) if path.lower().endswith(".vrt") else None
        return _Info(path, src.grid, ds.count, ds.dtypes[0], nd, ci, tiles)


def _same_grid_phase(a: RasterGrid, b: RasterGrid) -> bool:
    if a.crs != b.crs:
        return False
    ta, tb = a.transform, b.transform
    if abs(ta.a - tb.a) > _PHASE_TOL * abs(ta.a) or abs(ta.e - tb.e) > _PHASE_TOL * abs(ta.e):
        return False
    dc, dr = (tb.c - ta.c) / ta.a, (tb.f - ta.f) / ta.e
    return abs(dc - round(dc)) < _PHASE_TOL and abs(dr - round(dr)) < _PHASE_TOL


def _nodata_key(v):
    return "nan" if isinstance(v, float) and math.isnan(v) else v


def plan_groups(paths: list[str], geometry: ModeGeometry, *, fingerprints: bool = True,
                gsd_m: float | None = None) -> tuple[list[TileGroup], list[UnreadableTile]]:
    """Group input rasters into seamless mosaics and assign each tile its output pixels.

    Parameters
    ----------
    paths : list of str
        Input GeoTIFFs or VRTs (see :func:`geonav.io.manifest.expand_inputs`).
    geometry : ModeGeometry
        The engine's mode, patch size and compute tile.
    fingerprints : bool
        Also fingerprint every input file (for the manifest).
    gsd_m : float, optional
        The model's GSD: a group whose ground GSD differs by more than 2 % is planned on its mosaic
        resampled to it (:func:`geonav.core.gsd.grid_at_gsd`: aligned with the mosaic's top-left
        corner), its tiles' windows scaled onto that grid (shared edges alike, so they still
        partition it); the workers read it through a warped VRT of the group's VRT.

    Returns
    -------
    groups : list of TileGroup
        Ordered by their first tile's path; labels ``g1``, ``g2``, ...
    unreadable : list of UnreadableTile
        Inputs GDAL cannot open (the run records them as failed).

    Raises
    ------
    MissingCRS, UnsupportedGeoreference
        A tile has no CRS or is not north-up (fix the file first).
    InputError
        Inputs have different band counts, or a group's tiles disagree on dtype or nodata.
    """
    infos: list[_Info] = []
    unreadable_paths: list[tuple[str, str]] = []
    for p in paths:
        try:
            infos.append(_inspect(p))
        except RasterReadError as exc:
            unreadable_paths.append((p, str(exc)))
        except (InputError, GeonavError) as exc:
            if not isinstance(exc, MissingCRS):
                raise
            raise MissingCRS(f"{p} has no CRS; every tile of a batch needs one: fix the file, e.g. "
                             f"gdal_edit.py -a_srs EPSG:xxxx {p}") from None
        except Exception as exc:  # noqa: BLE001 - GDAL errors of a damaged file: record it, go on
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            unreadable_paths.append((p, f"{p}: GDAL cannot read it ({first}); the file may be damaged"))
    counts = {}
    for i in infos:
        counts.setdefault(i.count, i.path)
    if len(counts) > 1:
        (ca, pa), (cb, pb) = list(counts.items())[:2]
        raise InputError(f"inputs have different band counts: {pa} has {ca}, {pb} has {cb}; give tiles with the same "
                         f"bands (one batch per band layout)")
    raw_groups: list[list[_Info]] = []
    for info in infos:
        if info.vrt_tiles is not None:
            raw_groups.append([info])
            continue
        for g in raw_groups:
            head = g[0]
            if head.vrt_tiles is None and _same_grid_phase(head.grid, info.grid):
                if info.dtype != head.dtype or _nodata_key(info.nodata) != _nodata_key(head.nodata):
                    raise InputError(f"{info.path} ({info.dtype}, nodata {info.nodata}) and {head.path} ({head.dtype}, "
                                     f"nodata {head.nodata}) are on one grid but differ in type or nodata; give all tiles "
                                     f"the same (gdal_translate -ot / gdal_edit.py -a_nodata)")
                g.append(info)
                break
        else:
            raw_groups.append([info])

    all_names = _unique([safe_name(p) for p, _ in unreadable_paths] + [
        safe_name(src) for g in raw_groups for info in g
        for src in ([s for s, _ in info.vrt_tiles] if info.vrt_tiles is not None else [info.path])])
    names = iter(all_names)
    unreadable = [UnreadableTile(next(names), p, e) for p, e in unreadable_paths]
    groups = []
    for gi, g in enumerate(raw_groups, 1):
        groups.append(_group(f"g{gi}", g, geometry, names, fingerprints, gsd_m))
    return groups, unreadable


def _resampled(grid: RasterGrid, placed: list[tuple[str, Window]], gsd_m: float | None):
    """``(grid, placed, native grid or None)``: the mosaic at ``gsd_m`` with its tiles' windows on it."""
    from geonav.core.gsd import grid_at_gsd, ground_gsd_m, same_gsd
    if gsd_m is None or same_gsd(ground_gsd_m(grid), gsd_m):
        return grid, placed, None
    new = grid_at_gsd(grid, gsd_m)
    ky, kx = abs(grid.transform.e / new.transform.e), abs(grid.transform.a / new.transform.a)

    def edge(a: int, full: int, new_full: int, k: float) -> int:
        return new_full if a >= full else min(max(int(math.floor(a * k + 0.5)), 0), new_full)

    out = []
    for src, w in placed:
        r0, r1 = edge(w.row_off, grid.height, new.height, ky), edge(w.row_off + w.height, grid.height, new.height, ky)
        c0, c1 = edge(w.col_off, grid.width, new.width, kx), edge(w.col_off + w.width, grid.width, new.width, kx)
        out.append((src, Window(r0, c0, max(r1 - r0, 0), max(c1 - c0, 0))))
    return new, out, grid


def _group(label: str, infos: list[_Info], geometry: ModeGeometry, names, fingerprints: bool,
           gsd_m: float | None = None) -> TileGroup:
    head = infos[0]
    t = head.grid.transform
    if head.vrt_tiles is not None:
        grid = head.grid
        base = os.path.dirname(head.path)
        placed = [(os.path.normpath(os.path.join(base, s)) if not os.path.isabs(s) else s, w) for s, w in head.vrt_tiles]
    else:
        cols = [round((i.grid.transform.c - t.c) / t.a) for i in infos]
        rows = [round((i.grid.transform.f - t.f) / t.e) for i in infos]
        c0, r0 = min(cols), min(rows)
        c1 = max(c + i.grid.width for c, i in zip(cols, infos))
        r1 = max(r + i.grid.height for r, i in zip(rows, infos))
        origin = t @ (c0, r0)
        grid = RasterGrid(r1 - r0, c1 - c0, Affine(t.a, 0.0, origin[0], 0.0, t.e, origin[1]), head.grid.crs)
        placed = [(i.path, Window(r - r0, c - c0, i.grid.height, i.grid.width)) for i, r, c in zip(infos, rows, cols)]
    native_placed = placed
    grid, placed, native_grid = _resampled(grid, placed, gsd_m)
    out = output_grid(grid, geometry)
    s, c0px = geometry.step_px, geometry.centre0_px
    px_km2 = out.pixel_area_m2() / 1e6

    def owned(a0: int, a1: int, full: int, out_n: int) -> tuple[int, int]:
        lo = 0 if a0 <= 0 else min(max(-(-(a0 - c0px) // s), 0), out_n)
        hi = out_n if a1 >= full else min(max(-(-(a1 - c0px) // s), 0), out_n)
        return lo, max(lo, hi)

    # An edge shared exactly with a neighbour (regular tilings) is moved to the nearest compute-tile edge,
    # on both sides alike, so that no compute tile straddles the seam and is computed twice; only where
    # both tiles own at least 2 compute tiles across it, so that no tile is left with nothing.
    T = geometry.tile_px
    exact = []
    for _, w in placed:
        ra, rb = owned(w.row_off, w.row_off + w.height, grid.height, out.height)
        ca, cb = owned(w.col_off, w.col_off + w.width, grid.width, out.width)
        exact.append((ra, rb, ca, cb))
    tops = {(w.row_off, w.col_off, w.width): i for i, (_, w) in enumerate(placed)}
    bottoms = {(w.row_off + w.height, w.col_off, w.width): i for i, (_, w) in enumerate(placed)}
    lefts = {(w.col_off, w.row_off, w.height): i for i, (_, w) in enumerate(placed)}
    rights = {(w.col_off + w.width, w.row_off, w.height): i for i, (_, w) in enumerate(placed)}

    def snap(b: int, me: int, other: int | None, axis: int, out_n: int) -> int:
        if other is None or other == me:
            return b
        la = exact[me][2 * axis + 1] - exact[me][2 * axis]
        lb = exact[other][2 * axis + 1] - exact[other][2 * axis]
        if min(la, lb) < 2 * T:
            return b
        return min(max((b + T // 2) // T * T, 0), out_n)

    tiles, fps = [], {}
    for i, (src, w) in enumerate(placed):
        ra, rb, ca, cb = exact[i]
        ra = snap(ra, i, bottoms.get((w.row_off, w.col_off, w.width)), 0, out.height)
        rb = snap(rb, i, tops.get((w.row_off + w.height, w.col_off, w.width)), 0, out.height)
        ca = snap(ca, i, rights.get((w.col_off, w.row_off, w.height)), 1, out.width)
        cb = snap(cb, i, lefts.get((w.col_off + w.width, w.row_off, w.height)), 1, out.width)
        ow = Window(ra, ca, max(rb - ra, 0), max(cb - ca, 0))
        name = next(names)
        tiles.append(BatchTile(name, src, w, ow, ow.height * ow.width * px_km2,
                               native_window=None if native_grid is None else native_placed[i][1]))
        if fingerprints:
            fps[name] = file_fingerprint(src) if os.path.isfile(src) else "missing"
    if fingerprints and head.vrt_tiles is not None:
        fps["__vrt__"] = file_fingerprint(head.path)
    return TileGroup(label, grid, out, tiles, head.count, head.dtype, head.nodata, head.color_interp,
                     user_vrt=head.path if head.vrt_tiles is not None else None,
                     mosaic_path=head.path if head.vrt_tiles is not None else "", fingerprints=fps,
                     gsd_m=None if native_grid is None else float(gsd_m), native_grid=native_grid)


def write_group_mosaic(group: TileGroup, path: str) -> str:
    """Write the VRT the workers read a group's pixels from (a user's VRT is used as it is), on the
    tiles' own grid (a resampled group is read through a warped VRT of it, ``gsd_m``)."""
    if group.user_vrt is not None:
        group.mosaic_path = group.user_vrt
        return group.user_vrt
    sources = [VrtSource(os.path.abspath(t.source), t.native_window or t.window) for t in group.tiles]
    write_vrt(path, group.native_grid or group.grid, sources, count=group.count, dtype=group.dtype, nodata=group.nodata,
              mask_from_sources=group.nodata is None, color_interp=group.color_interp)
    group.mosaic_path = path
    return path
