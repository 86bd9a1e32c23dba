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
