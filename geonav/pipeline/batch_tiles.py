"""What a batch worker does with one tile (no Dask here): classify its window of the group mosaic, or
recompute its cost from its probabilities.

A :class:`TileJob` carries paths and plain values only (no open dataset, no model), so it travels to any
worker. Each worker process loads the model once: :func:`engine_for` keeps the engine keyed by the model
file's SHA-256, mode, compute tile and device, and checks that the file it loads is the one the client
fingerprinted.

Byte-identity with classifying the merged image: the tile's output pixels are computed in blocks whose
compute tiles lie on the *group's* output tile grid (aligned at the mosaic's output pixel 0, as
``classify`` aligns them on its image), from the mosaic's pixels (halo from the neighbours), with the
same engine, so every output pixel is the same computation on the same input. A job names the few
tiles under its halo (``sources``): the worker reads them through a VRT of just those, on the group's
grid, which gives the pixels the VRT of the whole group gives there.

Failures come back as a one-line ``error`` and an ``error_kind``: ``memory`` (the worker ran out of
memory: the tile is recorded as failed with that reason), ``output`` (an output could not be written:
a full disk stops the batch), ``input`` (anything else about the tile).
"""
from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
import traceback
from dataclasses import dataclass

from geonav.config import CostProfile
from geonav.core.cost import dequantize_probability, quantize_probability
from geonav.errors import GeonavError, ModelFileError
from geonav.grid import RasterGrid, Window

log = logging.getLogger(__name__)

__all__ = ["TileJob", "classify_tile", "cost_tile", "engine_for", "warm_up", "use_engine", "client_engine"]

_ENGINES: dict[tuple, object] = {}  # (model, mode, tile, device, precision) -> engine
_VIEWS: dict[tuple, object] = {}    # (that key, normalisation) -> engine (sharing the network)
_LOCK = threading.Lock()


@dataclass(frozen=True)
class TileJob:
    """One tile's work, as sent to a worker (picklable; paths, not datasets).

    ``out_window`` is on ``out_grid`` (the group's output grid); ``probs_path``/``cost_path`` are the
    final output names under ``OUTDIR/tiles``.
    """

    name: str
    mosaic_path: str
    bands: tuple[int, ...]
    out_grid: RasterGrid
    out_window: Window
    model_path: str
    model_sha256: str
    mode: str
    tile_px: int | None
    block_px: int
    dtype: str
    device: str
    torch_threads: int | None
    probs_path: str
    cost_path: str
    profile: CostProfile
    compress: str = "zstd"
    level: int | None = 1
    precision: str = "fp32"
    #: per-band normalisation in the input's units, decided once for the whole group by the client
    #: (:func:`geonav.pipeline.classify.prepare_input` on the group's VRT); None: the model's own
    mean: tuple[float, ...] | None = None
    std: tuple[float, ...] | None = None
    #: read the mosaic resampled to this GSD (ground m; a warped VRT of it), or as it is (None)
    gsd_m: float | None = None
    #: the tiles under this tile's halo, ``(file, window on mosaic_grid)`` in mosaic order: read through
    #: a VRT of just those (None: read ``mosaic_path``, the whole group's VRT)
    sources: tuple[tuple[str, Window], ...] | None = None
    mosaic_grid: RasterGrid | None = None
    count: int = 0
    src_dtype: str = "uint8"
    nodata: float | None = None
    color_interp: tuple[str, ...] = ()


def engine_for(job: TileJob):
    """The worker's engine for a job's model, mode and normalisation, built once per process.

    Engines of one model that differ only in their normalisation (one per group of tiles) share the
    network: a shallow copy of the model's engine with its own ``mean``/``std``
    (:meth:`~geonav.pipeline.classify.BlockEngine.normalise_as`).
    """
    key = (job.model_sha256, job.mode, job.tile_px, job.device, job.precision)
    norm = None if job.mean is None else (tuple(job.mean), tuple(job.std))
    with _LOCK:
        engine = _VIEWS.get((key, norm))
        if engine is not None:
            return engine
        base = _model_engine(job, key)
        if norm is None:
            engine = base
        else:
            import copy
            import numpy as np
            engine = copy.copy(base)
            engine.normalise_as(np.asarray(norm[0], dtype=np.float64), np.asarray(norm[1], dtype=np.float64))
        if len(_VIEWS) >= 16:
            _VIEWS.clear()
        _VIEWS[(key, norm)] = engine
        return engine


def client_engine(bundle, job: TileJob):
    """An engine for ``job`` on a model already loaded (the client's), with the model's normalisation."""
    from geonav.pipeline.classify import BlockEngine
    key = (job.model_sha256, job.mode, job.tile_px, job.device, job.precision)
    with _LOCK:
        engine = _ENGINES.get(key)
    if engine is None:
        engine = BlockEngine(bundle, mode=job.mode, device=job.device, tile_px=job.tile_px, precision=job.precision)
    return engine


def use_engine(job: TileJob, engine) -> None:
    """Let jobs like ``job`` run on an engine built already (the client's own, for tiles run in-process)."""
    key = (job.model_sha256, job.mode, job.tile_px, job.device, job.precision)
    with _LOCK:
        _ENGINES[key] = engine


def warm_up(job: TileJob) -> dict:
    """Build a worker's engine for ``job`` (imports, model load) and run one compute tile of zeros
    through it (the kernels' first-call set-up), before its first tile arrives."""
    t0 = time.perf_counter()
    import numpy as np

    from geonav.pipeline.classify import BlockTask
    engine = engine_for(job)
    g = engine.geometry
    win = Window(0, 0, g.tile_px, g.tile_px)
    inw = g.input_window(win)
    pixels = np.zeros((len(job.bands), inw.height, inw.width), dtype=np.float32)
    engine.compute(BlockTask(0, win, win, inw, g), pixels, np.ones(pixels.shape[1:], dtype=bool))
    return {"pid": os.getpid(), "host": socket.gethostname(), "seconds": round(time.perf_counter() - t0, 3)}


def _model_engine(job: TileJob, key: tuple):
    """The engine of a job's model with the model's own normalisation (call with ``_LOCK`` held)."""
    engine = _ENGINES.get(key)
    if engine is not None:
        return engine
    from geonav.io.manifest import file_sha256
    from geonav.ml.bundle import load_model
    from geonav.pipeline.classify import BlockEngine
    if job.torch_threads:
        from geonav.ml.device import set_cpu_threads
        set_cpu_threads(job.torch_threads)
    if file_sha256(job.model_path) != job.model_sha256:
        raise ModelFileError(f"{job.model_path} changed while the batch ran (its SHA-256 differs from the one "
                             f"the batch started with); rerun the batch")
    engine = BlockEngine(load_model(job.model_path), mode=job.mode, device=job.device, tile_px=job.tile_px,
                         precision=job.precision)
    if len(_ENGINES) >= 2:
        _ENGINES.clear()
        _VIEWS.clear()
    _ENGINES[key] = engine
    return engine


def _blocks(ow: Window, block_px: int, tile_px: int):
    """Blocks of a tile's output window on the mosaic's global block grid: ``(window, padded)``, where
    ``padded`` is ``window`` widened to whole compute tiles of the global tile grid."""
    bs = -(-block_px // tile_px) * tile_px
    for r in range(ow.row_off // bs * bs, ow.row_off + ow.height, bs):
        for c in range(ow.col_off // bs * bs, ow.col_off + ow.width, bs):
            win = Window(r, c, bs, bs).intersection(ow)
            if win.height == 0 or win.width == 0:
                continue
            r0, c0 = win.row_off // tile_px * tile_px, win.col_off // tile_px * tile_px
            r1 = -(-(win.row_off + win.height) // tile_px) * tile_px
            c1 = -(-(win.col_off + win.width) // tile_px) * tile_px
            yield win, Window(r0, c0, r1 - r0, c1 - c0)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return text if isinstance(exc, GeonavError) else f"{type(exc).__name__}: {text}"


_OOM = ("out of memory", "cannot allocate memory", "std::bad_alloc", "defaultcpuallocator", "not enough memory",
        "failed to allocate", "unable to allocate")


def _where() -> str:
    try:
        from distributed import get_worker
        return f"worker {get_worker().address} (pid {os.getpid()} on {socket.gethostname()})"
    except (ImportError, ValueError):
        return f"this process (pid {os.getpid()})"


def _failure(exc: BaseException, t0: float) -> dict:
    """A failed tile's part of its record: one line, and what kind of failure it was."""
    from geonav.io.outputs import is_write_failure
    text = _one_line(exc)
    if isinstance(exc, MemoryError) or any(k in text.lower() for k in _OOM):
        kind = "memory"
        detail = text if text and text != "MemoryError: " else "MemoryError"
        text = (f"out of memory on {_where()} ({detail}); give the workers more memory (or a smaller `block_px`), "
                f"then rerun with `retry_failed`")
    elif is_write_failure(exc):
        kind = "output"
    else:
        kind = "input"
    return {"status": "failed", "error": text, "error_kind": kind, "seconds": round(time.perf_counter() - t0, 3),
            "worker_pid": os.getpid(), "host": socket.gethostname()}


def _peak_rss_mb() -> float:
    try:
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):
        return float("nan")


def _output(path: str) -> dict:
    from geonav.io.manifest import output_record
    return output_record(path)


def classify_tile(job: TileJob) -> dict:
    """Classify one tile and write its probability and cost COGs (atomically).

    Returns the worker's part of the tile's manifest record; a failure is returned as
    ``{"status": "failed", "error": one line}`` (so one bad tile never stops the others).
    """
    t0 = time.perf_counter()
    try:
        from geonav.io.gdalenv import bounded_gdal_cache
        with bounded_gdal_cache():
            stats = _classify_tile(job)
        return {"status": "ok", "seconds": round(time.perf_counter() - t0, 3), **stats,
                "outputs": {"probs": _output(job.probs_path), "cost": _output(job.cost_path)},
                "worker_pid": os.getpid(), "host": socket.gethostname(),
                "worker_peak_rss_mb": round(_peak_rss_mb(), 1)}
    except Exception as exc:  # noqa: BLE001 - reported per tile, the batch goes on
        log.debug("tile %s failed:\n%s", job.name, traceback.format_exc())
        return _failure(exc, t0)


def _classify_tile(job: TileJob) -> dict:
    from geonav.io.costfile import CostWriter
    from geonav.io.rasters import open_raster
    from geonav.pipeline.classify import BlockTask, open_probs_writer

    engine = engine_for(job)
    g = engine.geometry
    names = tuple(engine.bundle.class_names)
    weights = job.profile.weights_for(names, source=f"the model ({', '.join(names)})")
    ow = job.out_window
    tile_grid = job.out_grid.window_grid(ow)
    done0, skipped0 = engine.tiles_computed, engine.tiles_skipped
    with _mosaic(job) as mosaic_path, open_raster(mosaic_path, bands=job.bands, gsd_m=job.gsd_m) as src, \
            open_probs_writer(job.probs_path, tile_grid, engine, dtype=job.dtype, compress=job.compress,
                              level=job.level) as pw, \
            CostWriter(job.cost_path, tile_grid, job.profile, names, weights, compress=job.compress,
                       level=job.level, extra_tags={"lrnav_precision": engine.precision.name},
                       method=engine.bundle.method, probs_path=job.probs_path) as cw:
        for i, (win, padded) in enumerate(_blocks(ow, job.block_px, g.tile_px)):
            task = BlockTask(i, win, padded, g.input_window(padded), g, src.path, src.bands)
            pixels, valid = task.read(src.dataset)
            probs = engine.compute(task, pixels, valid)
            del pixels, valid
            stored = quantize_probability(probs) if job.dtype == "uint8" else probs
            at = Window(win.row_off - ow.row_off, win.col_off - ow.col_off, win.height, win.width)
            pw.write(stored, at)
            cw.write(dequantize_probability(stored) if job.dtype == "uint8" else probs, at)
    lo, hi = cw.cost_min, cw.cost_max
    return {"cost_min": lo if math.isfinite(lo) else None, "cost_max": hi if math.isfinite(hi) else None,
            "precision_ran": engine.precision.name,
            "cnn_tiles": engine.tiles_computed - done0, "cnn_tiles_skipped": engine.tiles_skipped - skipped0}


def _mosaic(job: TileJob):
    """A context manager yielding the path the job's pixels are read from: an in-memory VRT of the tiles
    under its halo, or the group's VRT."""
    import contextlib
    if job.sources is None:
        return contextlib.nullcontext(job.mosaic_path)
    from geonav.io.vrt import VrtSource, vrt_in_memory
    return vrt_in_memory(job.mosaic_grid, [VrtSource(p, w) for p, w in job.sources], count=job.count,
                         dtype=job.src_dtype, nodata=job.nodata, mask_from_sources=job.nodata is None,
                         color_interp=job.color_interp or None)


def cost_tile(job: TileJob) -> dict:
    """Recompute one tile's cost COG from its probability COG with ``job.profile`` (no CNN)."""
    t0 = time.perf_counter()
    try:
        from geonav.io.gdalenv import bounded_gdal_cache
        with bounded_gdal_cache():
            lo, hi = _cost_tile(job)
        return {"status": "ok", "seconds": round(time.perf_counter() - t0, 3), "cost_min": lo, "cost_max": hi,
                "outputs": {"probs": _output(job.probs_path), "cost": _output(job.cost_path)},
                "worker_pid": os.getpid(), "host": socket.gethostname(),
                "worker_peak_rss_mb": round(_peak_rss_mb(), 1)}
    except Exception as exc:  # noqa: BLE001
        log.debug("tile %s failed:\n%s", job.name, traceback.format_exc())
        return _failure(exc, t0)


def _cost_tile(job: TileJob) -> tuple[float | None, float | None]:
    from geonav.core.blocks import plan_blocks
    from geonav.io.costfile import CostWriter
    from geonav.io.rasters import open_raster, read_pixels

    with open_raster(job.probs_path) as src:
        ds = src.dataset
        names = tuple(d or "" for d in ds.descriptions)
        weights = job.profile.weights_for(names, source=f"{job.probs_path} (classes {', '.join(names)})")
        uint8 = ds.dtypes[0] == "uint8"
        extra = {k: v for k, v in ds.tags().items() if k == "lrnav_precision"}
        from geonav.pipeline.costmap import probs_method
        method = probs_method(ds.tags(), job.probs_path, risk=job.profile.risk)
        with CostWriter(job.cost_path, src.grid, job.profile, names, weights, compress=job.compress,
                        level=job.level, extra_tags=extra, method=method, probs_path=job.probs_path) as cw:
            for window, _ in plan_blocks(src.grid.height, src.grid.width, block_px=job.block_px):
                stored = read_pixels(ds, window, bands=list(range(1, ds.count + 1)))
                cw.write(dequantize_probability(stored) if uint8 else stored, window)
    lo, hi = cw.cost_min, cw.cost_max
    return (lo if math.isfinite(lo) else None, hi if math.isfinite(hi) else None)
