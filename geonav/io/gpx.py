"""GPX 1.1 route files for handheld GPS receivers: waypoints (``wpt``) and one route (``rte``), no elevation.

Written with the standard library's XML writer rather than OGR's GPX driver: the driver writes one layer
(waypoints *or* routes) per file it creates and cannot reopen a GPX file to add the other, so a file with
both needs a writer of its own. The element order is the GPX 1.1 schema's (``metadata``, ``wpt``*,
``rte``*), coordinates are WGS 84 degrees with 9 decimals (0.1 mm), and the tests read every file back
with GDAL's GPX driver (the ``waypoints``, ``routes`` and ``route_points`` layers).
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from typing import Sequence

import numpy as np

from geonav.errors import InputError
from geonav.io.atomic import atomic_path

__all__ = ["write_gpx", "GPX_NS"]

GPX_NS = "http://www.topografix.com/GPX/1/1"
_XSI = "http://www.w3.org/2001/XMLSchema-instance"


def _deg(v: float) -> str:
    return f"{float(v):.9f}".rstrip("0").rstrip(".")


def write_gpx(path: str | os.PathLike, *, waypoints: Sequence[tuple[float, float, str, str]],
              route_lonlat: np.ndarray, route_name: str, route_desc: str, name: str, desc: str,
              creator: str) -> None:
    """Write a GPX 1.1 file with waypoints and one route (atomic).

    Parameters
    ----------
    waypoints : sequence of (lon, lat, name, desc)
    route_lonlat : ndarray, shape (n, 2)
        The route's points, in order (``rtept``).
    route_name, route_desc : str
        The route's ``name`` and ``desc``.
    name, desc : str
        The file's ``metadata`` name and description.
    creator : str
        The ``creator`` attribute (the program).
    """
    pts = np.asarray(route_lonlat, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 1 or not np.all(np.isfinite(pts)):
        raise InputError("a GPX route needs at least one finite point")
    ET.register_namespace("", GPX_NS)
    ET.register_namespace("xsi", _XSI)
    q = lambda tag: f"{{{GPX_NS}}}{tag}"  # noqa: E731
    root = ET.Element(q("gpx"), {"version": "1.1", "creator": creator,
                                 f"{{{_XSI}}}schemaLocation": f"{GPX_NS} http://www.topografix.com/GPX/1/1/gpx.xsd"})
    meta = ET.SubElement(root, q("metadata"))
    ET.SubElement(meta, q("name")).text = name
    ET.SubElement(meta, q("desc")).text = desc
    allpts = np.vstack([pts] + [np.array([[w[0], w[1]]]) for w in waypoints])
    ET.SubElement(meta, q("bounds"), {"minlat": _deg(allpts[:, 1].min()), "minlon": _deg(allpts[:, 0].min()),
                                      "maxlat": _deg(allpts[:, 1].max()), "maxlon": _deg(allpts[:, 0].max())})
    for lon, lat, wname, wdesc in waypoints:
        wpt = ET.SubElement(root, q("wpt"), {"lat": _deg(lat), "lon": _deg(lon)})
        ET.SubElement(wpt, q("name")).text = wname
        ET.SubElement(wpt, q("desc")).text = wdesc
    rte = ET.SubElement(root, q("rte"))
    ET.SubElement(rte, q("name")).text = route_name
    ET.SubElement(rte, q("desc")).text = route_desc
    for lon, lat in pts:
        ET.SubElement(rte, q("rtept"), {"lat": _deg(lat), "lon": _deg(lon)})
    ET.indent(root, space="  ")
    data = ET.tostring(root, encoding="utf-8", xml_declaration=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data + b"\n")
