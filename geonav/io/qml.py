"""QGIS styles (``.qml``): beside a cost raster (with a quicklook PNG) and beside a route's risk points.

QGIS loads ``cost.qml`` automatically when ``cost.tif`` is added to a project. The style is a
single-band pseudocolour ramp from black (cheap) to white (expensive) between the raster's minimum and
maximum cost, as in the thesis's cost-map figures; nodata stays transparent. A cost raster with hazard
limits (``+inf`` where a hazard class's probability reaches its limit) gets one more entry: those
pixels in red, labelled with the limits (e.g. ``impassable: building p >= 0.35``); the quicklook paints
them red too.
"""
from __future__ import annotations

import os
from xml.sax.saxutils import quoteattr

import numpy as np

from geonav.errors import InputError

__all__ = ["cost_qml", "write_cost_qml", "write_cost_quicklook", "hazard_label", "HAZARD_RGB", "risk_points_qml",
           "write_risk_points_qml"]

#: nodata colour of the quicklook (a blue no cost ramp uses)
NODATA_RGB = (40, 70, 140)
#: colour of hazard pixels (impassable: a hazard class at or above its limit)
HAZARD_RGB = (215, 25, 28)


def hazard_label(hazards: dict) -> str:
    """``impassable: building p >= 0.35, water p >= 0.5``."""
    return "impassable: " + ", ".join(f"{n} p >= {v:g}" for n, v in hazards.items())


def cost_qml(vmin: float, vmax: float, *, band: int = 1, steps: int = 5, hazards: dict | None = None) -> str:
    """The text of a QGIS raster style: black at ``vmin`` to white at ``vmax`` (cost per metre); with
    ``hazards`` (class -> limit), ``+inf`` (hazard) pixels red beyond the ramp's end."""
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
    if hazards:
        # values past the last item take its colour (clip="0"): +inf, a hazard pixel, is drawn red
        edge = vmax + max(1e-3 * (vmax - vmin), 1e-3)
        r, g, b = HAZARD_RGB
        items.append(f'          <item alpha="255" value="{edge:.6g}" label={quoteattr(hazard_label(hazards))} '
                     f'color="#{r:02x}{g:02x}{b:02x}"/>')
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


def write_cost_qml(cost_path: str | os.PathLike, *, vmin: float, vmax: float, hazards: dict | None = None) -> str:
    """Write ``<cost basename>.qml`` beside the cost raster (atomically); returns its path."""
    from geonav.io.atomic import atomic_path
    path = os.path.splitext(os.fspath(cost_path))[0] + ".qml"
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(cost_qml(vmin, vmax, hazards=hazards))
    return path


def write_cost_quicklook(cost_path: str | os.PathLike, *, vmin: float, vmax: float,
                         max_side_px: int = 1024, hazards: dict | None = None) -> str:
    """Write ``<cost basename>.png``: grey ramp (black = cheap, white = expensive), nodata blue,
    ``+inf`` (hazard) pixels red.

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
    hazard = np.isposinf(cost)
    if hazard.any():
        for i, c in enumerate(HAZARD_RGB):
            rgb[i][hazard] = c
    path = os.path.splitext(cost_path)[0] + ".png"
    title = f"cost per metre: black {vmin:.3g} (cheap) .. white {vmax:.3g} (expensive)"
    if hazards:
        title += f"; red: {hazard_label(hazards)}"
    save_quicklook(path, rgb, title=title)
    return path


#: hazard probability classes of the risk-point style: (lower, upper, colour, size in mm, label)
RISK_POINT_CLASSES = ((0.0, 0.25, "255,221,85,255", 3.0, "hazard p < 0.25"),
                      (0.25, 0.5, "253,141,60,255", 4.0, "hazard p 0.25 - 0.5"),
                      (0.5, 1.0, "215,25,28,255", 5.0, "hazard p >= 0.5"))


def risk_points_qml() -> str:
    """The text of a QGIS vector style for a risk-points layer (:func:`geonav.io.geojson.write_risk_points`):
    circles graduated on ``hazard_p`` (yellow < 0.25, orange < 0.5, red), labelled ``#rank class p``."""
    ranges, symbols = [], []
    for i, (lo, hi, colour, size, label) in enumerate(RISK_POINT_CLASSES):
        ranges.append(f'      <range render="true" symbol="{i}" lower="{lo:.6f}" upper="{hi:.6f}" '
                      f'label={quoteattr(label)}/>')
        symbols.append("\n".join([
            f'      <symbol type="marker" name="{i}" alpha="1" clip_to_extent="1" force_rhr="0">',
            '        <layer class="SimpleMarker" pass="0" locked="0" enabled="1">',
            f'          <prop k="color" v="{colour}"/>',
            '          <prop k="name" v="circle"/>',
            '          <prop k="outline_color" v="35,35,35,255"/>',
            '          <prop k="outline_style" v="solid"/>',
            '          <prop k="outline_width" v="0.4"/>',
            '          <prop k="outline_width_unit" v="MM"/>',
            f'          <prop k="size" v="{size:g}"/>',
            '          <prop k="size_unit" v="MM"/>',
            '        </layer>',
            '      </symbol>']))
    label_expr = quoteattr("concat('#', \"rank\", ' ', \"class\", ' p=', format_number(\"hazard_p\", 2))")
    return "\n".join([
        "<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>",
        '<qgis version="3.28.0" styleCategories="Symbology|Labeling" labelsEnabled="1">',
        '  <renderer-v2 type="graduatedSymbol" attr="hazard_p" graduatedMethod="GraduatedColor" symbollevels="0" '
        'forceraster="0" enableorderby="0">',
        "    <ranges>",
        *ranges,
        "    </ranges>",
        "    <symbols>",
        *symbols,
        "    </symbols>",
        "  </renderer-v2>",
        '  <labeling type="simple">',
        "    <settings>",
        f'      <text-style fieldName={label_expr} isExpression="1" fontSize="9" fontSizeUnit="Point" '
        'textColor="0,0,0,255" textOpacity="1"/>',
        '      <text-buffer bufferDraw="1" bufferSize="1" bufferSizeUnits="MM" bufferColor="255,255,255,255" '
        'bufferOpacity="1"/>',
        '      <placement placement="1" dist="1.5" distUnits="MM" quadOffset="2"/>',
        '      <rendering scaleVisibility="0" obstacle="1"/>',
        "    </settings>",
        "  </labeling>",
        "</qgis>",
        ""])


def write_risk_points_qml(points_path: str | os.PathLike) -> str:
    """Write ``<points basename>.qml`` beside a risk-points GeoJSON (atomically); returns its path.
    QGIS applies it when the layer is added."""
    from geonav.io.atomic import atomic_path
    path = os.path.splitext(os.fspath(points_path))[0] + ".qml"
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(risk_points_qml())
    return path
