"""Classify an image block by block: probability (and cost) GeoTIFFs in bounded memory.

Per block: read the input window with a halo of ``P//2`` pixels (boundless), normalise, evaluate the
network densely or at stride 4 on fixed-size compute tiles (:mod:`geonav.ml.dense`), calibrate, mask
every output whose window touches invalid input, derive the cost, write. Reads run one block ahead
and writes one block behind in two I/O threads while torch computes. A processing block is a picklable
:class:`BlockTask` (windows + mode, and the image path and bands when it reads a file) evaluated by a
:class:`BlockEngine` (the model), so a Dask runner or the planner's on-demand classification can reuse
both.

:func:`classify_array` runs the same blocks on an in-memory image (pixels and validity), with the
same boundless edges, so its probabilities are exactly the bytes :func:`classify_image` writes.
"""
from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from geonav.config import CostProfile, MissionProfile
from geonav.core.blocks import ModeGeometry, output_grid, output_shape, plan_blocks, read_array_window
from geonav.core.calibration import raw_to_unit
from geonav.core.cost import Probabilities
from geonav.core.cost import UINT8_NODATA, UINT8_SCALE, dequantize_probability, quantize_probability
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.rasters import alpha_bands, open_raster, read_window
from geonav.ml.bundle import ModelBundle
from geonav.pipeline.cache import DEFAULT_CACHE_LIMIT_BYTES, BlockCache, block_key


def set_cpu_threads(threads: int | None) -> None:
    """Use ``threads`` torch CPU threads for classification (None: all cores); see :mod:`geonav.ml.device`."""
    from geonav.ml.device import set_cpu_threads as _set
    _set(threads)

log = logging.getLogger(__name__)

__all__ = ["BlockTask", "BlockEngine", "is_context", "model_geometry", "ClassifyResult", "Probabilities", "InputPlan", "plan_tasks", "prepare_input", "input_normalisation",
           "classify_image", "classify_array", "open_image_for", "open_probs_writer", "set_cpu_threads",
           "task_cache_key"]

Progress = Callable[[float, float], None]


@dataclass(frozen=True)
class BlockTask:
    """One block of output: what to read and where to write (picklable, no model inside).

    Attributes
    ----------
    index : int
        Position in the row-major block order.
    window : Window
        Output pixels written (clipped to the output grid).
    padded : Window
        ``window`` extended to whole compute tiles (what is computed).
    in_window : Window
        Input pixels read for ``padded``, halo included (boundless: may extend past the image).
    geometry : ModeGeometry
    image_path : str or None
        The image read (None for an in-memory image, :func:`classify_array`).
    bands : tuple of int
        1-based input bands in the model's channel order (empty for an in-memory image).
    """

    index: int
    window: Window
    padded: Window
    in_window: Window
    geometry: ModeGeometry
    image_path: str | None = None
    bands: tuple[int, ...] = ()

    def read(self, dataset) -> tuple[np.ndarray, np.ndarray]:
        """``(pixels (C, h, w), valid (h, w))`` of ``in_window`` from an open dataset."""
        return read_window(dataset, self.in_window, bands=self.bands, boundless=True)


def is_context(bundle: ModelBundle) -> bool:
    """True when the model is the context network (:mod:`geonav.ml.context`), False for the reference CNN."""
    return getattr(bundle.net.arch, "kind", "reference") == "context"


def model_geometry(bundle: ModelBundle, mode: str, tile_px: int | None, precision: str = "fp32") -> ModeGeometry:
    """The :class:`~geonav.core.blocks.ModeGeometry` an engine of ``bundle`` computes with (compute tile by
    default per architecture, mode and precision).

    Raises
    ------
    InputError
        ``mode`` fast with the context network (it labels every pixel at once).
    """
    if is_context(bundle):
        from geonav.ml.context import DEFAULT_CONTEXT_TILE_PX
        if mode != "dense":
            raise InputError(f"`mode` {mode}: the context network labels every pixel at once (its dense pass costs "
                             f"less per km² than the reference network's); use `mode` dense", param="mode")
        arch = bundle.net.arch
        tile = int(tile_px or DEFAULT_CONTEXT_TILE_PX)
        if tile % arch.down_px:
            raise InputError(f"`tile_px` {tile} must be a multiple of {arch.down_px} for this network", param="tile_px")
        return ModeGeometry(mode, bundle.patch_px, tile, mask_px=arch.mask_px)
    from geonav.ml.dense import default_tile_px
    return ModeGeometry(mode, bundle.patch_px, int(tile_px or default_tile_px(mode, precision)))


def plan_tasks(grid: RasterGrid, geometry: ModeGeometry, *, block_px: int, image_path: str | None = None,
               bands: tuple[int, ...] = ()) -> tuple[RasterGrid, list[BlockTask]]:
    """Output grid and row-major block tasks for an input grid (see :mod:`geonav.core.blocks`)."""
    out = output_grid(grid, geometry)
    tasks = [BlockTask(i, w, p, geometry.input_window(p), geometry, image_path, tuple(bands))
             for i, (w, p) in enumerate(plan_blocks(out.height, out.width, block_px=block_px,
                                                    tile_px=geometry.tile_px))]
    return out, tasks


class BlockEngine:
    """A model ready to turn a block's pixels into calibrated probabilities.

    Parameters
    ----------
    bundle : ModelBundle
    mode : {"dense", "fast"}
    device : {"auto", "cpu", "cuda"}
    tile_px : int, optional
        Compute tile side (default per mode and precision: :func:`geonav.ml.dense.default_tile_px`). Output bytes
        depend on it, so it is part of the cache key.
    precision : {"fp32", "bf16", "auto"}
        fp32 (the exact reference), bf16 (conv2 and the 100-unit layer on bf16 matrix units, where the
        hardware has them; fp32 with one warning elsewhere), or auto (bf16 where supported). What runs
        is :attr:`precision` (a :class:`geonav.ml.precision.Precision`); it is part of the cache key.
    threads : int, optional
        CPU only: how many compute tiles run at once (default: torch's CPU thread count, see
        :func:`set_cpu_threads`). Each tile runs on single-threaded kernels
        (:func:`geonav.ml.device.tile_pool`), so the bytes do not depend on this number.
    """

    def __init__(self, bundle: ModelBundle, *, mode: str = "dense", device: str = "auto",
                 tile_px: int | None = None, precision: str = "fp32", threads: int | None = None) -> None:
        from geonav.ml.dense import TileNet, bundle_fingerprint
        from geonav.ml.device import default_tile_workers, resolve_device, tile_pool
        from geonav.ml.precision import resolve_precision
        self.bundle = bundle
        dev = resolve_device(device)
        # CPU: compute tiles run in parallel, each on single-threaded kernels (bytes independent of threads)
        self.pool = tile_pool(threads or default_tile_workers()) if dev.type == "cpu" else None
        self.precision = resolve_precision(precision, dev)
        self.geometry = model_geometry(bundle, mode, tile_px, self.precision.name)
        tile_px = self.geometry.tile_px
        if is_context(bundle):
            from geonav.ml.context import ContextTileNet
            self.net = ContextTileNet(bundle.net, tile_px=tile_px, device=dev, precision=self.precision.name)
        else:
            self.net = TileNet(bundle.net, mode=mode, tile_px=tile_px, device=dev, precision=self.precision.name)
        self._model_fp = self.fingerprint = bundle_fingerprint(bundle)
        self.mean = np.asarray(bundle.mean, dtype=np.float32)
        self.inv_std = (1.0 / np.asarray(bundle.std, dtype=np.float32)).astype(np.float32)
        self.blocks_computed = 0
        self.tiles_computed = 0  # compute tiles run through the network
        self.tiles_skipped = 0   # compute tiles skipped as all nodata

    def normalise_as(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Use this per-channel normalisation (in the input image's units) from now on.

        :func:`prepare_input` gives it: the model's own, folded with a ``rescale``, or an image's own
        statistics for a per-image model. It enters the fingerprint (and so the cache key).
        """
        import hashlib
        mean = np.asarray(mean, dtype=np.float32)
        std = np.asarray(std, dtype=np.float32)
        self.mean, self.inv_std = mean, (1.0 / std).astype(np.float32)
        same = (np.array_equal(mean, np.asarray(self.bundle.mean, dtype=np.float32))
                and np.array_equal(std, np.asarray(self.bundle.std, dtype=np.float32)))
        self.fingerprint = self._model_fp if same else hashlib.sha256(
            self._model_fp.encode() + mean.tobytes() + std.tobytes()).hexdigest()

    def block_key(self, input_fp: str, window: Window) -> str:
        """The block-cache key of one block of this engine: model, input, window, mode, device, tile
        size and precision (everything that changes a block's bytes)."""
        return block_key(model_fp=self.fingerprint, input_fp=input_fp, window=window,
                         mode=f"{self.geometry.mode}@{self.net.device.type}",  # GPU bytes differ from CPU
                         tile_px=self.geometry.tile_px, precision=self.precision.name)

    def compute(self, task: BlockTask, pixels: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Calibrated probabilities of one block.

        Parameters
        ----------
        task : BlockTask
        pixels : ndarray, shape (C, h_in, w_in)
            Raw input pixels of ``task.in_window``.
        valid : ndarray of bool, shape (h_in, w_in)

        Returns
        -------
        ndarray, float32, shape (K, task.window.height, task.window.width)
            Probabilities in [0, 1]; NaN where the output's window touches invalid input. Compute tiles
            without one whole valid window are not run through the network (sparse mosaics cost no CNN
            work where they hold no data); their pixels are NaN as they would be anyway.
        """
        return self.compute_many([(task, pixels, valid)])[0]

    def compute_many(self, blocks: list[tuple[BlockTask, np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """:meth:`compute` for several blocks at once (a list, in order; see :meth:`compute_iter`)."""
        return [probs for _, probs in self.compute_iter(blocks)]

    def compute_iter(self, blocks: list[tuple[BlockTask, np.ndarray, np.ndarray]]):
        """:meth:`compute` for several ``(task, pixels, valid)`` blocks: their compute tiles share the CPU
        threads, so blocks of one or two tiles (the planner's on-demand blocks) still keep every core busy.

        Yields ``(i, probs)`` for each block in order, as soon as its last tile is done (a caller can
        cache it before the next is finished). The bytes of each block are those :meth:`compute` gives it
        alone."""
        g = self.geometry
        T, s, tin = g.tile_px, g.step_px, self.net.tile_input_px
        prepared, jobs = [], []
        for i, (task, pixels, valid) in enumerate(blocks):
            x = pixels
            if x.dtype.kind == "f":  # NaN/inf at nodata: only masked outputs see them, but keep kernels finite
                x = np.where(valid, x, 0).astype(x.dtype, copy=False)
            ph, pw = task.padded.height, task.padded.width
            # sparse mosaics: a compute tile with no whole valid window is all nodata and costs no CNN work
            ok_all = None if valid.all() else g.output_valid(valid)
            raw = (np.empty if ok_all is None else np.zeros)((self.bundle.n_classes, ph, pw), dtype=np.float32)
            n0 = len(jobs)
            for r in range(0, ph, T):
                for c in range(0, pw, T):
                    if ok_all is not None and not ok_all[r:r + T, c:c + T].any():
                        self.tiles_skipped += 1
                        continue
                    sl = (slice(s * r, s * r + tin), slice(s * c, s * c + tin))
                    jobs.append((i, r, c, x[(slice(None),) + sl], None if ok_all is None else valid[sl]))
            prepared.append((task, raw, ok_all, len(jobs) - n0))
        run = lambda job: self.net(job[3], mean=self.mean, inv_std=self.inv_std, valid=job[4])  # noqa: E731
        outs = iter(map(run, jobs) if self.pool is None else self.pool.map(run, jobs))
        k = 0
        for i, (task, raw, ok_all, n_tiles) in enumerate(prepared):
            for _, r, c, _, _ in jobs[k:k + n_tiles]:
                raw[:, r:r + T, c:c + T] = next(outs)
            k += n_tiles
            self.tiles_computed += n_tiles
            yield i, self._finish(task, raw, ok_all)

    def _finish(self, task: BlockTask, raw: np.ndarray, ok_all: np.ndarray | None) -> np.ndarray:
        """Crop a block's raw outputs to its window, calibrate, mask."""
        h, w = task.window.height, task.window.width
        # the block's window may start inside its first compute tile (batch tiles on a mosaic's tile grid)
        dr, dc = task.window.row_off - task.padded.row_off, task.window.col_off - task.padded.col_off
        raw = raw[:, dr:dr + h, dc:dc + w]
        ok = None if ok_all is None else ok_all[dr:dr + h, dc:dc + w]
        cal = self.bundle.calibration
        probs = cal.apply(raw, axis=0) if cal is not None else raw_to_unit(raw).astype(np.float32)
        probs = np.ascontiguousarray(probs, dtype=np.float32)
        if ok is not None:
            probs[:, ~ok] = np.nan
        self.blocks_computed += 1
        return probs


@dataclass
class ClassifyResult:
    """What :func:`classify_image` wrote and how it went."""

    probs_path: str
    grid: RasterGrid
    class_names: tuple[str, ...]
    mode: str
    cost_path: str | None = None
    qml_path: str | None = None
    quicklook_path: str | None = None
    n_blocks: int = 0
    #: blocks whose input holds no data at all (a sparse mosaic's never-written blocks): not read, not
    #: computed, not written (they read as nodata)
    empty_blocks: int = 0
    computed_blocks: int = 0
    cached_blocks: int = 0
    corrupt_blocks: int = 0
    area_km2: float = 0.0
    seconds: float = 0.0
    cost_range: tuple[float, float] | None = None
    timings: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    precision: str = "fp32"
    precision_reason: str = ""
    #: risk λ and hazard limits of the cost raster, and its pixels made impassable by a hazard limit
    risk: float = 0.0
    hazards: dict = field(default_factory=dict)
    hazard_px: int = 0


@dataclass(frozen=True)
class InputPlan:
    """How an image is fed to a model (from :func:`prepare_input`).

    Attributes
    ----------
    gsd_m : float or None
        GSD the image is resampled to (the model's), or None when read as it is.
    mean, std : ndarray, shape (C,)
        Normalisation in the image's own units: the model's, folded with ``rescale``, or the image's
        own band statistics (per-image models).
    value_range : ndarray, shape (C, 2)
        The image's [lo, hi] percentiles (before any rescale).
    notes : tuple of str
        Warnings for the user (band names that differ from the model's, ...), also logged.
    """

    gsd_m: float | None
    mean: np.ndarray
    std: np.ndarray
    value_range: np.ndarray
    notes: tuple[str, ...] = ()


def prepare_input(bundle: ModelBundle, image_path: str | os.PathLike, *, crs: str | None = None,
                  rescale: str | float | None = None, resample: bool = True, name: str | None = None) -> InputPlan:
    """Check an image against a model and decide how to feed it: GSD, value range, normalisation.

    * GSD: a model that records its GSD gets images at that GSD: an image whose ground GSD differs by
      more than 2 % is resampled through GDAL (:func:`geonav.io.rasters.open_raster` ``gsd_m``; output
      on a grid aligned with the image) or, with ``resample=False``, refused.
    * Value range: the image's band percentiles must fit the model's training range
      (:func:`geonav.core.radiometry.check_value_range`) unless ``rescale`` maps them linearly
      (``"auto"``, a factor or ``"LO,HI"``; see :func:`geonav.core.radiometry.parse_rescale`).
      Per-image models use the image's own band statistics instead.
    * Band names: a warning (in ``notes``) when the image's band descriptions / colour
      interpretations differ from those the model was trained on (BGR vs RGB, NIR first, ...).

    The value range and per-image statistics come from the whole image, decimated to at most 1024 px
    on its longer side, or from whole storage blocks spread over a large image without overviews
    (:func:`geonav.io.rasters.sample_pixels`): every pixel of a smaller image.
    ``name`` is what messages call the image (default: its path; ``batch`` names a group of tiles).

    Raises
    ------
    InputError, ValueRangeError, ModelFileError, MissingCRS, RasterReadError
    """
    from geonav.core.gsd import ground_gsd_m, same_gsd
    from geonav.core.radiometry import band_stats, value_range
    from geonav.io.rasters import sample_pixels

    path = os.fspath(image_path)
    label = name or path
    with open_raster(path, crs=crs) as src:
        native = ground_gsd_m(src.grid)
    gsd = None
    if bundle.gsd_m is not None and not same_gsd(native, bundle.gsd_m):
        if not resample:
            raise InputError(f"{label} has a GSD of {native:.3g} m but the model was trained at {bundle.gsd_m:.3g} m and "
                             f"resampling is switched off (`resample`); allow it, or resample the image first, e.g. "
                             f"gdalwarp -r average -tr {bundle.gsd_m:g} {bundle.gsd_m:g} {os.path.basename(path)} "
                             f"resampled.tif (-tr is in CRS units)")
        gsd = float(bundle.gsd_m)
    notes: list[str] = []
    with open_image_for(bundle, path, crs=crs, gsd_m=gsd) as src:
        names = src.band_names
        grid_centre = _centre_lonlat(src.grid)
        sample, ok = sample_pixels(src)  # one read for both (the same sample sample_value_range takes)
        img_range = value_range(sample, ok)
        stats = band_stats(sample, ok) if bundle.normalisation == "per-image" else None
    if bundle.band_names is not None and tuple(names) != tuple(bundle.band_names):
        notes.append(f"{label}: bands {list(bundle.bands)} are {', '.join(names)} but the model was trained on "
                     f"{', '.join(bundle.band_names)}; check the band order (`bands`) if these are not the same")
    if gsd is not None:
        notes.append(f"{label}: resampled from {native:.3g} m to the model's {gsd:.3g} m GSD")
    far = _far_from_training(bundle, grid_centre, stats[0] if stats is not None else band_stats(sample, ok)[0], label)
    if far:
        notes.append(far)
    for n in notes:
        log.warning(n)
    mean, std = input_normalisation(bundle, img_range, stats, rescale=rescale, name=label)
    return InputPlan(gsd, mean, std, img_range, tuple(notes))


def _centre_lonlat(grid: RasterGrid) -> tuple[float, float]:
    from pyproj import Transformer
    x, y = grid.xy(grid.height // 2, grid.width // 2)
    lon, lat = Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True).transform(float(x), float(y))
    return float(lon), float(lat)


def _far_from_training(bundle: ModelBundle, centre: tuple[float, float], mean: np.ndarray, label: str) -> str | None:
    """The note of :func:`geonav.core.areas.far_note` when the model records its training areas."""
    areas = (bundle.meta or {}).get("areas")
    if not areas:
        return None
    from geonav.core.areas import area_distances, far_note
    return far_note(area_distances(areas, centre, mean), image=label, model="the model")


def input_normalisation(bundle: ModelBundle, image_range: np.ndarray,
                        image_stats: tuple[np.ndarray, np.ndarray] | None, *, rescale: str | float | None = None,
                        name: str = "the image") -> tuple[np.ndarray, np.ndarray]:
    """The ``(mean, std)`` (float64, shape (C,), in the image's units) an image is normalised by.

    A per-image model: the image's own ``image_stats`` (``rescale`` is ignored). Otherwise the model's
    normalisation, after checking ``image_range`` against the model's training range
    (:func:`geonav.core.radiometry.check_value_range`), folded with ``rescale`` when one is given.
    Shared by :func:`prepare_input` (files, batch groups) and :func:`classify_array` (arrays).

    Raises
    ------
    ValueRangeError, InputError
    """
    from geonav.core.radiometry import check_value_range, fold_rescale, parse_rescale

    if bundle.normalisation == "per-image":
        if image_stats is None:
            raise InputError(f"{name}: the model standardises every image by its own band statistics, "
                             f"but none were given")
        if rescale not in (None, "none", ""):
            log.info("rescale is ignored: the model standardises every image by its own statistics")
        return np.asarray(image_stats[0], dtype=np.float64), np.asarray(image_stats[1], dtype=np.float64)
    model_range = bundle.training_range
    lin = parse_rescale(rescale, image_range, model_range, bundle.dtype)
    mean, std = np.asarray(bundle.mean, dtype=np.float64), np.asarray(bundle.std, dtype=np.float64)
    if lin is None:
        check_value_range(image_range, model_range, path=name, model_dtype=bundle.dtype)
    else:
        scale, offset = lin
        check_value_range(image_range * scale[:, None] + offset[:, None], model_range, path=f"{name} (rescaled)",
                          model_dtype=bundle.dtype)
        mean, std = fold_rescale(mean, std, scale, offset)
    return mean, std


def open_image_for(bundle: ModelBundle, image_path: str | os.PathLike, *, crs: str | None = None,
                   gsd_m: float | None = None):
    """Open an image and check it fits the model (bands present, CRS, size >= P).

    Returns the :func:`geonav.io.rasters.open_raster` context manager reading the model's bands
    (resampled to ``gsd_m`` when given; see :func:`prepare_input`).

    Raises
    ------
    InputError, MissingCRS, RasterReadError
    """
    path = os.fspath(image_path)
    with open_raster(path, crs=crs, gsd_m=gsd_m) as src:
        count, grid = src.dataset.count, src.grid
        alpha_of_image = alpha_bands(src.dataset)
        dtypes = {src.dataset.dtypes[b - 1] for b in bundle.bands if b <= count}
    from geonav.ml.bundle import check_bands
    check_bands(bundle, count, path)
    odd = dtypes - {"uint8", "uint16", "int16", "float32", "int32", "uint32", "float64"}
    if odd:
        raise InputError(f"{path} is {', '.join(sorted(odd))}; convert it to one of uint8, uint16, int16 or "
                         f"float32, e.g. gdal_translate -ot Float32 {path} image32.tif")
    alpha = [b for b in bundle.bands if b in alpha_of_image]
    if alpha:
        raise InputError(f"{path}: model band(s) {alpha} are the image's alpha band; use an image whose bands "
                         f"match the model's {list(bundle.bands)}")
    need = bundle.net.arch.mask_px if is_context(bundle) else bundle.patch_px
    if grid.height < need or grid.width < need:
        raise InputError(f"{path} is {grid.width}x{grid.height} px, smaller than the model's "
                         f"{need}x{need} window; use a larger image")
    return open_raster(path, bands=bundle.bands, crs=crs, gsd_m=gsd_m)


def open_probs_writer(path: str | os.PathLike, grid: RasterGrid, engine: BlockEngine, *, dtype: str = "float32",
                      compress: str = "zstd", level: int | None = 1, data_px: int | None = None):
    """The :class:`~geonav.io.geotiff.GeoTiffWriter` of a probability COG as ``classify`` writes it
    (band descriptions = class names, ``lrnav_*`` tags; float32 NaN nodata or uint8 scaled 1/254).

    Blocks of nodata are left unwritten (they read as nodata); ``data_px``: the pixels that will be
    written at most (a sparse mosaic's temporaries are sized by its data, not its declared size)."""
    from geonav.io.geotiff import GeoTiffWriter
    bundle = engine.bundle
    names = tuple(bundle.class_names)
    tags = {"lrnav_model": engine.fingerprint[:16], "lrnav_mode": engine.geometry.mode, "lrnav_method": bundle.method,
            "lrnav_classes": ",".join(names), "lrnav_patch_px": bundle.patch_px,
            "lrnav_precision": engine.precision.name}
    if dtype == "uint8":
        return GeoTiffWriter(path, grid, count=len(names), dtype="uint8", nodata=UINT8_NODATA,
                             band_names=names, geotiff_tile_px=512, cog=True, tags=tags, compress=compress,
                             level=level, scales=[UINT8_SCALE] * len(names), offsets=[0.0] * len(names),
                             data_px=data_px, skip_empty=True)
    return GeoTiffWriter(path, grid, count=len(names), dtype="float32", nodata=float("nan"),
                         band_names=names, geotiff_tile_px=512, cog=True, tags=tags, compress=compress, level=level,
                         data_px=data_px, skip_empty=True)


def classify_image(bundle: ModelBundle, image_path: str | os.PathLike, probs_path: str | os.PathLike, *,
                   mode: str = "dense", block_px: int = 512, dtype: str = "float32",
                   cost_path: str | os.PathLike | None = None,
                   cost_profile: CostProfile | MissionProfile | str | os.PathLike | None = None,
                   cache_dir: str | os.PathLike | None = None,
                   cache_limit_bytes: int = DEFAULT_CACHE_LIMIT_BYTES, device: str = "auto",
                   crs: str | None = None, tile_px: int | None = None, quicklook: bool = True,
                   compress: str = "zstd", level: int | None = 1, precision: str = "fp32",
                   progress: Progress | None = None, engine: BlockEngine | None = None,
                   rescale: str | float | None = None, resample: bool = True,
                   risk: float | None = None) -> ClassifyResult:
    """Write the probability GeoTIFF (and optionally the cost GeoTIFF) of an image.

    Parameters
    ----------
    bundle : ModelBundle
        The model (see :func:`geonav.ml.bundle.load_model`).
    image_path : path-like
        Input raster; must have the model's bands and a CRS.
    probs_path : path-like
        Output probability GeoTIFF: one band per class (descriptions = class names), ``float32``
        probabilities with NaN nodata, or ``uint8`` 0..254 (scale 1/254, nodata 255).
    mode : {"dense", "fast"}
        Every pixel, or stride 4 on a 4x coarser grid (each output pixel centred on its window).
    block_px : int
        Block side in output pixels (rounded up to whole compute tiles); memory scales with it.
    dtype : {"float32", "uint8"}
    cost_path : path-like, optional
        Also write float32 cost per metre (NaN nodata), a ``.qml`` style beside it and a quicklook PNG.
    cost_profile : CostProfile, MissionProfile or path-like, optional
        Weights per class name, ``c_unknown``, ``c_min``, used with ``cost_path`` (a TOML path is read
        with :func:`geonav.load_profile`; None: the documented default profile, the thesis's urban
        weights, refused unless they name exactly the model's classes).
    cache_dir : path-like, optional
        Block cache folder: finished blocks are reused by later (or resumed) runs.
    device : {"auto", "cpu", "cuda"}
    precision : {"fp32", "bf16", "auto"}
        Numeric precision of the CNN (see :class:`BlockEngine`); what ran is ``result.precision`` and
        the outputs' ``lrnav_precision`` tag. fp32 is the exact reference.
    compress, level : str, int, optional
        GeoTIFF compression of the outputs (``zstd``, ``deflate`` or ``lzw``) and its level (GDAL's default
        when None); a predictor for uint8, none for float32 (measured: the float predictor cost 0.2 s
        of CPU per 100 MB for 8 % of the size). ZSTD level 1 compresses as well as DEFLATE here at about
        twice the speed; use ``deflate`` for readers with GDAL < 2.3.
    progress : callable(done, total), optional
        Called after each block with the output area done and total in km².
    engine : BlockEngine, optional
        Reuse an engine already built for ``bundle`` and ``mode``.
    rescale : None, "auto", float or "LO,HI"
        Map the image's values linearly into the model's training range (see :func:`prepare_input`);
        needed when they are inconsistent (a 0..255 model given 0..4095).
    resample : bool
        Resample an image whose GSD differs from the model's to the model's GSD (default), or refuse it.
        The output is then on the resampled grid: same CRS and top-left corner as the image, pixels of
        the model's GSD.
    risk : float, optional
        Risk λ >= 0 of the cost instead of the profile's ``risk`` (see :mod:`geonav.core.cost`); the cost
        raster records it, its hazard limits and the probability GeoTIFF (``lrnav_probs``).

    Returns
    -------
    ClassifyResult

    Raises
    ------
    InputError, MissingCRS, RasterReadError, ConfigError, CacheError
        Bands, CRS or size do not fit the model; bad options; unusable cache folder.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from geonav import ModelBundle, Window, classify_image, open_raster
    >>> from geonav.config import CostProfile
    >>> from geonav.io.geotiff import write_geotiff
    >>> from geonav.io.samples import sample_path
    >>> from geonav.ml.model import Architecture, ReferenceCNN
    >>> tmp = tempfile.mkdtemp()
    >>> with open_raster(sample_path("massachusetts-buildings", "22978945_15.tif")) as src:
    ...     pixels, _ = src.read(Window(0, 0, 96, 96))
    ...     write_geotiff(os.path.join(tmp, "crop.tif"), pixels, src.grid.window_grid(Window(0, 0, 96, 96)))
    >>> model = ModelBundle(net=ReferenceCNN(Architecture(n_classes=2)), class_names=("building", "other"), method="B",
    ...                     bands=(1, 2, 3), mean=np.full(3, 128.0), std=np.full(3, 64.0))
    >>> res = classify_image(model, os.path.join(tmp, "crop.tif"), os.path.join(tmp, "probs.tif"), device="cpu",
    ...                      cost_path=os.path.join(tmp, "cost.tif"),
    ...                      cost_profile=CostProfile({"building": 30.0, "other": -25.0}), quicklook=False)
    >>> res.grid.shape, res.class_names, os.path.basename(res.qml_path)
    ((96, 96), ('building', 'other'), 'cost.qml')
    """
    from geonav.io.gdalenv import bounded_gdal_cache

    with bounded_gdal_cache():
        return _classify(bundle, image_path, probs_path, mode=mode, block_px=block_px, dtype=dtype,
                         cost_path=cost_path, cost_profile=cost_profile, cache_dir=cache_dir,
                         cache_limit_bytes=cache_limit_bytes, device=device, crs=crs, tile_px=tile_px,
                         quicklook=quicklook, compress=compress, level=level, precision=precision,
                         progress=progress, engine=engine, rescale=rescale, resample=resample, risk=risk)


def classify_array(model: ModelBundle, pixels: np.ndarray, valid: np.ndarray | None = None, mode: str = "dense", *,
                   block_px: int = 512, device: str = "auto", tile_px: int | None = None,
                   precision: str = "fp32", progress: Progress | None = None,
                   engine: BlockEngine | None = None, rescale: str | float | None = None,
                   gsd_m: float | None = None) -> Probabilities:
    """Calibrated class probabilities of an in-memory image: no file, no option names.

    The image is classified in the same processing blocks, compute tiles and boundless edges as
    :func:`classify_image`, so the result is exactly the float32 bytes ``classify_image`` writes for
    the same pixels and validity (for any ``block_px``).

    The pixels are checked and normalised as :func:`classify_image` checks and normalises an image
    (:func:`input_normalisation`): their value range (0.5-99.5 percentiles of the valid pixels) must fit
    the model's training range unless ``rescale`` maps it; a per-image model standardises them by the
    mean and std of *all* their valid pixels. ``classify_image`` takes both from the image decimated to
    at most 1024 px on its longer side, so the two agree exactly for images up to that size (a larger
    image's statistics differ slightly). An array has no grid: resample it to the model's GSD
    (``model.gsd_m``) first, e.g. with :func:`geonav.open_raster` ``gsd_m``; give ``gsd_m`` (the
    array's ground metres per pixel) to have a mismatch refused.

    Parameters
    ----------
    model : ModelBundle
        A model from :func:`geonav.load_model` (or training).
    pixels : ndarray, shape (C, H, W) or (H, W)
        Raw pixel values in the model's band order and units (uint8 0..255 for the reference models),
        e.g. ``src.read(window)[0]`` of :func:`geonav.open_raster`.
    valid : ndarray of bool, shape (H, W), optional
        Valid pixels (default: all). An output whose ``P x P`` window touches an invalid pixel, or the
        image edge, is NaN.
    mode : {"dense", "fast"}
        Every pixel, or stride 4 (output ``(i, j)`` centred on input ``(4i + P//2, 4j + P//2)``: use
        ``grid.decimated(4, offset_px=P // 2)`` as its grid).
    block_px : int
        Processing block side in output pixels (memory only; the values do not depend on it).
    device : {"auto", "cpu", "cuda"}
    tile_px : int, optional
        Compute tile side (default per mode); the values depend on it, as in :func:`classify_image`.
    precision : {"fp32", "bf16", "auto"}
        Numeric precision of the CNN (see :class:`BlockEngine`); fp32 is the exact reference.
    progress : callable(done, total), optional
        Output pixels done and total.
    engine : BlockEngine, optional
        Reuse an engine built for ``model`` and ``mode`` (its normalisation is set for these pixels).
    rescale : None, "auto", float or "LO,HI"
        Map the pixel values linearly into the model's training range
        (:func:`geonav.core.radiometry.parse_rescale`), e.g. ``0.0625`` for 12-bit data stored x16
        given to an 8-bit model; ignored by per-image models.
    gsd_m : float, optional
        Ground metres per pixel of ``pixels``; refused when it differs from the model's GSD by more
        than 2 %. None: not checked (the caller resampled).

    Returns
    -------
    Probabilities
        ``.values`` float32 ``(K, H', W')`` with NaN nodata, ``.class_names`` the model's classes;
        ``(H', W') = (H, W)`` in dense mode.

    Raises
    ------
    InputError
        Wrong band count or shapes, an image smaller than the window, no valid output pixel, bad mode,
        a GSD other than the model's.
    ValueRangeError
        Pixel values inconsistent with the model's training range (an ``InputError``; the fix is
        ``rescale``).

    Examples
    --------
    >>> import numpy as np
    >>> from geonav import ModelBundle, classify_array
    >>> from geonav.ml.model import Architecture, ReferenceCNN
    >>> model = ModelBundle(net=ReferenceCNN(Architecture(n_classes=2)), class_names=("building", "other"), method="B",
    ...                     bands=(1, 2, 3), mean=np.full(3, 128.0), std=np.full(3, 64.0))
    >>> pixels = np.random.default_rng(0).integers(0, 255, (3, 40, 40), dtype=np.uint8)
    >>> probs = classify_array(model, pixels, device="cpu")
    >>> probs.shape, probs.class_names
    ((2, 40, 40), ('building', 'other'))
    >>> bool(np.isnan(probs.values[:, 13, 20]).all()), bool(np.isfinite(probs.values[:, 14:26, 14:26]).all())
    (True, True)
    """
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[None]
    if pixels.ndim != 3 or pixels.shape[0] != len(model.bands):
        raise InputError(f"`pixels` of shape {pixels.shape} do not fit the model, which reads "
                         f"{len(model.bands)} band(s) {list(model.bands)}; give (C, H, W) with C = "
                         f"{len(model.bands)}", param="pixels")
    if pixels.dtype.kind not in "uif":
        raise InputError(f"`pixels` of dtype {pixels.dtype} are not numbers", param="pixels")
    h, w = pixels.shape[1:]
    valid = np.ones((h, w), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.shape != (h, w):
        raise InputError(f"`valid` of shape {valid.shape} does not match the pixels' {(h, w)}", param="valid")
    if gsd_m is not None:
        from geonav.core.gsd import same_gsd
        if not (gsd_m > 0 and math.isfinite(gsd_m)):
            raise InputError(f"`gsd_m` {gsd_m!r} must be a positive number of metres per pixel", param="gsd_m")
        if model.gsd_m is not None and not same_gsd(float(gsd_m), float(model.gsd_m)):
            raise InputError(f"`pixels` have a GSD of {gsd_m:.3g} m but the model was trained at {model.gsd_m:.3g} m; "
                             f"resample them to the model's GSD first (e.g. geonav.open_raster(path, "
                             f"gsd_m={model.gsd_m:g}))", param="gsd_m")
    engine = _engine_for(engine, model, mode=mode, device=device, tile_px=tile_px, precision=precision)
    out_h, out_w = output_shape(h, w, engine.geometry)
    from geonav.core.radiometry import band_stats, value_range
    if model.normalisation == "per-image":
        mean, std = input_normalisation(model, None, band_stats(pixels, valid), rescale=rescale, name="pixels")
    else:
        mean, std = input_normalisation(model, value_range(pixels, valid), None, rescale=rescale, name="pixels")
    engine.normalise_as(mean, std)
    tasks = [BlockTask(i, win, pad, engine.geometry.input_window(pad), engine.geometry)
             for i, (win, pad) in enumerate(plan_blocks(out_h, out_w, block_px=block_px,
                                                        tile_px=engine.geometry.tile_px))]
    out = np.empty((model.n_classes, out_h, out_w), dtype=np.float32)

    def write(task: BlockTask, probs: np.ndarray) -> None:
        out[(slice(None),) + task.window.slices] = probs

    total = float(out_h * out_w)
    cb = None if progress is None else (lambda done, _t: progress(done / 1.0, total))
    stats = _run_blocks(engine, tasks, lambda t: read_array_window(pixels, valid, t.in_window), write,
                        None, cb, total)
    if stats["valid_px"] == 0:
        p = engine.geometry.mask_px
        raise InputError(f"no pixel of the {w}x{h} image has a whole {p}x{p} window "
                         f"of valid pixels, so nothing was classified; check `valid`", param="valid")
    return Probabilities(out, tuple(model.class_names), method=model.method)


def _classify(bundle, image_path, probs_path, *, mode, block_px, dtype, cost_path, cost_profile, cache_dir,
              cache_limit_bytes, device, crs, tile_px, quicklook, compress, level, precision, progress,
              engine, rescale, resample, risk=None) -> ClassifyResult:
    from geonav.io.costfile import CostWriter

    t_start = time.perf_counter()
    if dtype not in ("float32", "uint8"):
        raise InputError(f"`dtype` {dtype!r} is unknown; use float32 or uint8", param="dtype")
    if cost_path is not None:
        from geonav.pipeline.costmap import as_cost_profile
        cost_profile = as_cost_profile(cost_profile)
        from geonav.core.cost import Pricing  # refuse a bad risk or hazard class before any work
        Pricing.of(cost_profile, bundle.class_names, method=bundle.method, risk=risk,
                   source=f"the model ({', '.join(bundle.class_names)})")
    elif risk is not None:
        raise InputError(f"`risk` {risk:g} prices a cost raster, but none is written; add `cost_path`",
                         param="risk")
    weights = (cost_profile.weights_for(bundle.class_names, source=f"the model ({', '.join(bundle.class_names)})")
               if cost_path is not None else None)
    probs_path = os.fspath(probs_path)
    plan = prepare_input(bundle, image_path, crs=crs, rescale=rescale, resample=resample)
    engine = _engine_for(engine, bundle, mode=mode, device=device, tile_px=tile_px, precision=precision)
    engine.normalise_as(plan.mean, plan.std)
    cache = BlockCache(cache_dir, limit_bytes=cache_limit_bytes) if cache_dir is not None else None
    computed0 = engine.blocks_computed
    with open_image_for(bundle, image_path, crs=crs, gsd_m=plan.gsd_m) as src:
        out_grid, tasks = plan_tasks(src.grid, engine.geometry, block_px=block_px,
                                     image_path=src.path, bands=src.bands)
        area_km2 = out_grid.pixel_area_m2() * out_grid.height * out_grid.width / 1e6
        n_all = len(tasks)
        tasks = _blocks_with_data(src, tasks)
        data_px = sum(t.window.height * t.window.width for t in tasks)
        names = tuple(bundle.class_names)
        pw = open_probs_writer(probs_path, out_grid, engine, dtype=dtype, compress=compress, level=level,
                               data_px=data_px)
        cw = None
        if weights is not None:
            cw = CostWriter(cost_path, out_grid, cost_profile, names, weights, compress=compress, level=level,
                            extra_tags={"lrnav_precision": engine.precision.name}, data_px=data_px,
                            method=bundle.method, risk=risk, probs_path=probs_path)

        def write(task: BlockTask, probs: np.ndarray) -> None:
            stored = quantize_probability(probs) if dtype == "uint8" else probs
            pw.write(stored, task.window)
            if cw is not None:
                cw.write(dequantize_probability(stored) if dtype == "uint8" else probs, task.window)

        from geonav.io.gdalenv import bounded_gdal_cache
        with bounded_gdal_cache(_block_loop_cache_mb(src.dataset, tasks, out_grid, len(names), dtype,
                                                     cost=cw is not None)), \
                pw, (cw if cw is not None else _Null()):
            stats = _run_blocks(engine, tasks, lambda t: t.read(src.dataset), write, cache, progress, area_km2)
            if stats["valid_px"] == 0:  # raised inside the writers' block: no all-nodata file is left behind
                raise _nothing_valid(engine, f"{src.path}", src.dataset.nodata)
    result = ClassifyResult(probs_path=probs_path, grid=out_grid, class_names=names, mode=mode,
                            n_blocks=len(tasks), empty_blocks=n_all - len(tasks),
                            computed_blocks=engine.blocks_computed - computed0,
                            cached_blocks=len(tasks) - (engine.blocks_computed - computed0),
                            corrupt_blocks=cache.stats.corrupt if cache else 0, area_km2=area_km2,
                            timings=stats, precision=engine.precision.name,
                            precision_reason=engine.precision.reason, notes=plan.notes)
    if cw is not None:
        result.cost_path = cw.path
        result.cost_range, result.qml_path, result.quicklook_path = cw.write_extras(quicklook=quicklook)
        result.risk, result.hazards, result.hazard_px = cw.pricing.risk, cw.pricing.hazards, cw.hazard_px
    result.seconds = time.perf_counter() - t_start
    log.info("classified %.3f km2 in %.1f s (%d blocks, %d from cache)", area_km2, result.seconds,
             result.n_blocks, result.cached_blocks)
    return result


def _blocks_with_data(src, tasks: list[BlockTask]) -> list[BlockTask]:
    """The tasks whose input window holds data: a sparse mosaic's blocks that were never written (see
    :mod:`geonav.io.sparse`) are not read, computed or written, their output is nodata as it would be."""
    from geonav.io.sparse import data_coverage
    cov = data_coverage(src.dataset)
    if cov.full:
        return tasks
    kept = [t for t in tasks if cov.any_in(t.in_window)]
    log.info("%s: %d of %d blocks hold no data (a sparse file): skipped", src.path, len(tasks) - len(kept), len(tasks))
    return kept


def _block_loop_cache_mb(dataset, tasks: list[BlockTask], out_grid: RasterGrid, n_classes: int, dtype: str, *,
                         cost: bool) -> int:
    """GDAL block cache for classify's block loop: one row of blocks (:func:`geonav.io.gdalenv.block_row_cache_mb`)."""
    from geonav.io.gdalenv import DEFAULT_GDAL_CACHE_MB, block_row_cache_mb
    if not tasks:
        return DEFAULT_GDAL_CACHE_MB
    in_px = sum(np.dtype(dataset.dtypes[b - 1]).itemsize for b in (tasks[0].bands or range(1, dataset.count + 1)))
    out_px = n_classes * (4 if dtype == "float32" else 1) + (4 if cost else 0)
    return block_row_cache_mb(in_width=dataset.width, in_rows=max(t.in_window.height for t in tasks),
                              in_tile_rows=int(dataset.block_shapes[0][0]), in_bytes_px=in_px,
                              out_width=out_grid.width, out_rows=max(t.window.height for t in tasks),
                              out_bytes_px=int(math.ceil(out_px * 4 / 3)))  # + the overview levels


def task_cache_key(engine: BlockEngine, task: BlockTask, pixels: np.ndarray, valid: np.ndarray) -> str:
    """The block-cache key of one block (shared by ``classify``, ``batch`` and routing from imagery).

    Hashes the block's input pixels and validity mask as read, with the model fingerprint, the
    output window, the mode, the device type, the compute tile size and the precision
    (:meth:`BlockEngine.block_key`).
    """
    import hashlib
    h = hashlib.sha256(pixels.tobytes())
    h.update(np.packbits(valid).tobytes())
    h.update(str((pixels.dtype.str, pixels.shape)).encode())
    return engine.block_key(h.hexdigest(), task.window)


def _engine_for(engine: BlockEngine | None, bundle: ModelBundle, *, mode: str, device: str,
                tile_px: int | None, precision: str = "fp32") -> BlockEngine:
    if engine is None or engine.bundle is not bundle or engine.geometry.mode != mode:
        engine = BlockEngine(bundle, mode=mode, device=device, tile_px=tile_px, precision=precision)
    return engine


def _nothing_valid(engine: BlockEngine, what: str, nodata) -> InputError:
    p = engine.geometry.mask_px
    return InputError(f"{what}: no pixel has a whole {p}x{p} window of valid data (nodata {nodata}), so nothing "
                      f"was classified; check the image's nodata value (gdalinfo {what}) or its mask")


def _run_blocks(engine: BlockEngine, tasks: list[BlockTask],
                read_block: Callable[[BlockTask], tuple[np.ndarray, np.ndarray]],
                write_block: Callable[[BlockTask, np.ndarray], None], cache: BlockCache | None,
                progress: Progress | None, area_km2: float) -> dict:
    """The block loop: reads one ahead and writes one behind in I/O threads while the main thread computes.

    ``read_block(task)`` gives the block's input ``(pixels, valid)``; ``write_block(task, probs)``
    stores its calibrated probabilities. Returns timings and the count of valid output pixels.
    """
    n_px_total = sum(t.window.height * t.window.width for t in tasks)
    stats = {"compute_s": 0.0, "valid_px": 0}
    shape_of = lambda t: (engine.bundle.n_classes, t.window.height, t.window.width)  # noqa: E731

    def read(task: BlockTask):
        pixels, valid = read_block(task)
        key = cached = None
        if cache is not None:
            key = task_cache_key(engine, task, pixels, valid)
            cached = cache.get(key, shape=shape_of(task))
        return pixels, valid, key, cached

    def write(task: BlockTask, probs: np.ndarray, key: str | None, fresh: bool) -> None:
        if fresh and cache is not None:
            cache.put(key, probs)
        stats["valid_px"] += int(np.count_nonzero(~np.isnan(probs[0])))
        write_block(task, probs)

    with ThreadPoolExecutor(1, "lrnav-read") as rpool, ThreadPoolExecutor(1, "lrnav-write") as wpool:
        reads: list[Future] = [rpool.submit(read, t) for t in tasks[:2]]
        pending: Future | None = None
        done_px = 0
        for i, task in enumerate(tasks):
            pixels, valid, key, cached = reads[i].result()
            reads[i] = None  # type: ignore[call-overload]  # free the block's input
            if i + 2 < len(tasks):
                reads.append(rpool.submit(read, tasks[i + 2]))
            if cached is None:
                t0 = time.perf_counter()
                probs = engine.compute(task, pixels, valid)
                stats["compute_s"] += time.perf_counter() - t0
            else:
                probs = cached
            del pixels, valid
            if pending is not None:
                pending.result()  # at most one block waiting to be written; surfaces write errors
            pending = wpool.submit(write, task, probs, key, cached is None)
            done_px += task.window.height * task.window.width
            if progress is not None:
                progress(area_km2 * done_px / n_px_total, area_km2)
        if pending is not None:
            pending.result()
    return stats


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
