"""Planning a batch: which tiles, on which mosaic grids, and which output pixels each tile owns (no Dask).

Tiles that share a CRS, a pixel size and a pixel phase (their origins differ by whole pixels), a band
count, a dtype and a nodata value form one **group**: one seamless mosaic, each tile's halo read from
its neighbours. A VRT with one source is a tile like a GeoTIFF; a VRT of several sources (e.g. from
``gdalbuildvrt``) is a group of its own, its tiles being its sources' rectangles.

Which output pixels a tile owns, on the group's output grid (see :mod:`geonav.core.blocks`): output
pixel ``i`` is centred on input pixel ``s*i + c0`` (dense ``s = 1, c0 = 0``; fast ``s = 4, c0 = P//2``);
a tile covering input rows ``[r0, r1)`` owns the output rows whose centre lies in them,
``ceil((r0 - c0) / s) <= i < ceil((r1 - c0) / s)``, clipped to the output grid, the first and last
tiles of the mosaic reaching its edges. An edge that two tiles share exactly (a regular tiling) is then
moved, for both, to the nearest multiple of the compute tile ``T`` (where both own at least ``2T``
across it), so that no compute tile straddles a seam (it would be computed by both tiles): a tile's
output then covers its footprint shifted by at most ``T/2`` output pixels at such seams. The tiles'
outputs still partition the output grid, and every pixel is computed from the mosaic, so the mosaic is
unchanged.

A group at another GSD than the model's is planned on its mosaic *resampled* to the model's GSD (the
grid ``classify`` resamples the merged image to, :func:`geonav.core.gsd.grid_at_gsd`): each tile's
footprint is scaled onto it, a shared edge rounding to the same row or column for both tiles, and the
rules above apply there; the workers read the group's VRT through a warped VRT at that GSD.

Scale (10^5 tiles): headers are read in threads without GDAL listing the folder on each open, or taken
from the manifest for unchanged files (:mod:`geonav.io.headers`); tiles are grouped through a hash of
their grid; the tiles under a window are found through a grid of cells (:class:`TileIndex`), not by
scanning the group; a file's fingerprint is computed once, when first needed, and reused from the
manifest while its size and modification time are unchanged. Each tile is read by its worker through
a VRT of just the tiles under its halo (:meth:`TileGroup.sources_for`), which reads the same pixels as
the VRT of the whole group (GDAL reads each window from the sources that overlap it), without parsing
a 10^5-source file per tile.
"""
from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from typing import Callable

from affine import Affine
from pyproj import CRS

from geonav.core.blocks import ModeGeometry, output_grid
from geonav.errors import InputError, MissingCRS, UnsupportedGeoreference
from geonav.grid import RasterGrid, Window
from geonav.io.headers import HeaderError, RasterHeader, read_headers
from geonav.io.manifest import FingerprintCache
from geonav.io.vrt import VrtSource, vrt_tiles, write_vrt

log = logging.getLogger(__name__)

__all__ = ["BatchTile", "TileGroup", "TileIndex", "UnreadableTile", "plan_groups", "write_group_mosaic",
           "safe_name", "tile_order", "gc_paused"]

_PHASE_TOL = 1e-6
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")


@contextlib.contextmanager
def gc_paused():
    """Python's cyclic garbage collector paused for the enclosed block, then restored.

    A plan of 10^5 tiles allocates millions of small objects that all stay alive (records, headers,
    windows): every collection the allocations trigger walks all of them again, about a third of the
    planning time at 3x10^4 tiles. Planning makes no reference cycles worth collecting meanwhile.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@dataclass(frozen=True, slots=True)  # slots: 10^5 of them in a batch plan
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


class TileIndex:
    """The tiles of a group by grid cell: which tiles a window overlaps, without scanning them all.

    Cells are the size of the group's median tile, so a window meets a handful of cells; the tiles
    returned keep the group's order (the order a VRT draws overlapping tiles in).
    """

    def __init__(self, windows: list[Window]) -> None:
        hs = sorted(w.height for w in windows if w.height) or [1]
        ws = sorted(w.width for w in windows if w.width) or [1]
        self.ch, self.cw = max(1, hs[len(hs) // 2]), max(1, ws[len(ws) // 2])
        self.windows = windows
        self.cells: dict[tuple[int, int], list[int]] = {}
        self.large: list[int] = []  # tiles far larger than the median tile: checked by every query
        for i, w in enumerate(windows):
            if not (w.height and w.width):
                continue
            keys = self._keys(w)
            if keys is None:
                self.large.append(i)
                continue
            for key in keys:
                self.cells.setdefault(key, []).append(i)

    def _keys(self, w: Window):
        """The cells ``w`` meets, or None when they are too many (a window far larger than the median tile)."""
        r0, r1 = w.row_off // self.ch, (w.row_off + w.height - 1) // self.ch
        c0, c1 = w.col_off // self.cw, (w.col_off + w.width - 1) // self.cw
        if (r1 - r0 + 1) * (c1 - c0 + 1) > 4 * len(self.windows) + 16:
            return None
        return [(r, c) for r in range(r0, r1 + 1) for c in range(c0, c1 + 1)]

    def overlapping(self, w: Window) -> list[int]:
        """Indexes of the tiles whose window overlaps ``w``, in group order."""
        if not (w.height and w.width):
            return []
        keys = self._keys(w)
        if keys is None:  # a window far larger than the median tile: a scan is cheaper than its cells
            return [i for i, t in enumerate(self.windows) if t.height and t.width and _overlaps(t, w)]
        found: set[int] = set(self.large)
        for key in keys:
            found.update(self.cells.get(key, ()))
        return sorted(i for i in found if _overlaps(self.windows[i], w))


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
    #: a resampled group: the GSD (ground m) its mosaic is read at, and the tiles' own mosaic grid
    gsd_m: float | None = None
    native_grid: RasterGrid | None = None
    #: fingerprints of the input files (shared by all groups of a plan)
    fp_cache: FingerprintCache = field(default_factory=FingerprintCache)
    #: tile name -> the files its pixels come from besides itself (a VRT tile's sources)
    extra_files: dict[str, tuple[str, ...]] = field(default_factory=dict)
    _index: TileIndex | None = field(default=None, repr=False)
    _native_index: TileIndex | None = field(default=None, repr=False)
    _fps: dict[str, str] = field(default_factory=dict, repr=False)
    _crs_wkt: str | None = field(default=None, repr=False)
    _by_name: dict[str, int] | None = field(default=None, repr=False)
    _key_parts: dict[tuple, tuple] = field(default_factory=dict, repr=False)

    @property
    def area_km2(self) -> float:
        return sum(t.area_km2 for t in self.tiles)

    @property
    def index(self) -> TileIndex:
        if self._index is None:
            self._index = TileIndex([t.window for t in self.tiles])
        return self._index

    def describe(self) -> str:
        epsg = self.grid.crs.to_epsg()
        crs = f"EPSG:{epsg}" if epsg else self.grid.crs.name
        resampled = "" if self.native_grid is None else (
            f" (resampled from {self.native_grid.res[0]:g} m pixels to the model's {self.gsd_m:g} m GSD)")
        return (f"{self.label}: {len(self.tiles)} tile(s), {crs}, {self.grid.res[0]:g} m pixels{resampled}, "
                f"{self.grid.width}x{self.grid.height} px mosaic, {self.area_km2:.3f} km²")

    def tile(self, name: str) -> BatchTile:
        if self._by_name is None:
            self._by_name = {t.name: i for i, t in enumerate(self.tiles)}
        return self.tiles[self._by_name[name]]

    def fingerprint(self, name: str) -> str:
        """The fingerprint of a tile's input: its file's (size, mtime, first and last MiB), and, for a VRT
        tile, the size and modification time of the files it reads; a user VRT's ``__vrt__`` entry is the
        VRT file's own."""
        fp = self._fps.get(name)
        if fp is not None:
            return fp
        if name == "__vrt__":
            fp = self.fp_cache.get(self.user_vrt) if self.user_vrt else ""
        else:
            t = self.tile(name)
            fp = self.fp_cache.get(t.source)  # "missing" when it is not a readable file
            extra = self.extra_files.get(name)
            if extra:  # a VRT tile's sources: often one file under 10^5 tiles, stat'ed once
                stats = ";".join(f"{os.path.basename(p)}:{self.fp_cache.stat(p)}" for p in extra)
                fp = hashlib.sha256(f"{fp}|{stats}".encode()).hexdigest()
        self._fps[name] = fp
        return fp

    def need_window(self, tile: BatchTile, geometry: ModeGeometry) -> Window:
        """The mosaic pixels a tile's outputs are computed from (its output window's input, halo included)."""
        ow = tile.out_window
        need = geometry.input_window(ow) if ow.height and ow.width else tile.window
        if self.native_grid is not None:  # a resampled pixel also reads its native neighbours
            need = need.grow(2)
        return need

    def inputs_key(self, tile: BatchTile, geometry: ModeGeometry) -> str:
        """Fingerprint of everything a tile's output depends on: the input tiles under its windows'
        halos, its place on the output grid (compute tiles are aligned on it) and the mode geometry."""
        need = self.need_window(tile, geometry)
        tiles, fingerprint = self.tiles, self.fingerprint
        deps = sorted((tiles[i].name, fingerprint(tiles[i].name)) for i in self.index.overlapping(need))
        # the SHA-256 of json.dumps(doc, sort_keys=True) of the document
        #   {"crs", "deps", "geometry", "mosaic", "out_shape", "out_transform", "out_window"}
        # (keys in that order), its parts that are the same for every tile of the group hashed once
        gkey = (geometry.mode, geometry.patch_px, geometry.tile_px)
        parts = self._key_parts.get(gkey)
        if parts is None:
            if self._crs_wkt is None:
                self._crs_wkt = self.grid.crs.to_wkt()
            head = hashlib.sha256(('{"crs": ' + json.dumps(self._crs_wkt) + ', "deps": ').encode())
            middle = (', "geometry": ' + json.dumps(list(gkey)) + ', "mosaic": '
                      + json.dumps(self.user_vrt and self.fingerprint("__vrt__")) + ', "out_shape": '
                      + json.dumps(list(self.out_grid.shape)) + ', "out_transform": '
                      + json.dumps(list(self.out_grid.transform)[:6]) + ', "out_window": ')
            parts = self._key_parts[gkey] = (head, middle)
        h = parts[0].copy()
        ow = tile.out_window
        h.update(f"{json.dumps(deps)}{parts[1]}[{ow.row_off}, {ow.col_off}, {ow.height}, {ow.width}]}}".encode())
        return h.hexdigest()

    def sources_for(self, tile: BatchTile, geometry: ModeGeometry) -> tuple[tuple[str, Window], ...] | None:
        """``(file, window on the mosaic grid)`` of every tile under ``tile``'s halo, in mosaic order: a VRT
        of just these reads the pixels the whole group's VRT gives there. None for a user's VRT and a
        resampled group (their workers read the whole mosaic)."""
        if self.user_vrt is not None or self.native_grid is not None:
            return None
        need = self.need_window(tile, geometry)
        return tuple((os.path.abspath(self.tiles[i].source), self.tiles[i].window) for i in self.index.overlapping(need))


@dataclass(frozen=True)
class UnreadableTile:
    """An input GDAL cannot open: recorded as failed, the others go on."""

    name: str
    source: str
    error: str


def _w(w: Window) -> tuple[int, int, int, int]:
    return (w.row_off, w.col_off, w.height, w.width)


def _overlaps(a: Window, b: Window) -> bool:
    return (a.row_off < b.row_off + b.height and b.row_off < a.row_off + a.height
            and a.col_off < b.col_off + b.width and b.col_off < a.col_off + a.width
            and a.height > 0 and a.width > 0 and b.height > 0 and b.width > 0)


def safe_name(path: str) -> str:
    """An output stem from a file name: the base name without extension, other characters as ``_``.

    A name is never a path: ``../../x.tif`` gives ``x``, so nothing read from a list, a VRT or a
    manifest can place an output outside the output folder.
    """
    stem = os.path.splitext(os.path.basename(path.replace("\\", "/")))[0]
    stem = _UNSAFE.sub("_", stem).lstrip(".")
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
    extra_files: tuple[str, ...] = ()


class _Crs:
    """One pyproj CRS per distinct WKT (parsing a CRS costs more than opening a small file)."""

    def __init__(self) -> None:
        self.by_wkt: dict[str, CRS] = {}

    def get(self, wkt: str) -> CRS:
        crs = self.by_wkt.get(wkt)
        if crs is None:
            crs = self.by_wkt[wkt] = CRS.from_user_input(wkt)
        return crs


def _info(h: RasterHeader, crs: _Crs) -> _Info:
    """A header checked as :func:`geonav.io.rasters.grid_of` checks a raster (CRS, north-up)."""
    p = h.path
    if h.band_nodata > 1:
        raise InputError(f"{p}: bands have different nodata values; give every band the same one "
                         f"(gdal_edit.py -a_nodata V {p})")
    if h.crs_wkt is None:
        if h.gcps:
            raise UnsupportedGeoreference(f"{p} is georeferenced only by {h.gcps} GCPs; warp it to a grid first: "
                                          f"gdalwarp -r bilinear {os.path.basename(p)} warped.tif")
        raise MissingCRS(f"{p} has no CRS; every tile of a batch needs one: fix the file, e.g. "
                         f"gdal_edit.py -a_srs EPSG:xxxx {p}")
    a, b, c, d, e, f = h.transform
    if b != 0 or d != 0:
        raise UnsupportedGeoreference(f"{p} is rotated or sheared; warp it north-up first: "
                                      f"gdalwarp -r bilinear {os.path.basename(p)} north_up.tif")
    grid = RasterGrid(h.height, h.width, Affine(a, b, c, d, e, f), crs.get(h.crs_wkt))
    tiles = vrt_tiles(p) if h.is_mosaic else None
    extra = h.source_files if h.vrt_sources == 1 else ()
    return _Info(p, grid, h.count, h.dtype, h.nodata, h.color_interp, tiles, extra)


def _grid_key(info: _Info) -> tuple:
    """A hash key equal for tiles on one grid (CRS, pixel size, phase); near-equal floats are caught by
    comparing with the groups' heads when a key is new (:func:`_same_grid_phase`)."""
    t = info.grid.transform
    ph_c = round((t.c / t.a) % 1.0, 5) % 1.0
    ph_r = round((t.f / t.e) % 1.0, 5) % 1.0
    return (id(info.grid.crs), float(f"{t.a:.9g}"), float(f"{t.e:.9g}"), ph_c, ph_r)


def _same_grid_phase(a: RasterGrid, b: RasterGrid) -> bool:
    if a.crs is not b.crs and a.crs != b.crs:
        return False
    ta, tb = a.transform, b.transform
    if abs(ta.a - tb.a) > _PHASE_TOL * abs(ta.a) or abs(ta.e - tb.e) > _PHASE_TOL * abs(ta.e):
        return False
    dc, dr = (tb.c - ta.c) / ta.a, (tb.f - ta.f) / ta.e
    return abs(dc - round(dc)) < _PHASE_TOL and abs(dr - round(dr)) < _PHASE_TOL


def _nodata_key(v):
    return "nan" if isinstance(v, float) and math.isnan(v) else v


def plan_groups(paths: list[str], geometry: ModeGeometry, *, fingerprints: bool = True,
                gsd_m: float | None = None, cached_header: Callable[[str], RasterHeader | None] | None = None,
                fp_cache: FingerprintCache | None = None, progress: Callable[[int, int], None] | None = None,
                headers_out: dict[str, RasterHeader] | None = None
                ) -> tuple[list[TileGroup], list[UnreadableTile]]:
    """Group input rasters into seamless mosaics and assign each tile its output pixels.

    Parameters
    ----------
    paths : list of str
        Input GeoTIFFs or VRTs (see :func:`geonav.io.manifest.expand_inputs`).
    geometry : ModeGeometry
        The engine's mode, patch size and compute tile.
    fingerprints : bool
        Kept for callers of earlier versions: fingerprints are computed when first asked for
        (:meth:`TileGroup.fingerprint`), through ``fp_cache``.
    gsd_m : float, optional
        The model's GSD: a group whose ground GSD differs by more than 2 % is planned on its mosaic
        resampled to it (:func:`geonav.core.gsd.grid_at_gsd`: aligned with the mosaic's top-left
        corner), its tiles' windows scaled onto that grid (shared edges alike, so they still
        partition it); the workers read it through a warped VRT of the group's VRT.
    cached_header : callable(path) -> RasterHeader or None, optional
        Headers known from an earlier run (still valid); those files are not opened.
    fp_cache : FingerprintCache, optional
        Fingerprints known from an earlier run.
    progress : callable(done, total), optional
        Headers read.
    headers_out : dict, optional
        Filled with every header read or reused, by path (for the manifest).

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
    with gc_paused():
        return _plan_groups(paths, geometry, gsd_m, cached_header, fp_cache, progress, headers_out)


def _plan_groups(paths, geometry, gsd_m, cached_header, fp_cache, progress, headers_out):
    fp_cache = fp_cache or FingerprintCache()
    crs = _Crs()
    infos: list[_Info] = []
    unreadable_paths: list[tuple[str, str]] = []
    for h in read_headers(paths, cached=cached_header, progress=progress):
        if isinstance(h, HeaderError):
            unreadable_paths.append((h.path, h.message))
            continue
        if headers_out is not None:
            headers_out[h.path] = h
        infos.append(_info(h, crs))
    counts = {}
    for i in infos:
        counts.setdefault(i.count, i.path)
    if len(counts) > 1:
        (ca, pa), (cb, pb) = list(counts.items())[:2]
        raise InputError(f"inputs have different band counts: {pa} has {ca}, {pb} has {cb}; give tiles with the same "
                         f"bands (one batch per band layout)")
    raw_groups: list[list[_Info]] = []
    by_key: dict[tuple, int] = {}
    for info in infos:
        if info.vrt_tiles is not None:
            raw_groups.append([info])
            continue
        key = _grid_key(info)
        gi = by_key.get(key)
        if gi is None:  # a new key: the same grid as a group's head within the tolerance, or a new group
            gi = next((k for k, g in enumerate(raw_groups)
                       if g[0].vrt_tiles is None and _same_grid_phase(g[0].grid, info.grid)), None)
            if gi is None:
                raw_groups.append([])
                gi = len(raw_groups) - 1
            by_key[key] = gi
        g = raw_groups[gi]
        if g:
            head = g[0]
            if info.dtype != head.dtype or _nodata_key(info.nodata) != _nodata_key(head.nodata):
                raise InputError(f"{info.path} ({info.dtype}, nodata {info.nodata}) and {head.path} ({head.dtype}, "
                                 f"nodata {head.nodata}) are on one grid but differ in type or nodata; give all tiles "
                                 f"the same (gdal_translate -ot / gdal_edit.py -a_nodata)")
        g.append(info)

    all_names = _unique([safe_name(p) for p, _ in unreadable_paths] + [
        safe_name(src) for g in raw_groups for info in g
        for src in ([s for s, _ in info.vrt_tiles] if info.vrt_tiles is not None else [info.path])])
    names = iter(all_names)
    unreadable = [UnreadableTile(next(names), p, e) for p, e in unreadable_paths]
    groups = []
    for gi, g in enumerate(raw_groups, 1):
        groups.append(_group(f"g{gi}", g, geometry, names, gsd_m, fp_cache))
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


def _group(label: str, infos: list[_Info], geometry: ModeGeometry, names, gsd_m: float | None,
           fp_cache: FingerprintCache) -> TileGroup:
    head = infos[0]
    t = head.grid.transform
    extra: dict[int, tuple[str, ...]] = {}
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
        extra = {k: i.extra_files for k, i in enumerate(infos) if i.extra_files}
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

    tiles = []
    extra_files = {}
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
        if i in extra:
            extra_files[name] = extra[i]
    return TileGroup(label, grid, out, tiles, head.count, head.dtype, head.nodata, head.color_interp,
                     user_vrt=head.path if head.vrt_tiles is not None else None,
                     mosaic_path=head.path if head.vrt_tiles is not None else "",
                     gsd_m=None if native_grid is None else float(gsd_m), native_grid=native_grid,
                     fp_cache=fp_cache, extra_files=extra_files)


def tile_order(group: TileGroup) -> list[str]:
    """The group's tile names in the order to run them: rows of tiles, alternately left to right and right
    to left, so that each tile follows a neighbour (its halo's input blocks may still be cached)."""
    if not group.tiles:
        return []
    idx = group.index
    rows: dict[int, list[BatchTile]] = {}
    for t in group.tiles:
        rows.setdefault(t.window.row_off // idx.ch, []).append(t)
    out = []
    for k, r in enumerate(sorted(rows)):
        band = sorted(rows[r], key=lambda t: (t.window.col_off, t.window.row_off), reverse=bool(k % 2))
        out += [t.name for t in band]
    return out


def write_group_mosaic(group: TileGroup, path: str) -> str:
    """Write the VRT of a group's whole mosaic (a user's VRT is used as it is), on the tiles' own grid
    (a resampled group is read through a warped VRT of it, ``gsd_m``)."""
    if group.user_vrt is not None:
        group.mosaic_path = group.user_vrt
        return group.user_vrt
    sources = [VrtSource(os.path.abspath(t.source), t.native_window or t.window) for t in group.tiles]
    write_vrt(path, group.native_grid or group.grid, sources, count=group.count, dtype=group.dtype, nodata=group.nodata,
              mask_from_sources=group.nodata is None, color_interp=group.color_interp)
    group.mosaic_path = path
    return path
