"""The cost GeoTIFF: one writer shared by ``classify`` (cost while classifying) and ``costmap`` (from a
probability GeoTIFF), so both write the same bytes for the same probabilities and profile.

A cost raster is float32 cost per metre (band ``cost_per_m``, NaN nodata, ``+inf`` at hazard pixels),
a Cloud-Optimized GeoTIFF whose tags record the profile that made it (``lrnav_weights``,
``lrnav_c_unknown``, ``lrnav_c_min``, ``lrnav_classes``; ``lrnav_risk`` and ``lrnav_method`` for a
risk-averse cost, ``lrnav_hazards`` for hazard limits) and the probability GeoTIFF behind it
(``lrnav_probs``, relative to the cost raster's folder: the route's risk report reads it), with a QGIS
style (``.qml``) and a quicklook PNG beside it.
"""
from __future__ import annotations

import logging
import math
import os
from typing import Sequence

import numpy as np

from geonav.config import CostProfile
from geonav.core.cost import Pricing
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window
from geonav.io.geotiff import GeoTiffWriter

log = logging.getLogger(__name__)

__all__ = ["CostWriter", "cost_tags", "write_cost_extras", "COST_BAND", "probs_reference", "pricing_of_tags",
           "check_cost_raster"]

#: Band description of a cost raster.
COST_BAND = "cost_per_m"


def cost_tags(profile: CostProfile, names: Sequence[str], weights: np.ndarray, *, pricing: Pricing | None = None,
              probs_ref: str | None = None) -> dict:
    """Metadata recorded in a cost GeoTIFF (the profile that made it, and the probabilities behind it).

    The risk, method and hazard tags are written only when the cost uses them, so a plain expected
    cost carries the same tags as before they existed."""
    tags = {"lrnav_c_unknown": f"{profile.c_unknown:g}", "lrnav_c_min": f"{profile.c_min:g}",
            "lrnav_weights": ",".join(f"{n}={float(w):g}" for n, w in zip(names, weights)),
            "lrnav_classes": ",".join(names)}
    if pricing is not None and pricing.risk > 0:
        tags["lrnav_risk"] = f"{pricing.risk:g}"
        tags["lrnav_method"] = str(pricing.method)
    if pricing is not None and pricing.hazards:
        tags["lrnav_hazards"] = ",".join(f"{n}={v:g}" for n, v in pricing.hazards.items())
    if probs_ref:
        tags["lrnav_probs"] = probs_ref
    return tags


def probs_reference(probs_path: str | os.PathLike, cost_path: str | os.PathLike) -> str:
    """How a cost raster names the probability GeoTIFF behind it: its path relative to the cost raster's
    folder (forward slashes), or its absolute path where no relative one exists."""
    probs_path, cost_path = os.path.abspath(os.fspath(probs_path)), os.path.abspath(os.fspath(cost_path))
    try:
        return os.path.relpath(probs_path, os.path.dirname(cost_path)).replace(os.sep, "/")
    except ValueError:  # another drive (Windows)
        return probs_path


def pricing_of_tags(tags: dict, *, risk: float | None = None, method: str | None = None) -> Pricing | None:
    """The :class:`~geonav.core.cost.Pricing` a cost raster's tags record (None when they record none);
    ``risk`` (with the probabilities' ``method``) replaces the recorded λ.

    Raises
    ------
    InputError
        Tags that do not parse (a cost raster edited by hand).
    """
    if "lrnav_weights" not in tags:
        return None
    try:
        pairs = [kv.split("=", 1) for kv in tags["lrnav_weights"].split(",") if kv]
        names = tuple(k for k, _ in pairs)
        hz = dict(kv.split("=", 1) for kv in tags.get("lrnav_hazards", "").split(",") if kv)
        prof = CostProfile({k: float(v) for k, v in pairs}, float(tags["lrnav_c_unknown"]), float(tags["lrnav_c_min"]),
                           float(tags.get("lrnav_risk", 0.0)), {k: float(v) for k, v in hz.items()})
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"the cost raster's lrnav_* tags do not parse ({exc}); rebuild it with 'lrnav-geo costmap'") from None
    return Pricing.of(prof, names, method=method or tags.get("lrnav_method"), risk=risk)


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
    method : {"A", "B"}, optional
        The model's method; needed when the cost is risk-averse (``profile.risk`` or ``risk`` > 0).
    risk : float, optional
        λ instead of the profile's ``risk``.
    probs_path : path-like, optional
        The probability GeoTIFF behind the cost, recorded in the tags (``lrnav_probs``).

    Attributes
    ----------
    pricing : Pricing
        Weights, ``c_unknown``, ``c_min``, risk and hazard limits the cost is computed with.
    cost_min, cost_max : float
        Smallest and largest finite cost written so far (``inf``/``-inf`` while none).
    hazard_px : int
        Pixels written impassable by a hazard limit.
    """

    def __init__(self, path: str | os.PathLike, grid: RasterGrid, profile: CostProfile, names: Sequence[str],
                 weights: np.ndarray, *, compress: str = "zstd", level: int | None = 1,
                 extra_tags: dict | None = None, data_px: int | None = None, method: str | None = None,
                 risk: float | None = None, probs_path: str | os.PathLike | None = None) -> None:
        self.path = os.fspath(path)
        self.pricing = Pricing.of(profile, tuple(names), method=method, risk=risk)
        self.profile = profile.with_risk(risk)
        self.weights = np.asarray(weights)
        if not np.array_equal(self.pricing.weights, np.asarray(weights, dtype=np.float32)):
            raise ValueError("CostWriter: weights differ from the profile's for these classes")
        self.cost_min, self.cost_max = math.inf, -math.inf
        self.hazard_px = 0
        ref = probs_reference(probs_path, self.path) if probs_path is not None else None
        tags = cost_tags(self.profile, tuple(names), self.weights, pricing=self.pricing, probs_ref=ref)
        self._writer = GeoTiffWriter(self.path, grid, count=1, dtype="float32", nodata=float("nan"),
                                     band_names=[COST_BAND], geotiff_tile_px=512, cog=True,
                                     tags={**tags, **(extra_tags or {})},
                                     compress=compress, level=level, data_px=data_px, skip_empty=True)

    def __enter__(self) -> "CostWriter":
        self._writer.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        return self._writer.__exit__(exc_type, exc, tb)

    def write(self, probs: np.ndarray, window: Window) -> np.ndarray:
        """Cost of probabilities ``(K, h, w)`` (NaN = nodata) written at ``window``; returns the cost ``(h, w)``."""
        cost = self.pricing.cost(probs)
        if self.pricing.hazards:
            hazard = np.isposinf(cost)
            self.hazard_px += int(hazard.sum())
            finite = cost[~hazard & ~np.isnan(cost)]
            if finite.size:
                self.cost_min = min(self.cost_min, float(finite.min()))
                self.cost_max = max(self.cost_max, float(finite.max()))
        elif np.any(~np.isnan(cost)):
            self.cost_min = min(self.cost_min, float(np.nanmin(cost)))
            self.cost_max = max(self.cost_max, float(np.nanmax(cost)))
        self._writer.write(cost[None], window)
        return cost

    def write_extras(self, *, quicklook: bool = True) -> tuple[tuple[float, float], str, str | None]:
        """After the file is complete: its ``.qml`` style and (optionally) quicklook PNG.

        Returns ``((lo, hi), qml_path, png_path or None)``.
        """
        return write_cost_extras(self.path, self.cost_min, self.cost_max, self.profile, self.weights,
                                 quicklook=quicklook, hazards=self.pricing.hazards)


def write_cost_extras(cost_path: str, lo: float, hi: float, profile: CostProfile, weights: np.ndarray, *,
                      quicklook: bool = True, hazards: dict | None = None) -> tuple[tuple[float, float], str, str | None]:
    """Write the ``.qml`` style and (optionally) the quicklook PNG beside a finished cost raster
    (``hazards``: class -> limit, whose impassable pixels both show in red)."""
    from geonav.io.qml import write_cost_qml, write_cost_quicklook
    if not (math.isfinite(lo) and math.isfinite(hi)):
        lo, hi = profile.c_min, profile.c_unknown + float(np.sum(np.maximum(weights, 0)))
    qml = write_cost_qml(cost_path, vmin=lo, vmax=hi, hazards=hazards)
    png = write_cost_quicklook(cost_path, vmin=lo, vmax=hi, hazards=hazards) if quicklook else None
    return (lo, hi), qml, png


def check_cost_raster(dataset, cost_path: str, *, c_min: float | None = None, allow_low_cost: bool = False,
                      values: np.ndarray | None = None, valid: np.ndarray | None = None) -> None:
    """Refuse rasters that are plainly not a cost raster: several bands, a probability GeoTIFF, or values
    that look like probabilities (all in [0, 1], some below the profile's cost floor ``c_min``), read on a
    decimated view (the overviews, at most 512 x 512 pixels) — or judged on ``values`` (the whole band,
    where ``valid``) when the caller has read them already: a decimated read of a raster without
    overviews decodes all of it a second time."""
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
    if values is not None:
        lo, hi = _finite_min_max(values, valid)
        if not lo <= hi:
            return
    else:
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


def _finite_min_max(values: np.ndarray, valid: np.ndarray | None) -> tuple[float, float]:
    """Smallest and largest finite value where ``valid`` (``(inf, -inf)`` when there is none), no copy."""
    ok = np.isfinite(values)
    if valid is not None:
        ok &= valid
    return (float(np.min(values, where=ok, initial=np.inf)), float(np.max(values, where=ok, initial=-np.inf)))
