"""``OUTDIR/tiles.gpkg``: a GeoPackage index of a batch's tiles, written with OGR (through pyogrio).

One polygon per input tile, its footprint, with the fields GDAL's ``gdaltindex`` writes (``location``:
the input file) and what the batch knows of it: ``name`` (its outputs are ``tiles/<name>.probs.tif``
and ``.cost.tif``), ``grp`` (its mosaic), ``status`` (``ok``, ``failed``, ``pending``: not finished
yet, ``skipped``: owns no output pixel), ``seconds``, ``error``, and the relative paths of its two
outputs. QGIS opens it as a vector layer (colour it by ``status`` to see what is left); a tile GDAL
cannot open has no footprint (an empty geometry) but is listed.

Footprints are in the tiles' CRS when every group shares one; otherwise they are reprojected to
EPSG:4326 (corners densified) and the field ``src_srs`` names each tile's own CRS, as
``gdaltindex -t_srs EPSG:4326 -src_srs_name src_srs`` does.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["TileRow", "write_tile_index"]


@dataclass(frozen=True)
class TileRow:
    """One row of the index: footprint corners in ``crs_wkt`` (``(left, bottom, right, top)``, or None)."""

    name: str
    location: str
    group: str
    bounds: tuple[float, float, float, float] | None
    crs_wkt: str | None
    status: str
    seconds: float | None = None
    error: str = ""
    probs: str = ""
    cost: str = ""


def _ring(b, n: int = 8) -> np.ndarray:
    """A closed ring along the rectangle ``b`` with ``n`` points per side (densified for reprojection)."""
    x0, y0, x1, y1 = b
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0), [x0]])
    ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t, [y0]])
    return np.stack([xs, ys], axis=1)


def write_tile_index(path: str | os.PathLike, rows: Sequence[TileRow]) -> str:
    """Write the GeoPackage atomically (layer ``tiles``); returns its path.

    Raises
    ------
    OutputError
        The file cannot be written (disk full, read-only folder).
    """
    import pyogrio.raw
    import shapely
    from pyproj import CRS, Transformer

    from geonav.io.atomic import atomic_path

    path = os.fspath(path)
    wkts = {r.crs_wkt for r in rows if r.crs_wkt is not None}
    crs_objs = {w: CRS.from_user_input(w) for w in wkts}
    distinct: list[CRS] = []
    for c in crs_objs.values():
        if not any(c == d for d in distinct):
            distinct.append(c)
    one = len(distinct) <= 1
    target = distinct[0] if one and distinct else CRS.from_epsg(4326)
    transformers = {w: Transformer.from_crs(c, target, always_xy=True) for w, c in crs_objs.items()
                    if not one}
    geoms = []
    for r in rows:
        if r.bounds is None or r.crs_wkt is None:
            geoms.append(None)
            continue
        if one:
            x0, y0, x1, y1 = r.bounds
            geoms.append(shapely.box(x0, y0, x1, y1))
        else:
            ring = _ring(r.bounds)
            x, y = transformers[r.crs_wkt].transform(ring[:, 0], ring[:, 1])
            geoms.append(shapely.Polygon(np.stack([x, y], axis=1)))
    wkb = np.array([None if g is None else shapely.to_wkb(g) for g in geoms], dtype=object)
    fields = ["location", "name", "grp", "status", "seconds", "error", "probs", "cost"]
    data = [np.array([r.location for r in rows], dtype=object), np.array([r.name for r in rows], dtype=object),
            np.array([r.group for r in rows], dtype=object), np.array([r.status for r in rows], dtype=object),
            np.array([np.nan if r.seconds is None else float(r.seconds) for r in rows], dtype=np.float64),
            np.array([r.error for r in rows], dtype=object), np.array([r.probs for r in rows], dtype=object),
            np.array([r.cost for r in rows], dtype=object)]
    if not one:
        fields.append("src_srs")
        data.append(np.array([_srs_name(crs_objs[r.crs_wkt]) if r.crs_wkt else "" for r in rows], dtype=object))
    with atomic_path(path) as tmp:
        pyogrio.raw.write(tmp, wkb, data, fields, layer="tiles", driver="GPKG", geometry_type="Polygon",
                          crs=target.to_wkt(), nan_as_null=True, layer_options={"SPATIAL_INDEX": "YES"})
    return path


def _srs_name(crs) -> str:
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.to_wkt()
