"""Cost GeoTIFFs: written while classifying, or recomputed from a probability GeoTIFF without the CNN.

Changing mission weights must not cost a re-classification: :func:`recompute_cost` reads the stored
probabilities block by block (class names from the band descriptions), applies
:func:`geonav.core.cost.cost_from_probability` with the new profile, and writes the same cost raster,
``.qml`` style and quicklook that ``classify --cost`` writes. The values equal a fresh
``classify --cost`` with the same weights exactly: both compute the cost from the probabilities as they
are stored in the probability file (for ``uint8`` files, the de-quantised values).
"""
from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from geonav.config import CostProfile
from geonav.core.blocks import plan_block_windows
from geonav.core.cost import UINT8_NODATA, UINT8_SCALE, cost_from_probability, dequantize_probability
from geonav.errors import ClassNameError, InputError
from geonav.grid import RasterGrid
from geonav.io.rasters import open_raster

log = logging.getLogger(__name__)

__all__ = ["CostResult", "recompute_cost", "open_cost_writer", "write_cost_extras", "cost_tags"]


@dataclass
class CostResult:
    cost_path: str
    grid: RasterGrid
    class_names: tuple[str, ...]
    weights: tuple[float, ...]
    cost_range: tuple[float, float]
    qml_path: str
    quicklook_path: str | None
    seconds: float


def cost_tags(profile: CostProfile, names: tuple[str, ...], weights: np.ndarray) -> dict:
    """Metadata recorded in a cost GeoTIFF (the profile that made it)."""
    return {"lrnav_c_unknown": f"{profile.c_unknown:g}", "lrnav_c_min": f"{profile.c_min:g}",
            "lrnav_weights": ",".join(f"{n}={float(w):g}" for n, w in zip(names, weights)),
            "lrnav_classes": ",".join(names)}


def open_cost_writer(path: str | os.PathLike, grid: RasterGrid, profile: CostProfile,
                     names: tuple[str, ...], weights: np.ndarray, *, compress: str = "zstd",
                     level: int | None = 1, extra_tags: dict | None = None):
    """A :class:`~geonav.io.writers.GeoTiffWriter` for a float32 cost raster (NaN nodata, COG);
    ``extra_tags`` (e.g. the CNN's precision) are recorded beside the profile's."""
    from geonav.io.writers import GeoTiffWriter
    tags = {**cost_tags(profile, names, weights), **(extra_tags or {})}
    return GeoTiffWriter(path, grid, count=1, dtype="float32", nodata=float("nan"), band_names=["cost_per_m"],
                         block_px=512, cog=True, tags=tags, compress=compress, level=level)


def write_cost_extras(cost_path: str, lo: float, hi: float, profile: CostProfile, weights: np.ndarray, *,
                      quicklook: bool = True) -> tuple[tuple[float, float], str, str | None]:
    """Write the ``.qml`` style and (optionally) the quicklook PNG beside a finished cost raster."""
    from geonav.io.qml import write_cost_qml, write_cost_quicklook
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = profile.c_min, profile.c_unknown + float(np.sum(np.maximum(weights, 0)))
    qml = write_cost_qml(cost_path, vmin=lo, vmax=hi)
    png = write_cost_quicklook(cost_path, vmin=lo, vmax=hi) if quicklook else None
    return (lo, hi), qml, png


def recompute_cost(probs_path: str | os.PathLike, cost_path: str | os.PathLike, profile: CostProfile, *,
                   block_px: int = 512, quicklook: bool = True, compress: str = "zstd", level: int | None = 1,
                   progress: Callable[[float, float], None] | None = None) -> CostResult:
    """Recompute the cost raster of a probability GeoTIFF with a (new) mission profile.

    Parameters
    ----------
    probs_path : path-like
        A probability GeoTIFF written by ``lrnav-geo classify`` (band descriptions = class names;
        float32 with NaN nodata, or uint8 0..254 with nodata 255).
    cost_path : path-like
        Output cost GeoTIFF (float32 cost per metre, NaN nodata); ``.qml`` and ``.png`` beside it.
    profile : CostProfile
        Weights for exactly the file's class names, ``c_unknown``, ``c_min``.
    block_px : int
        Rows and columns per block read (memory bound).
    compress, level : str, int
        Output compression (see :func:`geonav.pipeline.classify.classify_image`).
    progress : callable(done, total), optional
        Area in km² done and total.

    Returns
    -------
    CostResult

    Raises
    ------
    ClassNameError
        The file's bands carry no class names.
    ConfigError
        Profile weights missing or unknown for the file's classes.
    InputError, RasterReadError
        Not a readable probability raster.
    """
    from geonav.io.gdalenv import bounded_gdal_cache

    with bounded_gdal_cache():
        return _recompute(probs_path, cost_path, profile, block_px=block_px, quicklook=quicklook,
                          compress=compress, level=level, progress=progress)


def _recompute(probs_path, cost_path, profile, *, block_px, quicklook, compress, level, progress) -> CostResult:
    t0 = time.perf_counter()
    probs_path = os.fspath(probs_path)
    with open_raster(probs_path) as src:
        ds = src.dataset
        names = tuple(d or "" for d in ds.descriptions)
        if not all(names):
            raise ClassNameError(f"{probs_path} has bands without class names (descriptions {list(ds.descriptions)}); "
                                 f"use a probability GeoTIFF written by 'lrnav-geo classify'")
        dtype = ds.dtypes[0]
        if dtype == "uint8":
            if ds.nodata != UINT8_NODATA or any(abs((s or 1.0) - UINT8_SCALE) > 1e-9 for s in ds.scales):
                raise InputError(f"{probs_path} is uint8 but not scaled 1/254 with nodata 255; "
                                 f"use a probability GeoTIFF written by 'lrnav-geo classify'")
        elif dtype != "float32":
            raise InputError(f"{probs_path} has {dtype} bands; expected float32 or uint8 probabilities from 'lrnav-geo classify'")
        weights = profile.weights_for(names, source=f"{probs_path} (classes {', '.join(names)})")
        grid = src.grid
        area = grid.pixel_area_m2() * grid.height * grid.width / 1e6
        lo, hi = math.inf, -math.inf
        bands = list(range(1, ds.count + 1))
        with open_cost_writer(cost_path, grid, profile, names, weights, compress=compress, level=level) as cw:
            done = 0
            for window, _ in plan_block_windows(grid.height, grid.width, block_px=block_px, tile_px=1):
                stored = ds.read(bands, window=window.to_rasterio())
                p = dequantize_probability(stored) if dtype == "uint8" else stored
                cost = cost_from_probability(p, weights, profile.c_unknown, profile.c_min)
                if np.any(~np.isnan(cost)):
                    lo, hi = min(lo, float(np.nanmin(cost))), max(hi, float(np.nanmax(cost)))
                cw.write(cost[None], window)
                done += window.height * window.width
                if progress is not None:
                    progress(area * done / (grid.height * grid.width), area)
    cost_path = os.fspath(cost_path)
    rng, qml, png = write_cost_extras(cost_path, lo, hi, profile, weights, quicklook=quicklook)
    return CostResult(cost_path, grid, names, tuple(float(w) for w in weights), rng, qml, png,
                      time.perf_counter() - t0)
