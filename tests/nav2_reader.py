"""A reader of ROS map YAML + image pairs written from the map_server documentation, not from lrnav-geo.

The rules, as documented for map_server (wiki.ros.org/map_server, "Map format"; docs.nav2.org, map server
configuration) and as nav2_map_server ``map_io.cpp`` ``loadMapFromFile`` applies them:

* the YAML names ``image`` (relative to the YAML's folder), ``resolution`` (m/pixel), ``origin``
  ``[x, y, yaw]`` (the pose of the lower-left pixel), ``negate``, ``occupied_thresh``, ``free_thresh`` and
  optionally ``mode`` (trinary by default);
* a pixel value ``x`` (colour channels averaged) becomes ``p = (255 - x) / 255`` (``x / 255`` when negate);
* trinary: ``p > occupied_thresh`` -> 100, ``p < free_thresh`` -> 0, else -1 (the current Nav2 loader
  uses ``>=`` and ``<=``: both are applied and must agree);
* scale: any transparency -> -1; else as trinary, with in-between values
  ``rint((p - free) / (occupied - free) * 100)``;
* the image's first row is the map's top: OccupancyGrid row ``j`` (from the bottom) is image row
  ``height - 1 - j``; cell ``(i, j)`` covers ``origin + [i, i + 1) * resolution`` by ``[j, j + 1)``.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import yaml
from PIL import Image


@dataclass
class OccupancyGrid:
    """``data[j, i]``: row ``j`` counted from the bottom (as ``nav_msgs/OccupancyGrid``), values -1, 0..100."""

    data: np.ndarray
    resolution: float
    origin: tuple[float, float, float]
    yaml: dict

    @property
    def height(self) -> int:
        return self.data.shape[0]

    @property
    def width(self) -> int:
        return self.data.shape[1]

    def cell(self, x, y):
        """``(i, j)`` of frame points, ``None``-safe: outside cells come back as -1 indices."""
        ox, oy, _ = self.origin
        i = np.floor((np.asarray(x, float) - ox) / self.resolution).astype(int)
        j = np.floor((np.asarray(y, float) - oy) / self.resolution).astype(int)
        inside = (i >= 0) & (i < self.width) & (j >= 0) & (j < self.height)
        return np.where(inside, i, -1), np.where(inside, j, -1)

    def value_at(self, x, y) -> np.ndarray:
        i, j = self.cell(x, y)
        if np.any(i < 0):
            raise AssertionError("a point lies outside the map")
        return self.data[j, i]


def read_pgm(path) -> np.ndarray:
    """An 8-bit binary PGM (P5), header comments allowed (netpbm's format description)."""
    raw = open(path, "rb").read()
    tokens, pos = [], 0
    while len(tokens) < 4:
        while raw[pos:pos + 1].isspace():
            pos += 1
        if raw[pos:pos + 1] == b"#":
            pos = raw.index(b"\n", pos) + 1
            continue
        end = pos
        while not raw[end:end + 1].isspace():
            end += 1
        tokens.append(raw[pos:end])
        pos = end
    magic, w, h, maxval = tokens[0], int(tokens[1]), int(tokens[2]), int(tokens[3])
    assert magic == b"P5" and maxval == 255, (magic, maxval)
    pos += 1  # exactly one whitespace character after maxval
    data = np.frombuffer(raw, dtype=np.uint8, count=w * h, offset=pos).reshape(h, w)
    assert len(raw) == pos + w * h, "trailing bytes after the raster"
    return data


def load_map(yaml_path) -> OccupancyGrid:
    """Read a map YAML and its image into an OccupancyGrid by the documented rules."""
    with open(yaml_path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        assert key in doc, f"map YAML lacks the required key {key!r}"
    image = doc["image"] if os.path.isabs(doc["image"]) else os.path.join(os.path.dirname(yaml_path), doc["image"])
    mode = doc.get("mode", "trinary")
    if image.lower().endswith(".pgm"):
        grey, alpha = read_pgm(image).astype(np.float64), None
    else:
        img = Image.open(image)
        bands = np.asarray(img.convert("RGBA") if img.mode in ("LA", "RGBA", "PA") else img.convert("RGB"), dtype=np.float64)
        grey = bands[..., :3].mean(axis=2)
        alpha = bands[..., 3] if bands.shape[-1] == 4 else None
    p = grey / 255.0 if doc["negate"] else (255.0 - grey) / 255.0
    occ_t, free_t = float(doc["occupied_thresh"]), float(doc["free_thresh"])
    results = []
    for strict in (True, False):  # the documented (ROS 1 / older Nav2) and the current Nav2 comparisons
        occupied = p > occ_t if strict else p >= occ_t
        free = p < free_t if strict else p <= free_t
        out = np.full(p.shape, -1, dtype=np.int16)
        if mode == "trinary":
            out[occupied] = 100
            out[free & ~occupied] = 0
        elif mode == "scale":
            out[occupied] = 100
            out[free & ~occupied] = 0
            mid = ~occupied & ~free
            out[mid] = np.rint((p[mid] - free_t) / (occ_t - free_t) * 100.0)
            if alpha is not None:
                out[alpha < 255] = -1
        elif mode == "raw":
            v = np.rint(grey)
            out = np.where((v >= 0) & (v <= 100), v, -1).astype(np.int16)
        else:
            raise AssertionError(f"unknown mode {mode!r}")
        results.append(out)
    assert np.array_equal(results[0], results[1]), "the strict and inclusive threshold rules disagree"
    origin = tuple(float(v) for v in doc["origin"])
    assert len(origin) == 3 and math.isfinite(float(doc["resolution"]))
    return OccupancyGrid(results[0][::-1].astype(np.int8), float(doc["resolution"]), origin, doc)
