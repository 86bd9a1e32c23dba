"""The cost GeoTIFF: one writer shared by ``classify`` (cost while classifying) and ``costmap`` (from a
probability GeoTIFF), so both write the same bytes for the same probabilities and profile.

A cost raster is float32 cost per metre (band ``cost_per_m``, NaN nodata), a Cloud-Optimized GeoTIFF
whose tags record the profile that made it (``lrnav_weights``, ``lrnav_c_unknown``, ``lrnav_c_min``,
``lrnav_classes``), with a QGIS style (``.qml``) and a quicklook PNG beside it.
"""
from __future__ import annotations

import logging
import math
import os
from typing import Sequence

import numpy as np

from geonav.config import CostProfile
from geonav.core.cost import cost_from_probability
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.geotiff import GeoTiffWriter

log = logging.getLogger(__name__)

__all__ = ["CostWriter", "cost_tags", "write_cost_extras", "COST_BAND", "check_cost_raster"]

#: Band description of a cost raster.
COST_BAND = "cost_per_m"


def cost_tags(profile: CostProfile, names: Sequence[str], weights: np.ndarray) -> dict:
    """Metadata recorded in a cost GeoTIFF (the profile that made it)."""
    return {"lrnav_c_unknown": f"{profile.c_unknown:g}", "lrnav_c_min": f"{profile.c_min:g}",
            "lrnav_weights": ",".join(f"{n}={float(w):g}" for n, w in zip(names, weights)),
            "lrnav_classes": ",".join(names)}


class CostWriter:
    """Write a cost GeoTIFF block by block from class probabilities (a context manager, atomic).

    Parameters
    ----------
    path : path-like
        The cost GeoTIFF.
    grid : RasterGrid
        Grid of the probabilities (and of the cost).
    profile : CostProfile
        ``c_unknown`` and ``c_min`` (and the record in the tags).
    names : sequence of str
        Class names, in the order of the probabilities' first axis.
    weights : ndarray, shape (K,)
        Weight per class in that order (``profile.weights_for(names)``).
    compress, level : str, int or None
        GeoTIFF compression and level.
    extra_tags : dict, optional
        Recorded beside the profile's tags (e.g. the CNN's ``lrnav_precision``).

    Attributes
    ----------
    cost_min, cost_max : float
        Smallest and largest finite cost written so far (``inf``/``-inf`` while none).
    """

    def __init__(self, path: str | os.PathLike, grid: RasterGrid, profile: CostProfile, names: Sequence[str],
                 weights: np.ndarray, *, compress: str = "zstd", level: int | None = 1,
                 extra_tags: dict | None = None, data_px: int | None = None) -> None:
        self.path = os.fspath(path)
        self.profile = profile
        self.weights = np.asarray(weights)
        self.cost_min, self.cost_max = math.inf, -math.inf
        self._writer = GeoTiffWriter(self.path, grid, count=1, dtype="float32", nodata=float("nan"),
                                     band_names=[COST_BAND], geotiff_tile_px=512, cog=True,
                                     tags={**cost_tags(profile, tuple(names), self.weights), **(extra_tags or {})},
                                     compress=compress, level=level, data_px=data_px, skip_empty=True)

    def __enter__(self) -> "CostWriter":
        self._writer.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        return self._writer.__exit__(exc_type, exc, tb)

    def write(self, probs: np.ndarray, window: Window) -> np.ndarray:
        """Cost of probabilities ``(K, h, w)`` (NaN = nodata) written at ``window``; returns the cost ``(h, w)``."""
        cost = cost_from_probability(probs, self.weights, self.profile.c_unknown, self.profile.c_min)
        if np.any(~np.isnan(cost)):
            self.cost_min = min(self.cost_min, float(np.nanmin(cost)))
            self.cost_max = max(self.cost_max, float(np.nanmax(cost)))
        self._writer.write(cost[None], window)
        return cost

    def write_extras(self, *, quicklook: bool = True) -> tuple[tuple[float, float], str, str | None]:
        """After the file is complete: its ``.qml`` style and (optionally) quicklook PNG.

        Returns ``((lo, hi), qml_path, png_path or None)``.
        """
        return write_cost_extras(self.path, self.cost_min, self.cost_max, self.profile, self.weights,
                                 quicklook=quicklook)


def write_cost_extras(cost_path: str, lo: float, hi: float, profile: CostProfile, weights: np.ndarray, *,
                      quicklook: bool = True) -> tuple[tuple[float, float], str, str | None]:
    """Write the ``.qml`` style and (optionally) the quicklook PNG beside a finished cost raster."""
    from geonav.io.qml import write_cost_qml, write_cost_quicklook
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = profile.c_min, profile.c_unknown + float(np.sum(np.maximum(weights, 0)))
    qml = write_cost_qml(cost_path, vmin=lo, vmax=hi)
    png = write_cost_quicklook(cost_path, vmin=lo, vmax=hi) if quicklook else None
    return (lo, hi), qml, png


def check_cost_raster(dataset, cost_path: str, *, c_min: float | None = None, allow_low_cost: bool = False) -> None:
    """Refuse rasters that are plainly not a cost raster: several bands, a probability GeoTIFF, or values
    that look like probabilities (all in [0, 1], some below the profile's cost floor ``c_min``), read on a
    decimated view (the overviews, at most 512 x 512 pixels)."""
    tags = dataset.tags()
    probs = "lrnav_mode" in tags and "lrnav_weights" not in tags
    if dataset.count != 1 or probs:
        names = ", ".join(d or f"band {i + 1}" for i, d in enumerate(dataset.descriptions))
        kind = "a probability GeoTIFF" if probs else f"{dataset.count} bands ({names})"
        raise InputError(f"{cost_path} is {kind}, not a one-band cost raster (cost per metre); make one with "
                         f"'lrnav-geo costmap' (geonav.recompute_cost) from the probabilities and a mission profile, "
                         f"or classify with a cost output (`cost_path`)")
    if c_min is None:
        return
    step = max(1, -(-max(dataset.height, dataset.width) // 512))
    shape = (max(1, dataset.height // step), max(1, dataset.width // step))
    with np.errstate(invalid="ignore"):
        v = dataset.read(1, out_shape=shape, masked=True).astype(np.float64).filled(np.nan)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return
    lo, hi = float(v.min()), float(v.max())
    if lo < c_min and lo >= 0 and hi <= 1 and not allow_low_cost:
        raise InputError(f"{cost_path}: every cost lies in 0..1 ({lo:.3g}..{hi:.3g}) and some are below the profile's "
                         f"cost floor c_min = {c_min:g}: this looks like a probability raster, not cost per metre; "
                         "make a cost raster with 'lrnav-geo costmap' (geonav.recompute_cost) from the probabilities, "
                         "or pass `allow_low_cost` if these really are costs per metre", param="allow_low_cost")
    if lo < c_min:
        log.warning("%s: costs as low as %.3g per metre, below the profile's cost floor c_min = %g", cost_path, lo, c_min)
