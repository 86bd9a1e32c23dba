"""Atomic, tiled, compressed GeoTIFF writing, window by window.

Every output is written to a temporary name beside the target and renamed only when complete, so an
interrupted run never leaves a half-written file at the target path.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading
import uuid
from typing import Iterator, Mapping, Sequence

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.enums import Resampling

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["atomic_path", "refuse_overwrite", "GeoTiffWriter", "write_geotiff"]

#: a COG's intermediate file is left uncompressed up to this many bytes of pixels
INTERMEDIATE_RAW_MAX_BYTES = 2 * 1024 ** 3


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` only if the block succeeds.

    The temporary name ends in ``.tmp.<ext>`` so GDAL still picks the right driver, and is removed on
    any failure (including KeyboardInterrupt).
    """
    target = os.fspath(target)
    parent = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(parent):
        raise InputError(f"{target}: output folder {parent} does not exist; create it first")
    base, ext = os.path.splitext(os.path.basename(target))
    tmp = os.path.join(parent, f".{base}.{uuid.uuid4().hex[:8]}.tmp{ext}")
    previous = _raise_on_sigterm()
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        for leftover in (tmp, tmp + ".aux.xml", tmp + ".ovr"):
            if os.path.exists(leftover):
                os.remove(leftover)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    aux = target + ".aux.xml"
    if os.path.exists(aux) and os.path.getmtime(aux) < os.path.getmtime(target):
        os.remove(aux)  # a stale sidecar from an earlier file would override the new metadata


def _sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through atomic_path, which removes its temporary


def _raise_on_sigterm():
    """Turn SIGTERM (``kill``, a scheduler's time limit) into ``SystemExit`` while a temporary exists.

    Returns the handler to restore, or ``None`` when nothing was installed (not the main thread, or
    someone else already handles SIGTERM).
    """
    if threading.current_thread() is not threading.main_thread():
        return None
    try:
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return None
        return signal.signal(signal.SIGTERM, _sigterm)
    except (ValueError, OSError):
        return None


def refuse_overwrite(outputs: Mapping[str, str | os.PathLike | None],
                     inputs: Mapping[str, str | os.PathLike | Sequence[str | os.PathLike] | None]) -> None:
    """Refuse outputs that would replace an input file, two outputs naming one file, or a missing folder.

    Checked before any work, so a run never writes its first output and then fails on the second.

    Parameters
    ----------
    outputs : mapping option name -> output path (``None`` entries are ignored), e.g. ``{"-o": "x.tif"}``
    inputs : mapping description -> input path or paths, e.g. ``{"the input image": "ortho.tif"}``;
        a shapefile input protects its ``.shx``/``.dbf``/``.prj``/``.cpg`` sidecars too.

    Raises
    ------
    InputError
        Naming the option, the file and what to do.
    """
    def paths(v):
        if v is None:
            return []
        return [os.fspath(x) for x in ([v] if isinstance(v, (str, os.PathLike)) else v) if x is not None]

    def same(a: str, b: str) -> bool:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
        return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))

    protected = []
    for what, value in inputs.items():
        for p in paths(value):
            protected.append((what, p, p))
            stem, ext = os.path.splitext(p)
            if ext.lower() == ".shp":
                protected += [(what, p, stem + e) for e in (".shx", ".dbf", ".prj", ".cpg")]
    seen: list[tuple[str, str]] = []
    for option, value in outputs.items():
        for out in paths(value):
            parent = os.path.dirname(os.path.abspath(out))
            if not os.path.isdir(parent):
                raise InputError(f"{out}: output folder {parent} does not exist; create it first")
            for what, shown, p in protected:
                if same(out, p):
                    raise InputError(f"{option} {out} would overwrite {what} {shown}; choose another output name")
            for other_opt, other in seen:
                if same(out, other):
                    raise InputError(f"{other_opt} and {option} both name {out}; give each output its own name")
            seen.append((option, out))


class GeoTiffWriter:
    """Write a multi-band GeoTIFF window by window on a :class:`RasterGrid`.

    Use as a context manager; the file appears at ``path`` only when the ``with`` block ends without
    error. Tiled (``block_px``), DEFLATE-compressed with a predictor, band descriptions set, optional
    overviews, and, with ``cog=True``, rewritten as a Cloud-Optimized GeoTIFF.
    """

    def __init__(self, path: str | os.PathLike, grid: RasterGrid, *, count: int, dtype: str,
                 nodata: float | int | None = None, band_names: Sequence[str] | None = None,
                 block_px: int = 256, overviews: bool = False, cog: bool = False,
                 tags: dict | None = None, band_tags: Sequence[dict] | None = None,
                 scales: Sequence[float] | None = None, offsets: Sequence[float] | None = None,
                 overview_resampling: Resampling = Resampling.average,
                 compress: str = "deflate", level: int | None = None) -> None:
        if compress.lower() not in ("deflate", "zstd", "lzw"):
            raise InputError(f"compression {compress!r} is not supported; use deflate, zstd or lzw")
        if band_names is not None and len(band_names) != count:
            raise InputError(f"{len(band_names)} band names given for {count} bands")
        self.path = os.fspath(path)
        self.grid = grid
        self.count = count
        self.dtype = np.dtype(dtype).name
        self.nodata = nodata
        self.band_names = list(band_names) if band_names else None
        self.block_px = block_px
        self.overviews = overviews or cog
        self.cog = cog
        self.tags = tags or {}
        self.band_tags = band_tags
        self.scales = scales
        self.offsets = offsets
        self.overview_resampling = overview_resampling
        self.compress = compress.lower()
        self.level = level
        self._atomic = None
        self._ds = None
        self._block_ovr = None

    def profile(self) -> dict:
        kind = np.dtype(self.dtype).kind
        predictor = 3 if kind == "f" else 2
        tiled = self.grid.height >= 16 and self.grid.width >= 16
        prof = dict(driver="GTiff", height=self.grid.height, width=self.grid.width, count=self.count,
                    dtype=self.dtype, crs=self.grid.crs.to_wkt(), transform=self.grid.transform,
                    compress=self.compress, predictor=predictor, BIGTIFF="IF_SAFER")
        if self.cog:
            # the intermediate is rewritten by the COG driver, which compresses once for real: keep it
            # uncompressed (measured: half the CPU of a zstd-1 intermediate, write + COG copy), or, when
            # that would take much disk, zstd level 1 without a predictor (the cheapest compressed form)
            raw = self.grid.height * self.grid.width * self.count * np.dtype(self.dtype).itemsize
            del prof["predictor"]
            if raw <= INTERMEDIATE_RAW_MAX_BYTES:
                del prof["compress"]
            else:
                prof.update(compress="zstd", zstd_level=1)
        elif self.level is not None and self.compress in ("deflate", "zstd"):
            prof["zlevel" if self.compress == "deflate" else "zstd_level"] = self.level
        if tiled:
            bs = max(16, min(self.block_px, 512) // 16 * 16)
            prof.update(tiled=True, blockxsize=bs, blockysize=bs)
        if self.nodata is not None:
            prof["nodata"] = self.nodata
        return prof

    def __enter__(self) -> "GeoTiffWriter":
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._tmp = tmp
        try:
            self._open(tmp)
        except BaseException as exc:  # the temporary must not outlive a failed start
            if self._ds is not None:
                self._ds.close()
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def _open(self, tmp: str) -> None:
        self._ds = rasterio.open(tmp, "w", **self.profile())
        if self.band_names:
            for i, name in enumerate(self.band_names, start=1):
                self._ds.set_band_description(i, name)
        if self.tags:
            self._ds.update_tags(**{k: str(v) for k, v in self.tags.items()})
        if self.band_tags:
            for i, t in enumerate(self.band_tags, start=1):
                self._ds.update_tags(i, **{k: str(v) for k, v in t.items()})
        if self.scales is not None:
            self._ds.scales = tuple(self.scales)
        if self.offsets is not None:
            self._ds.offsets = tuple(self.offsets)
        factors = _overview_factors(self.grid.height, self.grid.width) if self.cog else []
        if factors and self.overview_resampling == Resampling.average:
            # average overviews from the blocks as they arrive: finishing never re-reads the file
            from geonav.io.overviews import BlockOverviews
            self._block_ovr = BlockOverviews(tmp, self.grid, factors, count=self.count, dtype=self.dtype,
                                             nodata=self.nodata).open()

    def write(self, data: np.ndarray, window: Window | None = None) -> None:
        """Write ``(C, h, w)`` (or ``(h, w)`` for one band) at ``window`` (default: whole grid)."""
        if data.ndim == 2:
            data = data[None]
        if data.shape[0] != self.count:
            raise InputError(f"writing {data.shape[0]} bands into a {self.count}-band file")
        window = window or self.grid.full_window()
        data = data.astype(self.dtype, copy=False)
        self._ds.write(data, window=window.to_rasterio())
        if self._block_ovr is not None:
            if self._block_ovr.accepts(window):
                self._block_ovr.add(data, window)
            else:  # a window off the coarsest level's grid: GDAL builds the overviews at the end instead
                self._block_ovr.remove()
                self._block_ovr = None

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                try:
                    self._finish()
                except BaseException as fin_exc:  # a failure while finishing must still remove the temporary
                    self._atomic.__exit__(type(fin_exc), fin_exc, fin_exc.__traceback__)
                    raise
            else:
                self._ds.close()
            return bool(self._atomic.__exit__(exc_type, exc, tb))
        finally:
            if self._block_ovr is not None:
                self._block_ovr.remove()  # the per-level temporaries, on every exit path

    def _finish(self) -> None:
        try:
            if self.overviews and self._block_ovr is None:
                factors = _overview_factors(self.grid.height, self.grid.width)
                if factors:
                    self._ds.build_overviews(factors, self.overview_resampling)
                    self._ds.update_tags(ns="rio_overview", resampling=self.overview_resampling.name)
        finally:
            self._ds.close()
        if self.cog:
            cog_tmp = self._tmp + ".cog.tif"
            src = self._tmp
            try:
                if self._block_ovr is not None:
                    src = self._block_ovr.attach(self._tmp + ".vrt")
                level = {} if self.level is None else {"level": self.level}
                # NUM_THREADS: the COG driver compresses tiles on all cores (nothing else runs by now)
                rasterio.shutil.copy(src, cog_tmp, driver="COG", compress=self.compress.upper(),
                                     predictor="YES", **level, blocksize=max(16, min(self.block_px, 512) // 16 * 16),
                                     overviews="FORCE_USE_EXISTING", BIGTIFF="IF_SAFER", num_threads="ALL_CPUS")
                os.replace(cog_tmp, self._tmp)
            finally:
                for leftover in (cog_tmp, self._tmp + ".vrt"):
                    if os.path.exists(leftover):
                        os.remove(leftover)


def _overview_factors(height: int, width: int, min_px: int = 256) -> list[int]:
    factors, f = [], 2
    while max(height, width) / f >= min_px / 2 and f <= 1024:
        factors.append(f)
        f *= 2
    return factors


def write_geotiff(path: str | os.PathLike, data: np.ndarray, grid: RasterGrid, **kwargs) -> None:
    """Write a whole ``(C, H, W)`` array atomically (see :class:`GeoTiffWriter` for options)."""
    if data.ndim == 2:
        data = data[None]
    with GeoTiffWriter(path, grid, count=data.shape[0], dtype=data.dtype.name, **kwargs) as w:
        w.write(data)
