"""The risk report of a planned route: the probabilities behind its cost, the report, the risk points.

A cost raster written while classifying (``cost_path``) or by ``costmap`` names the probability GeoTIFF it was made
from (tag ``lrnav_probs``, relative to its folder); ``route`` reads that file (or the one given as
``probs``) at the route's pixels only (:class:`ProbsRaster`, tiles of 256 pixels, bounded memory), checks
that it still prices to the cost raster's own values along the route, and reports with
:func:`geonav.core.risk.route_risk`. A route from imagery keeps the probabilities of the blocks it
classified and reports from them (:class:`BlockProbs`). The same reader re-prices a cost raster with
another risk λ (``route_on_raster`` with ``risk``): windows of the probabilities priced with the cost raster's
recorded weights, ``c_unknown``, ``c_min`` and hazards, and the new λ.
"""
from __future__ import annotations

import logging
import os
from typing import Sequence

import numpy as np

from geonav.core.cost import UINT8_NODATA, Pricing, dequantize_probability
from geonav.core.risk import RouteRisk, path_steps, route_risk, with_risk
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

log = logging.getLogger(__name__)

__all__ = ["ProbsRaster", "BlockProbs", "find_probs", "report_risk", "check_behind", "read_cells", "SAMPLE_TILE_PX"]

#: side of the tiles the probability reader reads around the route's pixels
SAMPLE_TILE_PX = 256


def find_probs(cost_path: str, tags: dict, probs: str | os.PathLike | None = None) -> tuple[str | None, str]:
    """The probability GeoTIFF behind a cost raster: ``probs`` when given, else the one its
    ``lrnav_probs`` tag names if that file exists. Returns ``(path or None, how)`` where ``how`` is
    ``"given"``, ``"recorded"``, or why there is none."""
    if probs is not None:
        path = os.fspath(probs)
        if not os.path.exists(path):
            raise InputError(f"`probs` {path}: no such file; give the probability GeoTIFF the cost raster was made "
                             "from (classify -o)", param="probs")
        return path, "given"
    ref = tags.get("lrnav_probs")
    if not ref:
        return None, (f"{os.path.basename(cost_path)} does not name the probability GeoTIFF it was made from "
                      "(made before risk reports, or not by lrnav-geo)")
    path = ref if os.path.isabs(ref) else os.path.join(os.path.dirname(os.path.abspath(cost_path)), ref)
    if not os.path.exists(path):
        return None, f"the probability GeoTIFF {ref} that {os.path.basename(cost_path)} was made from is not there"
    return path, "recorded"


class ProbsRaster:
    """A probability GeoTIFF read at pixel cells (a :func:`geonav.core.risk.route_risk` sampler) or in
    windows priced as cost (:meth:`window_cost`). A context manager.

    Raises
    ------
    InputError
        Not a probability GeoTIFF of ``classify``, or not on ``grid``.
    """

    def __init__(self, path: str, grid: RasterGrid, *, what: str = "the cost raster") -> None:
        from geonav.io.rasters import open_raster
        self.path = path
        self._cm = open_raster(path)
        src = self._cm.__enter__()
        try:
            ds = src.dataset
            self.dataset = ds
            self.class_names = tuple(d or "" for d in ds.descriptions)
            self.uint8 = ds.dtypes[0] == "uint8"
            tags = ds.tags()
            self.method = tags.get("lrnav_method")
            if not all(self.class_names) or "lrnav_mode" not in tags or ds.dtypes[0] not in ("float32", "uint8"):
                raise InputError(f"{path} is not a probability GeoTIFF written by 'lrnav-geo classify' (bands "
                                 f"{list(ds.descriptions)}, {ds.dtypes[0]}); give the `probs` file classify wrote",
                                 param="probs")
            if not src.grid.same_as(grid):
                raise InputError(f"{path} ({src.grid}) is not on the grid of {what} ({grid}); give the probabilities "
                                 f"{what} was made from", param="probs")
            self.grid = grid
            self.bands = list(range(1, ds.count + 1))
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> "ProbsRaster":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def close(self) -> None:
        if self._cm is not None:
            self._cm.__exit__(None, None, None)
            self._cm = None

    def __call__(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Probabilities ``(K, n)`` float32 at the cells (NaN = nodata), read tile by tile."""
        v = read_cells(self.dataset, self.bands, self.grid, rows, cols)
        return dequantize_probability(v) if self.uint8 else v.astype(np.float32, copy=False)

    def window_cost(self, pricing: Pricing, win: Window) -> tuple[np.ndarray, np.ndarray]:
        """``(cost (1, h, w) float32, valid (h, w))`` of a window (boundless) priced with ``pricing``:
        the bytes ``costmap`` writes for these probabilities."""
        from geonav.io.rasters import read_window
        data, valid = read_window(self.dataset, win, bands=self.bands, boundless=True)
        if self.uint8:
            valid = valid & np.all(data != UINT8_NODATA, axis=0)
            p = dequantize_probability(data)
        else:
            p = data
        cost = pricing.cost(p)
        cost[~valid] = np.nan
        return cost[None], valid


class BlockProbs:
    """The probabilities of the processing blocks a route from imagery classified, read at pixel cells."""

    def __init__(self, block_px: int, n_classes: int) -> None:
        self.block_px = int(block_px)
        self.n_classes = int(n_classes)
        self.blocks: dict[tuple[int, int], np.ndarray] = {}

    def put(self, window: Window, probs: np.ndarray) -> None:
        self.blocks[(window.row_off // self.block_px, window.col_off // self.block_px)] = probs

    def __call__(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        out = np.full((self.n_classes, rows.size), np.nan, np.float32)
        B = self.block_px
        bi, bj = rows // B, cols // B
        for key in set(zip(bi.tolist(), bj.tolist())):
            sel = (bi == key[0]) & (bj == key[1])
            block = self.blocks.get(key)
            if block is not None:
                out[:, sel] = block[:, rows[sel] - key[0] * B, cols[sel] - key[1] * B]
        return out


def read_cells(dataset, bands: Sequence[int], grid: RasterGrid, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The stored values ``(C, n)`` of ``bands`` at pixel cells of an open dataset, read in tiles of
    :data:`SAMPLE_TILE_PX` pixels (only the tiles the cells touch)."""
    from geonav.io.rasters import read_pixels
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    out = np.zeros((len(bands), rows.size), np.dtype(dataset.dtypes[bands[0] - 1]))
    if rows.size == 0:
        return out
    if not np.all(grid.contains_rowcol(rows, cols)):
        raise InputError(f"cells outside {dataset.name}")
    T = SAMPLE_TILE_PX
    tile = (rows // T) * (-(-grid.width // T)) + cols // T
    for t in np.unique(tile):
        sel = tile == t
        r, c = rows[sel], cols[sel]
        win = Window(int(r.min()), int(c.min()), int(r.max() - r.min() + 1), int(c.max() - c.min() + 1))
        out[:, sel] = read_pixels(dataset, win, bands=bands)[:, r - win.row_off, c - win.col_off]
    return out


def check_behind(sampler, names: Sequence[str], pricing: Pricing, cost_at, route, *, probs_path: str,
                 cost_path: str) -> str | None:
    """None if ``sampler``'s probabilities price (with ``pricing``) to the cost raster's own values
    (``cost_at(rows, cols)``) on every pixel the route crosses; else why not."""
    rr = np.concatenate([path_steps(lg.rows, lg.cols)[0] for lg in route.legs])
    cc = np.concatenate([path_steps(lg.rows, lg.cols)[1] for lg in route.legs])
    if tuple(names) != pricing.class_names:
        return (f"{probs_path} has classes {list(names)} but {cost_path} was priced for "
                f"{list(pricing.class_names)}")
    p = sampler(rr, cc)
    want = pricing.cost(p[:, :, None])[:, 0].astype(np.float64)
    got = np.asarray(cost_at(rr, cc), dtype=np.float64)
    same = (want == got) | np.isclose(want, got, rtol=1e-6, atol=1e-6)
    if same.all():
        return None
    i = int(np.flatnonzero(~same)[0])
    return (f"{probs_path} prices to other costs than {cost_path} holds on {int((~same).sum())} of {same.size} "
            f"route pixels (row {int(rr[i])}, col {int(cc[i])}: {want[i]:.6g} against {got[i]:.6g}); it is not "
            "the probability GeoTIFF the cost raster was made from")


def report_risk(route, sampler, names: Sequence[str], grid: RasterGrid, *, hazards: dict, weights: dict,
                points: int = 0) -> tuple[object, RouteRisk]:
    """The route with its risk report on every leg (:func:`geonav.core.risk.with_risk`) and the report."""
    report = route_risk(route, sampler, grid, class_names=tuple(names), hazards=hazards or None,
                        profile=_Weights(weights), points=points)
    return with_risk(route, report), report


class _Weights:  # the part of a CostProfile route_risk reads
    def __init__(self, weights: dict) -> None:
        self.weights, self.hazards = dict(weights), {}
