"""A QGIS style (``.qml``) and a quicklook PNG beside a cost raster.

QGIS loads ``cost.qml`` automatically when ``cost.tif`` is added to a project. The style is a
single-band pseudocolour ramp from black (cheap) to white (expensive) between the raster's minimum and
maximum cost, as in the thesis's cost-map figures; nodata stays transparent.
"""
from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import numpy as np

from geonav.errors import InputError

__all__ = ["cost_qml", "write_cost_qml", "write_cost_quicklook"]

#: nodata colour of the quicklook (a blue no cost ramp uses)
NODATA_RGB = (40, 70, 140)


def cost_qml(vmin: float, vmax: float, *, band: int = 1, steps: int = 5) -> str:
    """The text of a QGIS raster style: black at ``vmin`` to white at ``vmax`` (cost per metre)."""
    if not (np.isfinite(vmin) and np.isfinite(vmax)):
        raise InputError(f"cost range {vmin}..{vmax} is not finite; the cost raster has no valid pixel")
    if vmax <= vmin:
        vmax = vmin + 1.0
    items = []
    for i in range(steps):
        f = i / (steps - 1)
        v = vmin + f * (vmax - vmin)
        g = round(255 * f)
        label = f"{v:.4g}" + (" (cheap)" if i == 0 else " (expensive)" if i == steps - 1 else "")
        items.append(f'          <item alpha="255" value="{v:.6g}" label={quoteattr(label)} '
                     f'color="#{g:02x}{g:02x}{g:02x}"/>')
    lo, hi = f"{vmin:.6g}", f"{vmax:.6g}"
    return "\n".join([
        "<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>",
        '<qgis version="3.28.0" styleCategories="AllStyleCategories">',
        "  <pipe>",
        f'    <rasterrenderer type="singlebandpseudocolor" band="{band}" opacity="1" alphaBand="-1" '
        f'classificationMin="{lo}" classificationMax="{hi}" nodataColor="">',
        "      <rasterTransparency/>",
        "      <minMaxOrigin><limits>None</limits><extent>WholeRaster</extent>"
        "<statAccuracy>Estimated</statAccuracy><cumulativeCutLower>0.02</cumulativeCutLower>"
        "<cumulativeCutUpper>0.98</cumulativeCutUpper><stdDevFactor>2</stdDevFactor></minMaxOrigin>",
        "      <rastershader>",
        f'        <colorrampshader colorRampType="INTERPOLATED" classificationMode="1" clip="0" '
        f'minimumValue="{lo}" maximumValue="{hi}" labelPrecision="4">',
        '          <colorramp type="gradient" name="[source]">',
        '            <Option type="Map">',
        '              <Option type="QString" name="color1" value="0,0,0,255"/>',
        '              <Option type="QString" name="color2" value="255,255,255,255"/>',
        '              <Option type="QString" name="discrete" value="0"/>',
        '              <Option type="QString" name="rampType" value="gradient"/>',
        "            </Option>",
        "          </colorramp>",
        *items,
        "        </colorrampshader>",
        "      </rastershader>",
        "    </rasterrenderer>",
        '    <brightnesscontrast brightness="0" contrast="0" gamma="1"/>',
        '    <huesaturation saturation="0" grayscaleMode="0" colorizeOn="0"/>',
        '    <rasterresampler maxOversampling="2"/>',
        "  </pipe>",
        "  <blendMode>0</blendMode>",
        "</qgis>",
        ""])


def write_cost_qml(cost_path: str | os.PathLike, *, vmin: float, vmax: float) -> str:
    """Write ``<cost basename>.qml`` beside the cost raster (atomically); returns its path."""
    from geonav.io.atomic import atomic_path
    path = os.path.splitext(os.fspath(cost_path))[0] + ".qml"
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(cost_qml(vmin, vmax))
    return path


def write_cost_quicklook(cost_path: str | os.PathLike, *, vmin: float, vmax: float,
                         max_side_px: int = 1024) -> str:
    """Write ``<cost basename>.png``: grey ramp (black = cheap, white = expensive), nodata blue.

    Reads a decimated view through the raster's overviews, so memory does not grow with the scene.
    """
    import rasterio
    from rasterio.enums import Resampling

    from geonav.io.quicklook import save_quicklook

    cost_path = os.fspath(cost_path)
    with rasterio.open(cost_path) as ds:
        step = max(1, -(-max(ds.height, ds.width) // max_side_px))
        shape = (max(1, ds.height // step), max(1, ds.width // step))
        cost = ds.read(1, out_shape=shape, resampling=Resampling.nearest, masked=True).filled(np.nan)
    span = vmax - vmin if vmax > vmin else 1.0
    nan = ~np.isfinite(cost)
    g = np.rint(np.clip((np.where(nan, vmin, cost) - vmin) / span, 0, 1) * 255).astype(np.uint8)
    rgb = np.repeat(g[None], 3, axis=0)
    for i, c in enumerate(NODATA_RGB):
        rgb[i][nan] = c
    path = os.path.splitext(cost_path)[0] + ".png"
    save_quicklook(path, rgb, title=f"cost per metre: black {vmin:.3g} (cheap) .. white {vmax:.3g} (expensive)")
    return path
