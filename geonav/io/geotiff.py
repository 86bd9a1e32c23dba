"""Tiled, compressed GeoTIFF / Cloud-Optimized GeoTIFF writing, window by window, atomically.

A *GeoTIFF tile* (``geotiff_tile_px``) is the internal tile of the file (``BLOCKXSIZE``); it is unrelated
to the processing blocks a pipeline reads and writes (:mod:`geonav.core.blocks`). The file is written
through :func:`geonav.io.atomic.atomic_path`, so it appears at its target only when complete.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.enums import Resampling

from geonav.errors import InputError, OutputError
from geonav.grid import RasterGrid, Window
from geonav.io.atomic import atomic_path

__all__ = ["GeoTiffWriter", "write_geotiff"]

#: GDAL block cache while the COG driver copies the intermediate file into the final COG
COG_COPY_CACHE_BYTES = 16 * 1024 * 1024
#: a COG's intermediate file is left uncompressed up to this many bytes of pixels
INTERMEDIATE_RAW_MAX_BYTES = 2 * 1024 ** 3
#: a file of which less than this share of the pixels was written is copied to its final layout by
#: GDAL's GTiff driver (which skips unwritten blocks) rather than its COG driver (which reads them)
SPARSE_COPY_SHARE = 0.5


class GeoTiffWriter:
    """Write a multi-band GeoTIFF window by window on a :class:`RasterGrid`.

    Use as a context manager; the file appears at ``path`` only when the ``with`` block ends without
    error. Tiled (``geotiff_tile_px`` square GeoTIFF tiles), DEFLATE-compressed (by default) with a predictor (a COG's float32 data without one), band descriptions set, optional
    overviews, and, with ``cog=True``, rewritten as a Cloud-Optimized GeoTIFF.
    """

    def __init__(self, path: str | os.PathLike, grid: RasterGrid, *, count: int, dtype: str,
                 nodata: float | int | None = None, band_names: Sequence[str] | None = None,
                 geotiff_tile_px: int = 256, overviews: bool = False, cog: bool = False,
                 tags: dict | None = None, band_tags: Sequence[dict] | None = None,
                 scales: Sequence[float] | None = None, offsets: Sequence[float] | None = None,
                 overview_resampling: Resampling = Resampling.average,
                 compress: str = "deflate", level: int | None = None, data_px: int | None = None,
                 skip_empty: bool = False) -> None:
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
        self.geotiff_tile_px = geotiff_tile_px
        self.overviews = overviews or cog
        self.cog = cog
        self.tags = tags or {}
        self.band_tags = band_tags
        self.scales = scales
        self.offsets = offsets
        self.overview_resampling = overview_resampling
        self.compress = compress.lower()
        self.level = level
        self.data_px = data_px
        self.skip_empty = skip_empty
        self.written_px = 0
        self._atomic = None
        self._ds = None
        self._block_ovr = None

    def profile(self) -> dict:
        kind = np.dtype(self.dtype).kind
        predictor = 3 if kind == "f" else 2
        tiled = self.grid.height >= 16 and self.grid.width >= 16
        # SPARSE_OK: a block never written takes no space and reads as nodata (GDAL would otherwise fill
        # every unwritten block at close: gigabytes of nodata for a sparse country mosaic)
        prof = dict(driver="GTiff", height=self.grid.height, width=self.grid.width, count=self.count,
                    dtype=self.dtype, crs=self.grid.crs.to_wkt(), transform=self.grid.transform,
                    compress=self.compress, predictor=predictor, BIGTIFF="IF_SAFER", SPARSE_OK="TRUE")
        if self.cog:
            # the intermediate is rewritten by the COG driver, which compresses once for real: keep it
            # uncompressed (measured: half the CPU of a zstd-1 intermediate, write + COG copy), or, when
            # that would take much disk, zstd level 1 without a predictor (the cheapest compressed form);
            # a sparse file takes the disk of the blocks written (``data_px``), not of its declared size
            px = self.grid.height * self.grid.width if self.data_px is None else min(
                self.data_px, self.grid.height * self.grid.width)
            raw = px * self.count * np.dtype(self.dtype).itemsize
            del prof["predictor"]
            if raw <= INTERMEDIATE_RAW_MAX_BYTES:
                del prof["compress"]
            else:
                prof.update(compress="zstd", zstd_level=1)
        elif self.level is not None and self.compress in ("deflate", "zstd"):
            prof["zlevel" if self.compress == "deflate" else "zstd_level"] = self.level
        if tiled:
            bs = max(16, min(self.geotiff_tile_px, 512) // 16 * 16)
            prof.update(tiled=True, blockxsize=bs, blockysize=bs)
        if self.nodata is not None:
            prof["nodata"] = self.nodata
        return prof

    def __enter__(self) -> "GeoTiffWriter":
        from geonav.io.outputs import GdalErrors, quiet_libtiff

        quiet_libtiff()
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._tmp = tmp
        # GDAL errors go to rasterio's logger (not GDAL's default printer) for the writer's whole life, and
        # we collect the write errors GDAL only logs (e.g. in the block-cache flush at close)
        self._env = rasterio.Env()
        self._env.__enter__()
        self._errs = GdalErrors().__enter__()
        try:
            self._open(tmp)
        except BaseException as exc:  # the temporary must not outlive a failed start
            self._close_quietly()
            self._errs.__exit__()
            self._env.__exit__(None, None, None)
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
        if factors and self.overview_resampling in (Resampling.average, Resampling.nearest):
            # overviews from the blocks as they arrive: finishing never re-reads the file
            from geonav.io.overviews import BlockOverviews
            self._block_ovr = BlockOverviews(tmp, self.grid, factors, count=self.count, dtype=self.dtype,
                                             nodata=self.nodata, resampling=self.overview_resampling.name).open()
            if self.overview_resampling != Resampling.average:  # recorded as GDAL's own overview pass records it
                self._ds.update_tags(OVERVIEW_RESAMPLING=self.overview_resampling.name)

    def write(self, data: np.ndarray, window: Window | None = None) -> None:
        """Write ``(C, h, w)`` (or ``(h, w)`` for one band) at ``window`` (default: whole grid)."""
        if data.ndim == 2:
            data = data[None]
        if data.shape[0] != self.count:
            raise InputError(f"writing {data.shape[0]} bands into a {self.count}-band file")
        window = window or self.grid.full_window()
        data = data.astype(self.dtype, copy=False)
        empty = self.skip_empty and _all_nodata(data, self.nodata)
        if not empty:  # a block of nodata is left unwritten at full resolution: it reads as nodata (SPARSE_OK)
            self.written_px += window.height * window.width
            self._ds.write(data, window=window.to_rasterio())
        # its overview pixels are still made (a few of them), so that the file's bytes do not depend on how
        # the grid was cut into blocks (blocks outside the data never reach this writer at all)
        if self._block_ovr is not None:
            if self._block_ovr.accepts(window):
                self._block_ovr.add(data, window)
            else:  # a window off the coarsest level's grid: GDAL builds the overviews at the end instead
                self._block_ovr.remove()
                self._block_ovr = None

    def __exit__(self, exc_type, exc, tb) -> bool:
        from geonav.io.outputs import is_write_failure, write_failure

        try:
            finishing = False
            try:
                if exc_type is None:
                    finishing = True
                    self._finish()  # overviews, close, COG copy, then reopen the temporary to check it reads back
                else:
                    self._close_quietly()
            except BaseException as fin_exc:  # a failure while finishing must still remove the temporary
                exc_type, exc, tb = type(fin_exc), fin_exc, fin_exc.__traceback__
            finally:
                self._errs.__exit__()
                self._env.__exit__(None, None, None)
            # GDAL failing to write or finish our own file is a failed write, whatever its message says
            if exc is not None and isinstance(exc, Exception) and not isinstance(exc, OutputError) and (
                    self._errs.failed or is_write_failure(exc) or type(exc).__module__.startswith("rasterio")
                    or (finishing and not isinstance(exc, (InputError, MemoryError)))):
                exc = write_failure(self.path, exc, messages=self._errs.messages, tmp=self._tmp)
                exc_type, tb = type(exc), None
            if exc is None:
                return bool(self._atomic.__exit__(None, None, None))
            if not self._atomic.__exit__(exc_type, exc, tb):
                raise exc
            return True
        finally:
            if self._block_ovr is not None:
                self._block_ovr.remove()  # the per-level temporaries, on every exit path

    def _close_quietly(self) -> None:
        if self._ds is not None:
            try:
                self._ds.close()
            except Exception:  # noqa: BLE001 - already failing; the temporary is removed next
                pass

    def _finish(self) -> None:
        try:
            if self.overviews and self._block_ovr is None:
                factors = _overview_factors(self.grid.height, self.grid.width)
                if factors:
                    self._ds.build_overviews(factors, self.overview_resampling)
                    self._ds.update_tags(ns="rio_overview", resampling=self.overview_resampling.name)
                    # the COG driver copies only the default metadata domain: record it there too
                    self._ds.update_tags(OVERVIEW_RESAMPLING=self.overview_resampling.name)
        finally:
            self._ds.close()
        if self.cog:
            cog_tmp = self._tmp + ".cog.tif"
            src = self._tmp
            try:
                if self._block_ovr is not None:
                    src = self._block_ovr.attach(self._tmp + ".vrt")
                level = {} if self.level is None else {"level": self.level}
                # NUM_THREADS: the COG driver compresses tiles on all cores (nothing else runs by now).
                # A small block cache for the copy: it streams each tile once, and with the classify
                # cache (64 MB) its peak memory grew with the raster (measured: +124 MB -> +76 MB, same time)
                bs = max(16, min(self.geotiff_tile_px, 512) // 16 * 16)
                with rasterio.Env(GDAL_CACHEMAX=COG_COPY_CACHE_BYTES):
                    if self.written_px < SPARSE_COPY_SHARE * self.grid.height * self.grid.width:
                        # mostly unwritten: GDAL's COG driver reads and checks every empty block (1.4 ms
                        # each, measured: minutes for a country mosaic); the GTiff driver's copy skips
                        # them from the block layout and, with COPY_SRC_OVERVIEWS, writes the same
                        # cloud-optimized layout (IFDs first, overviews before the full resolution)
                        opts = dict(tiled=True, blockxsize=bs, blockysize=bs, COPY_SRC_OVERVIEWS="YES")
                        if self.dtype != "float32":
                            opts["predictor"] = 2
                        if self.level is not None:
                            opts["zlevel" if self.compress == "deflate" else "zstd_level"] = self.level
                        if self.count > 1:
                            opts["interleave"] = "pixel"
                        rasterio.shutil.copy(src, cog_tmp, driver="GTiff", compress=self.compress.upper(),
                                             BIGTIFF="IF_SAFER", SPARSE_OK="TRUE", num_threads="ALL_CPUS", **opts)
                    else:
                        rasterio.shutil.copy(src, cog_tmp, driver="COG", compress=self.compress.upper(),
                                             predictor=("NO" if self.dtype == "float32" else "YES"), **level,
                                             blocksize=bs, overviews="FORCE_USE_EXISTING", BIGTIFF="IF_SAFER",
                                             num_threads="ALL_CPUS", SPARSE_OK="TRUE")
                # remove the intermediate first: ext4 flushes a file renamed over an existing one
                # to disk before the rename returns (auto_da_alloc; measured 29 ms per 50 MB here)
                os.remove(self._tmp)
                os.replace(cog_tmp, self._tmp)
            finally:
                for leftover in (cog_tmp, self._tmp + ".vrt"):
                    if os.path.exists(leftover):
                        os.remove(leftover)
        from geonav.io.outputs import BrokenOutput, verify_raster
        if self._errs.failed:
            raise BrokenOutput("; ".join(self._errs.messages[:2]))
        verify_raster(self._tmp, height=self.grid.height, width=self.grid.width, count=self.count)


def _all_nodata(data: np.ndarray, nodata) -> bool:
    """Whether every value of ``data`` is ``nodata`` (NaN included); the first value decides most blocks."""
    if nodata is None or data.size == 0:
        return False
    flat = data.reshape(-1)
    if isinstance(nodata, float) and np.isnan(nodata):
        if data.dtype.kind != "f" or not np.isnan(flat[0]):
            return False
        return bool(np.isnan(flat).all())
    if flat[0] != nodata:
        return False
    return bool((flat == data.dtype.type(nodata)).all())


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
