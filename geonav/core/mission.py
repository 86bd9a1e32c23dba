"""The simulated robot's world: true costs from truth classes, its sensor, its driving (pure numpy).

* **True cost** of a pixel of truth class ``k``: the profile's cost with probability 1 for ``k``,
  ``max(w_k + c_unknown, c_min)``; a pixel no truth class covers costs ``max(c_unknown, c_min)``
  (nothing known about it); a pixel without image data is impassable (``inf``).
* **Hazard**: a pixel whose true cost is at least the profile's ``high_cost_per_m`` ("high-cost
  ground" of the route report). A perceived hazard is impassable to the planner (a robot does not
  drive into an obstacle it sees); an unperceived one is driven over at its true cost, and counted.
* **Sensor**: the cells whose centres lie within ``sensor_m`` metres (ground distance, per-row step
  lengths at the robot's row) of the robot's cell.
* **Driving**: along a planned pixel path, step by step, until a distance in metres is covered.
"""
from __future__ import annotations

import numpy as np

from geonav.errors import InputError

__all__ = ["truth_index", "true_cost_map", "sensor_cells", "advance", "dedupe_track"]


def truth_index(masks: np.ndarray, weights: np.ndarray, background: int | None, valid: np.ndarray) -> np.ndarray:
    """Model class index per pixel from truth masks: ``(H, W)`` int16, ``-1`` where no class covers it.

    Parameters
    ----------
    masks : bool (K, H, W)
        Truth masks, already in the model's class order (a class the truth does not label: all False).
    weights : (K,)
        Profile weights; where several classes cover a pixel the dearest wins (the safe reading).
    background : int, optional
        Class of valid pixels no mask covers (the ``background`` of a dataset).
    valid : bool (H, W)
    """
    K = masks.shape[0]
    if weights.shape != (K,):
        raise InputError(f"{K} truth masks but {weights.shape[0]} weights")
    order = np.argsort(-np.asarray(weights, np.float64), kind="stable")
    idx = np.full(masks.shape[1:], -1, np.int16)
    for k in order[::-1]:  # cheapest first, so the dearest is written last
        idx[masks[k]] = k
    if background is not None:
        idx[(idx < 0) & valid] = background
    idx[~valid] = -1
    return idx


def true_cost_map(index: np.ndarray, weights: np.ndarray, c_unknown: float, c_min: float,
                  valid: np.ndarray) -> np.ndarray:
    """True cost per metre ``(H, W)`` float32 (see the module docstring); ``inf`` where not valid."""
    w = np.asarray(weights, np.float32)
    per_class = np.maximum(w + np.float32(c_unknown), np.float32(c_min))
    out = np.where(index >= 0, per_class[np.clip(index, 0, None)], np.float32(max(c_unknown, c_min)))
    out = out.astype(np.float32)
    out[~valid] = np.inf
    return out


def sensor_cells(shape: tuple[int, int], cell: tuple[int, int], radius_m: float, dx_m: np.ndarray,
                 dy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells within ``radius_m`` of ``cell`` (centre to centre), clipped to the grid: ``(rows, cols)``."""
    H, W = shape
    r, c = int(cell[0]), int(cell[1])
    dx, dy = float(dx_m[r]), float(dy_m[r])
    nr, nc = int(radius_m // dy), int(radius_m // dx)
    rr, cc = np.mgrid[max(r - nr, 0):min(r + nr + 1, H), max(c - nc, 0):min(c + nc + 1, W)]
    inside = ((rr - r) * dy) ** 2 + ((cc - c) * dx) ** 2 <= radius_m ** 2
    return rr[inside], cc[inside]


def advance(path: np.ndarray, i: int, distance_m: float, dx_m: np.ndarray, dy_m: np.ndarray) -> tuple[int, float]:
    """From index ``i`` of ``path`` (n, 2), step along it until ``distance_m`` is covered or it ends.

    Returns ``(j, metres)``: the index reached and the metres actually driven (``j > i`` unless at the end).
    """
    n = path.shape[0]
    done = 0.0
    j = i
    while j + 1 < n and done < distance_m:
        a, b = path[j], path[j + 1]
        drow, dcol = abs(int(b[0] - a[0])), abs(int(b[1] - a[1]))
        ddx = (float(dx_m[a[0]]) + float(dx_m[b[0]])) / 2 * dcol
        ddy = (float(dy_m[a[0]]) + float(dy_m[b[0]])) / 2 * drow
        done += float(np.hypot(ddx, ddy))
        j += 1
    return j, done


def dedupe_track(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop consecutive repeats of a cell (a robot standing still)."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    keep = np.ones(rows.size, bool)
    keep[1:] = (np.diff(rows) != 0) | (np.diff(cols) != 0)
    return rows[keep], cols[keep]
