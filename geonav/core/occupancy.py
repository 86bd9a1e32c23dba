"""Cost per metre -> occupancy, and occupancy -> the grey pixels ROS 2 Nav2's map_server reads (pure numpy).

The rule (docs/guide-export.md, "From cost to occupancy"), with ``F`` = ``free_cost`` and ``O`` =
``occupied_cost`` in cost per metre, ``F <= O``:

* **occupied** (100): ``cost >= O``, ``inf`` (impassable for the router), exclusion zones and the
  outside of safety zones;
* **unknown** (-1): nodata / NaN;
* ``mode="trinary"``: **free** (0) where ``cost < F``, **unknown** where ``F <= cost < O``;
* ``mode="scale"``: 0 where ``cost < F``, else ``round(100 * (cost - F) / (O - F))`` clipped to
  ``0..98``. 99 is never written: Nav2's static layer reads an occupancy of 99 as its
  ``inscribed_obstacle_cost_value`` (an obstacle for the robot's centre), nav2_costmap_2d
  ``static_layer.cpp`` ``interpretValue``.

Occupancy values are those of a ``nav_msgs/OccupancyGrid``: -1 unknown, 0 free .. 100 occupied.

Pixels (``negate: 0``; map_server computes ``p = (255 - v) / 255`` and compares it with the thresholds,
nav2_map_server ``map_io.cpp`` ``loadMapFromFile``):

* trinary: 254 free, 0 occupied, 205 unknown with ``occupied_thresh 0.65``, ``free_thresh 0.196`` --
  the values and fixed thresholds Nav2's own map_saver writes for trinary maps (``tryWriteMapToFile``),
  so ``p`` is 0.0039, 1.0 and 0.1961: none lies on a threshold, and the old loader (``occ < free_thresh``,
  ``occupied_thresh < occ``) and the current one (``<=``, ``>=``) read the same cells;
* scale: grey ``v = round(255 * (100 - o) / 100)``, alpha 0 for unknown (a PNG: a PGM has no alpha, and
  map_server marks a cell unknown in scale mode only through transparency), with ``free_thresh 0.0`` and
  ``occupied_thresh 1.0``: map_server's ``rint((p - 0) / (1 - 0) * 100)`` gives ``o`` back exactly (the
  8-bit rounding moves ``100 p`` by at most 0.2), and both loaders agree at ``p = 0`` and ``p = 1``.

>>> import numpy as np
>>> rule = OccupancyRule(mode="trinary", free_cost=45.0, occupied_cost=45.0)
>>> occupancy_from_cost(np.array([[5.0, 44.9, 45.0, np.nan, np.inf]], np.float32), rule).tolist()
[[0, 0, 100, -1, 100]]
>>> grey, alpha = pixels_from_occupancy(np.array([[0, 100, -1]], np.int8), "trinary")
>>> grey.tolist(), alpha
([[254, 0, 205]], None)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from geonav.errors import InputError

__all__ = ["MODES", "OccupancyRule", "occupancy_from_cost", "pixels_from_occupancy", "YAML_THRESHOLDS",
           "FREE", "OCCUPIED", "UNKNOWN", "SCALE_MAX_GRADED", "cheapest_cost", "SEVERITY_UNKNOWN",
           "severity_from_occupancy", "occupancy_from_severity"]

MODES = ("trinary", "scale")
FREE, OCCUPIED, UNKNOWN = 0, 100, -1
#: the highest graded occupancy written in scale mode (99 is the costmap's inscribed-obstacle value)
SCALE_MAX_GRADED = 98
#: (occupied_thresh, free_thresh) written to map.yaml per mode (see the module docstring)
YAML_THRESHOLDS = {"trinary": (0.65, 0.196), "scale": (1.0, 0.0)}
#: trinary pixel values, as Nav2's map_saver writes them
TRINARY_PIXELS = {FREE: 254, OCCUPIED: 0, UNKNOWN: 205}
#: severity byte of an unknown cell when grids are resampled: occupied (100) > unknown (99) > graded (0..98)
SEVERITY_UNKNOWN = 99


@dataclass(frozen=True)
class OccupancyRule:
    """How cost per metre becomes occupancy (see the module docstring).

    Parameters
    ----------
    mode : {"trinary", "scale"}
    free_cost : float
        Cost per metre below which a cell is free (0).
    occupied_cost : float
        Cost per metre from which a cell is occupied (100). ``free_cost <= occupied_cost``.
    """

    mode: str
    free_cost: float
    occupied_cost: float

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"`mode` {self.mode!r}; use trinary or scale", param="mode")
        for name in ("free_cost", "occupied_cost"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise InputError(f"`{name}` {v!r} must be a cost per metre > 0, e.g. `{name}` 45", param=name)
            object.__setattr__(self, name, float(v))
        if self.free_cost > self.occupied_cost:
            raise InputError(f"`free_cost` {self.free_cost:g} is above `occupied_cost` {self.occupied_cost:g}; "
                             "give a free cost at most the occupied cost", param="free_cost")
        if self.mode == "scale" and self.free_cost == self.occupied_cost:
            raise InputError(f"scale mode grades the costs between `free_cost` and `occupied_cost`, both "
                             f"{self.free_cost:g} here; give a lower `free_cost`", param="free_cost")

    def describe(self) -> str:
        """One line for the map's YAML comment and the command's report."""
        f, o = f"{self.free_cost:g}", f"{self.occupied_cost:g}"
        if self.mode == "trinary":
            mid = "" if self.free_cost == self.occupied_cost else f", unknown {f} <= cost < {o}"
            return f"free cost < {f}{mid}, occupied cost >= {o} per metre; nodata unknown; zones occupied"
        return (f"free cost < {f}, graded 0..{SCALE_MAX_GRADED} up to {o}, occupied cost >= {o} per metre; "
                "nodata unknown; zones occupied")

    def as_dict(self) -> dict:
        return {"mode": self.mode, "free_cost": self.free_cost, "occupied_cost": self.occupied_cost}


def cheapest_cost(weights: Sequence[float], c_unknown: float, c_min: float) -> float:
    """The cheapest cost per metre a profile gives: ``max(c_min, c_unknown + min(0, min_k w_k))`` (the
    cost of ground that certainly is the cheapest class, probabilities summing to 1).

    >>> cheapest_cost([30.0, -25.0], 30.0, 1.0)    # the demo profile: open ground
    5.0
    """
    w = [float(x) for x in weights] or [0.0]
    return float(max(c_min, c_unknown + min(0.0, min(w))))


def occupancy_from_cost(cost: np.ndarray, rule: OccupancyRule, *, valid: np.ndarray | None = None,
                        blocked: np.ndarray | None = None) -> np.ndarray:
    """Occupancy of each cell (``nav_msgs/OccupancyGrid`` values) from its cost per metre.

    Parameters
    ----------
    cost : ndarray, shape (H, W), float
        Cost per metre; NaN is nodata, ``inf`` impassable.
    rule : OccupancyRule
    valid : ndarray of bool, shape (H, W), optional
        False where the raster has no data (unknown), whatever ``cost`` holds.
    blocked : ndarray of bool, shape (H, W), optional
        Exclusion zones and the outside of safety zones (occupied).

    Returns
    -------
    ndarray of int8, shape (H, W)
        -1 unknown, 0 free, 1..98 graded (scale mode), 100 occupied.
    """
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise InputError(f"cost must be an (H, W) array, got shape {c.shape}")
    out = np.full(c.shape, FREE, dtype=np.int8)
    with np.errstate(invalid="ignore"):
        nodata = np.isnan(c)
        if valid is not None:
            nodata |= ~np.asarray(valid, dtype=bool)
        occupied = ~nodata & (c >= rule.occupied_cost)  # inf included
        between = ~nodata & ~occupied & (c >= rule.free_cost)
        if rule.mode == "trinary":
            out[between] = UNKNOWN
        else:
            span = rule.occupied_cost - rule.free_cost
            graded = np.rint(100.0 * (c[between] - rule.free_cost) / span)
            out[between] = np.clip(graded, 0, SCALE_MAX_GRADED).astype(np.int8)
    out[nodata] = UNKNOWN
    out[occupied] = OCCUPIED
    if blocked is not None:
        out[np.asarray(blocked, dtype=bool)] = OCCUPIED
    return out


def severity_from_occupancy(occ: np.ndarray) -> np.ndarray:
    """Occupancy as a byte that orders cells by severity: graded 0..98, unknown 99, occupied 100.

    A map cell resampled from several cost pixels takes the *most severe* of them (GDAL's ``max``): any
    occupied pixel makes it occupied, else any nodata pixel unknown, else the highest graded value.
    """
    o = np.asarray(occ, dtype=np.int16)
    return np.where(o < 0, SEVERITY_UNKNOWN, o).astype(np.uint8)


def occupancy_from_severity(sev: np.ndarray) -> np.ndarray:
    """The inverse of :func:`severity_from_occupancy`."""
    s = np.asarray(sev, dtype=np.int16)
    return np.where(s == SEVERITY_UNKNOWN, UNKNOWN, np.minimum(s, OCCUPIED)).astype(np.int8)


def pixels_from_occupancy(occ: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray | None]:
    """The image map_server reads back as ``occ`` (``negate: 0``, the thresholds of :data:`YAML_THRESHOLDS`).

    Row 0 of the image is the map's top (northern) row: map_server flips the image so that the first
    OccupancyGrid row is the bottom one.

    Returns
    -------
    grey : ndarray of uint8, shape (H, W)
    alpha : ndarray of uint8, shape (H, W), or None
        Scale mode only: 0 (transparent) for unknown cells, 255 elsewhere.
    """
    o = np.asarray(occ, dtype=np.int16)
    if mode == "trinary":
        grey = np.full(o.shape, TRINARY_PIXELS[UNKNOWN], dtype=np.uint8)
        grey[o == FREE] = TRINARY_PIXELS[FREE]
        grey[o == OCCUPIED] = TRINARY_PIXELS[OCCUPIED]
        if np.any((o > FREE) & (o < OCCUPIED)):
            raise InputError("trinary maps hold free, occupied and unknown cells only; graded occupancy needs mode scale")
        return grey, None
    if mode == "scale":
        known = o >= 0
        grey = np.where(known, np.rint(255.0 * (100 - np.clip(o, 0, 100)) / 100.0), 255).astype(np.uint8)
        alpha = np.where(known, 255, 0).astype(np.uint8)
        return grey, alpha
    raise InputError(f"`mode` {mode!r}; use trinary or scale", param="mode")
