"""Cost GeoTIFFs: written while classifying, or recomputed from a probability GeoTIFF without the CNN.

Changing mission weights must not cost a re-classification: :func:`recompute_cost` reads the stored
probabilities block by block (class names from the band descriptions) and writes them through the
same :class:`geonav.io.costfile.CostWriter` that classification with a cost output uses: the same cost
raster, ``.qml`` style and quicklook. The values equal a fresh classification with a cost output and
the same weights exactly: both compute the cost from the probabilities as they are stored in the
probability file (for ``uint8`` files, the de-quantised values).
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import Callable

from geonav.config import CostProfile, MissionProfile
from geonav.core.blocks import plan_blocks
from geonav.core.cost import UINT8_NODATA, UINT8_SCALE, Pricing, dequantize_probability
from geonav.errors import ClassNameError, InputError
from geonav.grid import RasterGrid
from geonav.io.costfile import CostWriter
from geonav.io.profiles import load_profile
from geonav.io.rasters import open_raster, read_pixels

log = logging.getLogger(__name__)

__all__ = ["CostResult", "recompute_cost", "as_cost_profile", "probs_method"]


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
    risk: float = 0.0
    hazards: dict = field(default_factory=dict)
    hazard_px: int = 0


def recompute_cost(probs_path: str | os.PathLike, cost_path: str | os.PathLike,
                   profile: CostProfile | MissionProfile | str | os.PathLike | None, *,
                   block_px: int = 512, quicklook: bool = True, compress: str = "zstd", level: int | None = 1,
                   progress: Callable[[float, float], None] | None = None, risk: float | None = None) -> CostResult:
    """Recompute the cost raster of a probability GeoTIFF with a (new) mission profile.

    Parameters
    ----------
    probs_path : path-like
        A probability GeoTIFF written by ``lrnav-geo classify`` (band descriptions = class names;
        float32 with NaN nodata, or uint8 0..254 with nodata 255).
    cost_path : path-like
        Output cost GeoTIFF (float32 cost per metre, NaN nodata); ``.qml`` and ``.png`` beside it.
    profile : CostProfile, MissionProfile, path-like or None
        Weights for exactly the file's class names, ``c_unknown``, ``c_min`` (a profile TOML path is
        read with :func:`geonav.load_profile`; None: the documented default profile).
    block_px : int
        Rows and columns per block read (memory bound).
    compress, level : str, int
        Output compression (see :func:`geonav.pipeline.classify.classify_image`).
    progress : callable(done, total), optional
        Area in km² done and total.
    risk : float, optional
        Risk λ >= 0 instead of the profile's ``risk``. λ > 0 needs the file's ``lrnav_method`` tag (A or
        B, written by ``classify``): it says which σ applies (see :mod:`geonav.core.cost`).

    Returns
    -------
    CostResult

    Raises
    ------
    ClassNameError
        The file's bands carry no class names.
    ConfigError
        Profile weights missing or unknown for the file's classes, a hazard class the file lacks, λ < 0.
    InputError, RasterReadError
        Not a readable probability raster.

    Examples
    --------
    >>> import os, tempfile
    >>> import numpy as np
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from geonav import RasterGrid, recompute_cost
    >>> from geonav.config import CostProfile
    >>> from geonav.io.geotiff import write_geotiff
    >>> tmp = tempfile.mkdtemp()
    >>> grid = RasterGrid(20, 30, Affine(1.0, 0, 0, 0, -1.0, 20.0), CRS.from_epsg(32633))
    >>> probs = np.stack([np.full((20, 30), 0.25, np.float32), np.full((20, 30), 0.75, np.float32)])
    >>> write_geotiff(os.path.join(tmp, "p.tif"), probs, grid, band_names=["building", "other"])
    >>> res = recompute_cost(os.path.join(tmp, "p.tif"), os.path.join(tmp, "c.tif"),
    ...                      CostProfile({"building": 30.0, "other": -25.0}, c_unknown=30.0), quicklook=False)
    >>> res.cost_range                                   # 30 + 0.25 * 30 - 0.75 * 25
    (18.75, 18.75)
    """
    from geonav.io.gdalenv import bounded_gdal_cache

    with bounded_gdal_cache():
        return _recompute(probs_path, cost_path, profile, block_px=block_px, quicklook=quicklook,
                          compress=compress, level=level, progress=progress, risk=risk)


def as_cost_profile(profile: CostProfile | MissionProfile | str | os.PathLike | None) -> CostProfile:
    """The :class:`CostProfile` of a profile object or TOML path (None: the documented defaults)."""
    if isinstance(profile, CostProfile):
        return profile
    if isinstance(profile, MissionProfile):
        return profile.cost
    return load_profile(profile).cost


def _recompute(probs_path, cost_path, profile, *, block_px, quicklook, compress, level, progress, risk=None) -> CostResult:
    t0 = time.perf_counter()
    profile = as_cost_profile(profile)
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
        source = f"{probs_path} (classes {', '.join(names)})"
        weights = profile.weights_for(names, source=source)
        method = probs_method(ds.tags(), probs_path, risk=profile.with_risk(risk).risk)
        Pricing.of(profile, names, method=method, risk=risk, source=source)  # hazards and λ checked before writing
        grid = src.grid
        area = grid.pixel_area_m2() * grid.height * grid.width / 1e6
        bands = list(range(1, ds.count + 1))
        from geonav.io.sparse import data_coverage
        cov = data_coverage(ds)  # a sparse probability file's never-written blocks are nodata: skipped
        windows = [w for w, _ in plan_blocks(grid.height, grid.width, block_px=block_px) if cov.any_in(w)]
        total_px = max(1, sum(w.height * w.width for w in windows))
        with CostWriter(cost_path, grid, profile, names, weights, compress=compress, level=level,
                        data_px=total_px, method=method, risk=risk, probs_path=probs_path) as cw:
            done = 0
            for window in windows:
                stored = read_pixels(ds, window, bands=bands)
                cw.write(dequantize_probability(stored) if dtype == "uint8" else stored, window)
                done += window.height * window.width
                if progress is not None:
                    progress(area * done / total_px, area)
    rng, qml, png = cw.write_extras(quicklook=quicklook)
    return CostResult(cw.path, grid, names, tuple(float(w) for w in weights), rng, qml, png,
                      time.perf_counter() - t0, cw.pricing.risk, cw.pricing.hazards, cw.hazard_px)


def probs_method(tags: dict, probs_path: str, *, risk: float) -> str | None:
    """The method (A / B) a probability GeoTIFF records (``lrnav_method``); refuse a risk-averse cost
    (``risk`` > 0) of a file that does not record it."""
    method = tags.get("lrnav_method")
    if method is not None and str(method).upper() in ("A", "B"):
        return str(method).upper()
    if risk > 0:
        raise InputError(f"{probs_path} does not record its model's method (tag lrnav_method: A or B), which a "
                         f"risk-averse cost (`risk` {risk:g}) needs to tell exclusive classes (B) from independent "
                         f"ones (A); classify again with 'lrnav-geo classify', or add the tag "
                         f"(gdal_edit.py -mo lrnav_method=B {os.path.basename(probs_path)})", param="risk")
    return None
