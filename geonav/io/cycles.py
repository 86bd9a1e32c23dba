"""Outputs of ``simulate``: driven tracks (GeoJSON), the per-cycle table (CSV + JSON), the mission figure."""
from __future__ import annotations

import csv
import os
from typing import Mapping, Sequence

import numpy as np
from pyproj import CRS, Transformer

from geonav.grid import RasterGrid
from geonav.io.reports import json_safe, write_json
from geonav.io.atomic import atomic_path

__all__ = ["write_tracks", "write_cycle_table", "write_mission_figure", "TRACK_COLORS"]

TRACK_COLORS = {"oracle": (40, 200, 40), "static": (255, 150, 0), "perceive_only": (200, 0, 200),
                "update": (0, 120, 255)}


def write_tracks(path: str | os.PathLike, grid: RasterGrid, tracks: Mapping[str, tuple[np.ndarray, np.ndarray]],
                 properties: Mapping[str, dict]) -> None:
    """One LineString per drive through its pixel centres, EPSG:4326 lon/lat (RFC 7946), atomic."""
    to_ll = Transformer.from_crs(grid.crs, CRS.from_epsg(4326), always_xy=True)
    feats = []
    for mode, (rows, cols) in tracks.items():
        x, y = grid.xy(rows, cols)
        lon, lat = to_ll.transform(x, y)
        coords = [[round(float(a), 9), round(float(b), 9)] for a, b in zip(np.atleast_1d(lon), np.atleast_1d(lat))]
        if len(coords) == 1:
            coords = coords * 2
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                      "properties": dict(properties.get(mode, {"mode": mode}))})
    write_json(path, {"type": "FeatureCollection", "features": feats})


def _flat(row: dict) -> dict:
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                if isinstance(v2, dict):
                    for k3, v3 in v2.items():
                        out[f"{k}_{k2}_{k3}"] = v3
                else:
                    out[f"{k}_{k2}"] = v2
        elif isinstance(v, list):
            out[k] = "; ".join(map(str, v))
        else:
            out[k] = v
    return out


def write_cycle_table(csv_path: str | os.PathLike, json_path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """The per-cycle table as CSV (nested keys flattened with ``_``) and as JSON (as is), atomic."""
    flat = [_flat(json_safe(r)) for r in rows]
    keys: list[str] = []
    for r in flat:
        keys += [k for k in r if k not in keys]
    with atomic_path(csv_path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            for r in flat:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})
    write_json(json_path, {"cycles": list(rows)})


def write_mission_figure(path: str | os.PathLike, pixels: np.ndarray, valid: np.ndarray, hazard: np.ndarray,
                         perceived: np.ndarray | None, tracks: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         waypoints: Sequence[tuple[int, int]], *, title: str = "") -> None:
    """PNG: the image, truth hazards (red), the ground the updating robot perceived (cyan), the tracks."""
    from geonav.io.quicklook import save_quicklook, stretch_to_uint8
    rgb = stretch_to_uint8(pixels[:3] if pixels.shape[0] >= 3 else np.repeat(pixels[:1], 3, axis=0), valid)
    overlays = [(hazard, (230, 30, 30), 0.45)]
    if perceived is not None:
        overlays.append((perceived, (0, 220, 220), 0.25))
    lines = [(np.asarray(r), np.asarray(c), TRACK_COLORS.get(m, (255, 255, 255)), 2) for m, (r, c) in tracks.items()]
    legend = [("hazard (truth)", (230, 30, 30)), ("perceived", (0, 220, 220))] + \
        [(m, TRACK_COLORS.get(m, (255, 255, 255))) for m in tracks]
    save_quicklook(path, rgb, overlays, points=[(float(r), float(c)) for r, c in waypoints], lines=lines,
                   legend=legend, title=title, invalid=~valid)
