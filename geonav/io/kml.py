"""KML / KMZ mission plans for Google Earth: route, waypoints, zones, and the cost map as a ground overlay.

The placemarks are written by GDAL/OGR's KML driver (one layer ``plan`` of mixed geometries; styles from
OGR feature-style strings, ``OGR_STYLE``). OGR writes no raster overlays, so the cost quicklook is added
as a KML ``GroundOverlay`` (an image with its ``LatLonBox``) into the driver's document; the
``OGR_STYLE`` bookkeeping field is removed from the balloons. GDAL's LIBKML driver is not used: with
mixed geometry types it crashed (GDAL 3.12, pyogrio 0.13).

The overlay image is the cost raster warped by GDAL to WGS 84 lon/lat (a ground overlay is a north-up
lon/lat box), at most ``max_side_px`` on its longer side, grey from black (cheapest) to white (most
expensive) like ``cost.qml``, transparent where the raster has no data.

A ``.kmz`` output is a zip holding ``doc.kml`` and ``cost.png``; a ``.kml`` output has its image beside
it (``<name>.cost.png``).
"""
from __future__ import annotations

import io
import math
import os
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from geonav.errors import InputError
from geonav.io.atomic import atomic_path

__all__ = ["KML_NS", "Placemark", "Overlay", "render_cost_overlay", "write_kml", "overlay_image_name"]

KML_NS = "http://www.opengis.net/kml/2.2"


@dataclass(frozen=True)
class Placemark:
    """One feature of the plan: a shapely geometry in lon/lat, a name, a description, an OGR style string."""

    geometry: object
    name: str
    description: str
    style: str


@dataclass(frozen=True)
class Overlay:
    """A PNG (bytes) covering ``(west, south, east, north)`` in degrees."""

    png: bytes
    west: float
    south: float
    east: float
    north: float
    name: str
    description: str
    opacity: float = 0.7


def overlay_image_name(path: str | os.PathLike) -> str:
    """The overlay image's file name: ``cost.png`` inside a KMZ, ``<stem>.cost.png`` beside a KML."""
    p = os.fspath(path)
    if p.lower().endswith(".kmz"):
        return "cost.png"
    return os.path.splitext(os.path.basename(p))[0] + ".cost.png"


def render_cost_overlay(cost_path: str | os.PathLike, *, max_side_px: int = 2048) -> Overlay:
    """The cost raster warped to lon/lat (GDAL, bilinear) as a grey PNG with transparent nodata.

    Raises
    ------
    InputError
        The raster has no valid pixel.
    """
    import rasterio
    from affine import Affine
    from PIL import Image
    from rasterio.enums import Resampling
    from rasterio.vrt import WarpedVRT
    from rasterio.warp import calculate_default_transform, transform_bounds

    from geonav.io.quicklook import colorize
    from geonav.io.rasters import open_raster

    cost_path = os.fspath(cost_path)
    with open_raster(cost_path, bands=[1]) as src:  # the georeference checks of every reader
        ds = src.dataset
        dst_crs = rasterio.crs.CRS.from_epsg(4326)
        # the box: the raster's outline in lon/lat (densified); the pixel size: GDAL's suggestion, or coarser
        west, south, east, north = transform_bounds(ds.crs, dst_crs, *ds.bounds, densify_pts=21)
        suggested, _, _ = calculate_default_transform(ds.crs, dst_crs, ds.width, ds.height, *ds.bounds)
        px = max(abs(suggested.a), abs(suggested.e), max(east - west, north - south) / float(max_side_px))
        width = max(1, int(math.ceil((east - west) / px)))
        height = max(1, int(math.ceil((north - south) / px)))
        t = Affine((east - west) / width, 0.0, west, 0.0, -(north - south) / height, north)
        nodata = ds.nodata if ds.nodata is not None else float("nan")
        with WarpedVRT(ds, crs=dst_crs, transform=t, width=width, height=height,
                       resampling=Resampling.bilinear, src_nodata=nodata, nodata=float("nan")) as vrt:
            v = vrt.read(1).astype(np.float64)
    ok = np.isfinite(v)
    if not ok.any():
        raise InputError(f"{cost_path} has no valid cost pixel to draw; check the raster")
    lo, hi = float(v[ok].min()), float(v[ok].max())
    rgb = colorize(v, vmin=lo, vmax=hi, cmap="gray", valid=ok, invalid_color=(0, 0, 0))
    rgba = np.dstack([np.moveaxis(rgb, 0, -1), np.where(ok, 255, 0).astype(np.uint8)])
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG", compress_level=6)
    desc = (f"cost per metre from {os.path.basename(cost_path)}: black {lo:.3g} (cheapest) to white {hi:.3g} "
            "(most expensive); transparent: no data")
    return Overlay(buf.getvalue(), west, south, east, north, "cost per metre", desc)


def write_kml(path: str | os.PathLike, placemarks: Sequence[Placemark], *, name: str, description: str,
              overlay: Overlay | None = None) -> list[str]:
    """Write the plan as ``.kml`` (overlay image beside it) or ``.kmz`` (image inside); returns the files written.

    Raises
    ------
    InputError
        No placemark, or an output that is neither ``.kml`` nor ``.kmz``.
    """
    import geopandas as gpd
    import pyogrio

    path = os.fspath(path)
    kmz = path.lower().endswith(".kmz")
    if not (kmz or path.lower().endswith(".kml")):
        raise InputError(f"{path}: a KML plan is written as .kml or .kmz; give -o plan.kml or plan.kmz",
                         param="output")
    if not placemarks:
        raise InputError("nothing to write into the KML: no route, waypoint or zone")
    gdf = gpd.GeoDataFrame({"Name": [p.name for p in placemarks], "Description": [p.description for p in placemarks],
                            "OGR_STYLE": [p.style for p in placemarks]},
                           geometry=[p.geometry for p in placemarks], crs="EPSG:4326")
    buf = io.BytesIO()
    pyogrio.write_dataframe(gdf, buf, layer="plan", driver="KML")
    image = overlay_image_name(path)
    doc = _finish(buf.getvalue(), name=name, description=description, overlay=overlay, href=image)
    written = [path]
    if kmz:
        with atomic_path(path) as tmp:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
                zf.writestr("doc.kml", doc)  # the first entry: Google Earth opens it
                if overlay is not None:
                    zf.writestr(image, overlay.png)
        return written
    if overlay is not None:
        img_path = os.path.join(os.path.dirname(os.path.abspath(path)), image)
        with atomic_path(img_path) as tmp:
            with open(tmp, "wb") as f:
                f.write(overlay.png)
        written.append(img_path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(doc)
    return written


def _brush_colour(style: str) -> str | None:
    """The KML colour (``aabbggrr``) of an OGR style string's ``BRUSH(fc:#RRGGBB[AA])``, or None."""
    import re
    m = re.search(r"BRUSH\([^)]*fc:#([0-9A-Fa-f]{6})([0-9A-Fa-f]{2})?", style or "")
    if not m:
        return None
    rgb, alpha = m.group(1), (m.group(2) or "ff")
    return (alpha + rgb[4:6] + rgb[2:4] + rgb[0:2]).lower()


def _finish(kml: bytes, *, name: str, description: str, overlay: Overlay | None, href: str) -> bytes:
    """OGR's KML document with a name, a description, the ground overlay, and no ``OGR_STYLE`` field."""
    ET.register_namespace("", KML_NS)
    q = lambda tag: f"{{{KML_NS}}}{tag}"  # noqa: E731
    root = ET.fromstring(kml)
    doc = root.find(q("Document"))
    if doc is None:
        raise InputError("GDAL's KML driver wrote no Document element")
    for schema in doc.findall(q("Schema")):
        for sf in schema.findall(q("SimpleField")):
            if sf.get("name") == "OGR_STYLE":
                schema.remove(sf)
        if not len(schema):
            doc.remove(schema)
    for pm in root.iter(q("Placemark")):  # OGR's KML driver writes PEN as a LineStyle but no BRUSH fill
        style_text = next((d.text or "" for d in pm.iter(q("SimpleData")) if d.get("name") == "OGR_STYLE"), "")
        fill = _brush_colour(style_text)
        poly = pm.find(f"{q('Style')}/{q('PolyStyle')}")
        if fill is not None and poly is not None:
            for child in list(poly):
                poly.remove(child)
            ET.SubElement(poly, q("color")).text = fill
            ET.SubElement(poly, q("fill")).text = "1"
            ET.SubElement(poly, q("outline")).text = "1"
        for line in pm.iter(q("LineString")):  # follow the ground between vertices
            if line.find(q("tessellate")) is None:
                line.insert(0, ET.Element(q("tessellate")))
                line[0].text = "1"
    for parent in list(root.iter()):
        for ext in parent.findall(q("ExtendedData")):
            for sd in ext.iter(q("SchemaData")):
                for d in sd.findall(q("SimpleData")):
                    if d.get("name") == "OGR_STYLE":
                        sd.remove(d)
            if not any(len(sd) for sd in ext.iter(q("SchemaData"))):
                parent.remove(ext)
    head = [ET.Element(q("name")), ET.Element(q("description"))]
    head[0].text, head[1].text = name, description
    for k, el in enumerate(head):
        doc.insert(k, el)
    if overlay is not None:
        go = ET.Element(q("GroundOverlay"))
        ET.SubElement(go, q("name")).text = overlay.name
        ET.SubElement(go, q("description")).text = overlay.description
        alpha = max(0, min(255, int(round(overlay.opacity * 255))))
        ET.SubElement(go, q("color")).text = f"{alpha:02x}ffffff"  # KML colours are aabbggrr
        ET.SubElement(go, q("drawOrder")).text = "0"
        icon = ET.SubElement(go, q("Icon"))
        ET.SubElement(icon, q("href")).text = href
        box = ET.SubElement(go, q("LatLonBox"))
        for tag, v in (("north", overlay.north), ("south", overlay.south), ("east", overlay.east),
                       ("west", overlay.west)):
            ET.SubElement(box, q(tag)).text = repr(float(v))
        folder_at = next((i for i, el in enumerate(doc) if el.tag == q("Folder")), len(doc))
        doc.insert(folder_at, go)  # before the placemarks: drawn under them
    ET.indent(root, space=" ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"
