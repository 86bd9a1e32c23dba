"""Re-costing a window of an image held in memory with the current model (``simulate``'s one entry point).

:func:`recost_window` classifies the processing blocks of one window (dense mode, the blocks of
:func:`geonav.pipeline.classify.plan_tasks`, each read with its halo from the in-memory image) and
turns the calibrated probabilities into cost with the mission profile. It is the single function the
simulator calls to re-cost, so the lazy cost of the reversed pipeline (only the blocks a search
touches, cached) can replace it without touching the simulator.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geonav.core.cost import cost_from_probability
from geonav.grid import RasterGrid, Window
from geonav.ml.bundle import ModelBundle

__all__ = ["Recosted", "recost_window"]


@dataclass
class Recosted:
    """Probabilities ``(K, h, w)`` and cost ``(h, w)`` (NaN at nodata) of ``window``; ``blocks`` computed."""

    window: Window
    probs: np.ndarray
    cost: np.ndarray
    blocks: int


def recost_window(bundle: ModelBundle, pixels: np.ndarray, valid: np.ndarray, grid: RasterGrid, window: Window, *,
                  weights: np.ndarray, c_unknown: float, c_min: float, block_px: int = 256,
                  device: str = "auto", norm: tuple[np.ndarray, np.ndarray] | None = None) -> Recosted:
    """Classify ``window`` of an in-memory image and cost it.

    Parameters
    ----------
    bundle : ModelBundle
    pixels : ndarray (C, H, W) ; valid : bool (H, W)
        The whole image in the model's bands, and its validity.
    grid : RasterGrid
        The image grid.
    window : Window
        The part to re-cost (inside the image).
    weights, c_unknown, c_min
        The profile's cost model, weights in the model's class order.
    norm : (mean, std), optional
        The normalisation the image gets (:func:`geonav.pipeline.classify.prepare_input`: a rescale
        folded in, or a per-image model's image statistics); default: the model's own.
    """
    from geonav.pipeline.classify import BlockEngine, plan_tasks

    engine = BlockEngine(bundle, mode="dense", device=device)
    if norm is not None:
        engine.normalise_as(*norm)
    wgrid = grid.window_grid(window)
    _, tasks = plan_tasks(wgrid, engine.geometry, block_px=block_px, image_path="<memory>", bands=tuple(bundle.bands))
    K = bundle.n_classes
    probs = np.full((K, window.height, window.width), np.nan, np.float32)
    for task in tasks:
        iw = task.in_window
        px, ok = _read_boundless(pixels, valid, iw.row_off + window.row_off, iw.col_off + window.col_off,
                                 iw.height, iw.width)
        p = engine.compute(task, px, ok)
        w = task.window
        probs[:, w.row_off:w.row_off + w.height, w.col_off:w.col_off + w.width] = p
    cost = cost_from_probability(probs, weights, c_unknown, c_min)
    return Recosted(window, probs, cost, len(tasks))


def _read_boundless(pixels: np.ndarray, valid: np.ndarray, r0: int, c0: int, h: int, w: int):
    C, H, W = pixels.shape
    out = np.zeros((C, h, w), pixels.dtype)
    ok = np.zeros((h, w), bool)
    a0, a1 = max(r0, 0), min(r0 + h, H)
    b0, b1 = max(c0, 0), min(c0 + w, W)
    if a0 < a1 and b0 < b1:
        out[:, a0 - r0:a1 - r0, b0 - c0:b1 - c0] = pixels[:, a0:a1, b0:b1]
        ok[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = valid[a0:a1, b0:b1]
    return out, ok


class ModelCost:
    """The cost of an in-memory image under one model, classified block by block on demand.

    The lazy cost (:class:`geonav.core.lazy.LazyCost`) of the cyclic loop: blocks of ``block_px`` (whole
    compute tiles) cut from the image's origin as ``classify`` cuts them, classified only when a
    search asks, each round's blocks through the CNN together (:meth:`BlockEngine.compute_iter`).
    Unclassified pixels cost :attr:`floor`, the lowest cost the model and profile allow
    (:func:`geonav.pipeline.lazy_route.model_cost_floor`), so a route that crosses classified blocks
    only is the least-cost route of the fully classified image.

    Attributes
    ----------
    lazy : LazyCost
        ``lazy.cost`` ``(H, W)`` float32: the model's cost where classified, the floor elsewhere, ``inf``
        at nodata; ``lazy.known`` per block.
    probs : ndarray, float32, shape (K, H, W)
        Calibrated probabilities where classified, NaN elsewhere.
    blocks_loaded, blocks_computed : int
        Blocks this map classified so far, and of those the ones run through the network (the others
        came from ``store``, a dict of block probabilities that maps of the same model share);
        ``classify_s`` their seconds.
    """

    def __init__(self, bundle: ModelBundle, pixels: np.ndarray, valid: np.ndarray, grid: RasterGrid, *,
                 weights: np.ndarray, c_unknown: float, c_min: float, block_px: int = 256, device: str = "auto",
                 norm: tuple[np.ndarray, np.ndarray] | None = None, engine=None, store: dict | None = None) -> None:
        from geonav.core.lazy import LazyCost
        from geonav.pipeline.classify import BlockEngine, plan_tasks
        from geonav.pipeline.lazy_route import model_cost_floor

        if engine is None or engine.bundle is not bundle or engine.geometry.mode != "dense":
            engine = BlockEngine(bundle, mode="dense", device=device)
        if norm is not None:
            engine.normalise_as(*norm)
        self.engine, self.bundle = engine, bundle
        self.pixels, self.valid = pixels, valid
        self.weights, self.c_unknown, self.c_min = np.asarray(weights), float(c_unknown), float(c_min)
        T = engine.geometry.tile_px
        self.block_px = bs = -(-int(block_px) // T) * T
        out, self.tasks = plan_tasks(grid, engine.geometry, block_px=bs, image_path="<memory>",
                                     bands=tuple(bundle.bands))
        self._nbw = -(-out.width // bs)
        self.floor = model_cost_floor(bundle, self.weights, self.c_unknown, self.c_min)
        self.probs = np.full((bundle.n_classes, out.height, out.width), np.nan, np.float32)
        self.blocks_computed = 0
        self.blocks_loaded = 0
        self.classify_s = 0.0
        self.store = store if store is not None else {}
        self.lazy = LazyCost(out.shape, block_px=bs, floor=self.floor, classify=self._classify)

    def _classify(self, windows) -> list[np.ndarray]:
        import time
        t0 = time.perf_counter()
        bs = self.block_px
        todo = [self.tasks[(w.row_off // bs) * self._nbw + w.col_off // bs] for w in windows]
        probs_of = {i: self.store[t.index] for i, t in enumerate(todo) if t.index in self.store}
        fresh = [i for i in range(len(todo)) if i not in probs_of]
        jobs = []
        for i in fresh:
            iw = todo[i].in_window
            jobs.append((todo[i], *_read_boundless(self.pixels, self.valid, iw.row_off, iw.col_off, iw.height, iw.width)))
        for j, probs in self.engine.compute_iter(jobs):  # the round's blocks through the CNN together
            self.store[todo[fresh[j]].index] = probs_of[fresh[j]] = probs
        out = []
        for i, t in enumerate(todo):
            w, probs = t.window, probs_of[i]
            self.probs[:, w.row_off:w.row_off + w.height, w.col_off:w.col_off + w.width] = probs
            cost = cost_from_probability(probs, self.weights, self.c_unknown, self.c_min)
            out.append(np.where(np.isnan(cost), np.float32(np.inf), cost))
        self.blocks_computed += len(fresh)
        self.blocks_loaded += len(todo)
        self.classify_s += time.perf_counter() - t0
        return out

    def ensure_cells(self, rows: np.ndarray, cols: np.ndarray) -> int:
        """Classify the blocks holding these cells (those not classified yet); returns how many."""
        return self.lazy.ensure(self.lazy.blocks_of(np.asarray(rows), np.asarray(cols)))
