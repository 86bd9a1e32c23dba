"""ROS 2 Nav2 files: map YAML + PGM/PNG (map_server, keepout filter masks), waypoints YAML, frame.json.

Written by hand, not through a YAML library, so that every key, number and comment is exactly what the
Nav2 map_server (nav2_map_server ``map_io.cpp`` ``loadMapYaml``) and the Nav2 RViz panel's *Load WayPoints*
(nav2_rviz_plugins ``nav2_panel.cpp`` ``handleGoalLoader``) read. Every file is written atomically.

* ``map.yaml``: ``image``, ``mode``, ``resolution``, ``origin [x, y, yaw]`` (the lower-left corner of
  the lower-left pixel), ``negate``, ``occupied_thresh``, ``free_thresh``.
* ``map.pgm``: binary PGM (``P5``, maxval 255), first row = the map's top (north) row, as map_server
  expects (it flips the image so that OccupancyGrid row 0 is the bottom one).
* ``map.png`` (scale mode): 8-bit grey + alpha; alpha 0 marks unknown cells.
* ``waypoints.yaml``: ``waypoints: {waypoint0: {pose: [x, y, z], orientation: [w, x, y, z]}, ...}`` -- the
  RViz panel's format, quaternion **w first** -- with ``yaw`` and ``name`` beside (ignored by the panel), and
  ``path: {spacing_m, poses: [[x, y, yaw], ...]}``.
"""
from __future__ import annotations

import json
import math
import os
from typing import Sequence

import numpy as np

from geonav.errors import InputError
from geonav.io.atomic import atomic_path

__all__ = ["write_map_yaml", "write_pgm", "write_png_grey_alpha", "write_waypoints_yaml", "write_frame_json",
           "read_frame_json", "remove_stale"]


def _num(v: float) -> str:
    """A float in plain decimal notation, read back exactly by YAML 1.1 (PyYAML) and 1.2 (yaml-cpp) parsers
    alike: no exponent (YAML 1.1 reads ``9e-06`` as text), always a decimal point."""
    v = float(v)
    if not math.isfinite(v):
        raise InputError(f"cannot write {v!r} into a Nav2 YAML file")
    if v == 0:
        return "0.0"
    text = repr(v)
    if "e" in text or "E" in text:
        text = f"{v:.20f}".rstrip("0")
    return text if "." in text else text + ".0"


def _comment(lines: Sequence[str]) -> str:
    return "".join(f"# {line}\n" for line in lines)


def write_map_yaml(path: str | os.PathLike, *, image: str, mode: str, resolution_m: float,
                   origin: tuple[float, float, float], occupied_thresh: float, free_thresh: float,
                   negate: int = 0, comments: Sequence[str] = ()) -> None:
    """Write a map_server map YAML (``image`` relative to the YAML's folder)."""
    if "/" in image or "\\" in image:
        raise InputError(f"map image {image!r} must be a file name beside the YAML")
    text = (_comment(comments)
            + f"image: {image}\n"
            + f"mode: {mode}\n"
            + f"resolution: {_num(resolution_m)}\n"
            + f"origin: [{_num(origin[0])}, {_num(origin[1])}, {_num(origin[2])}]\n"
            + f"negate: {int(negate)}\n"
            + f"occupied_thresh: {_num(occupied_thresh)}\n"
            + f"free_thresh: {_num(free_thresh)}\n")
    _write_text(path, text)


def write_pgm(path: str | os.PathLike, grey: np.ndarray, *, comment: str | None = None) -> None:
    """Write an 8-bit binary PGM (``P5``); row 0 of ``grey`` is the image's top row.

    Parameters
    ----------
    grey : ndarray of uint8, shape (H, W)
    comment : str, optional
        One header comment line (``# ...``), as map_saver writes its ``# CREATOR`` line.
    """
    g = np.ascontiguousarray(grey, dtype=np.uint8)
    if g.ndim != 2:
        raise InputError(f"a PGM needs an (H, W) image, got shape {g.shape}")
    h, w = g.shape
    head = b"P5\n" + (f"# {comment}\n".encode("ascii", "replace") if comment else b"") + f"{w} {h}\n255\n".encode()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(memoryview(g).cast("B"))  # the array's own bytes, no copy


def write_png_grey_alpha(path: str | os.PathLike, grey: np.ndarray, alpha: np.ndarray) -> None:
    """Write an 8-bit grey + alpha PNG (row 0 = top)."""
    from PIL import Image
    g = np.asarray(grey, dtype=np.uint8)
    a = np.asarray(alpha, dtype=np.uint8)
    if g.shape != a.shape or g.ndim != 2:
        raise InputError(f"grey {g.shape} and alpha {a.shape} must be one (H, W) shape")
    img = Image.fromarray(np.dstack([g, a]), "LA")
    with atomic_path(path) as tmp:
        img.save(tmp, format="PNG", compress_level=6)


def write_waypoints_yaml(path: str | os.PathLike, *, waypoints: Sequence[tuple[str, float, float, float]],
                         poses: np.ndarray | None, spacing_m: float | None, comments: Sequence[str] = (),
                         frame_id: str = "map") -> None:
    """Write the route's waypoints (Nav2 RViz panel format) and its decimated path.

    Parameters
    ----------
    waypoints : sequence of (name, x, y, yaw)
        In the map frame (metres, radians counter-clockwise from +x).
    poses : ndarray, shape (n, 3), optional
        ``(x, y, yaw)`` along the path.
    spacing_m : float, optional
        Recorded with the path.
    """
    lines = [_comment(comments), f"frame_id: {frame_id}\n", "waypoints:\n"]
    for k, (name, x, y, yaw) in enumerate(waypoints):
        x, y, yaw = round(float(x), 4), round(float(y), 4), round(float(yaw), 6)  # 0.1 mm, 1e-6 rad
        w, qx, qy, qz = round(math.cos(yaw / 2.0), 9), 0.0, 0.0, round(math.sin(yaw / 2.0), 9)
        lines.append(f"  waypoint{k}:\n"
                     f"    pose: [{_num(x)}, {_num(y)}, 0.0]\n"
                     f"    orientation: [{_num(w)}, {_num(qx)}, {_num(qy)}, {_num(qz)}]\n"
                     f"    yaw: {_num(yaw)}\n"
                     f"    name: {json.dumps(str(name))}\n")
    if poses is not None:
        p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        lines.append("path:\n")
        if spacing_m is not None:
            lines.append(f"  spacing_m: {_num(spacing_m)}\n")
        lines.append("  poses:\n" if len(p) else "  poses: []\n")
        lines += [f"    - [{_num(round(x, 4))}, {_num(round(y, 4))}, {_num(round(yaw, 6))}]\n" for x, y, yaw in p]
    _write_text(path, "".join(lines))


def write_frame_json(path: str | os.PathLike, frame: dict) -> None:
    """Write ``frame.json`` (strict JSON, atomic)."""
    from geonav.io.reports import write_json
    write_json(path, frame)


def read_frame_json(path: str | os.PathLike) -> dict:
    """Read a ``frame.json`` written by :func:`write_frame_json`."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a frame.json ({type(exc).__name__}); export the map again") from None


def _write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)


def remove_stale(paths: Sequence[str | os.PathLike]) -> list[str]:
    """Remove files an earlier export left that this one does not write (a keepout mask of zones no longer
    given, the other mode's map image), so that a folder never mixes two exports; returns those removed."""
    removed = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isfile(p):
            os.remove(p)
            removed.append(p)
    return removed
