"""Render the demo's figure with QGIS itself, from the real outputs and their styles.

    QT_QPA_PLATFORM=offscreen /usr/bin/python3 docs/qgis_figure.py demo_out docs/img/qgis-demo.jpg

(``make qgis-figure`` does this after ``make demo``.) Left: the orthophoto with the route and the
exclusion zone; right: ``cost.tif`` drawn by QGIS with ``cost.qml`` (black = cheap, white =
expensive), the same route and zone. What the picture shows is what QGIS shows when the files are
added to a project. Runs with the SYSTEM Python that has QGIS's bindings (Debian: python3-qgis).
"""
import os
import sys

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
os.environ.setdefault("GDAL_PAM_ENABLED", "NO")  # no .aux.xml statistics beside the sample tile

HERE = os.path.dirname(os.path.abspath(__file__))
SAMPLES = os.path.join(HERE, "..", "sample_tiles")


def main(demo_dir: str, png: str, width_px: int = 700) -> int:
    from qgis.core import (QgsApplication, QgsFillSymbol, QgsLineSymbol, QgsMapRendererSequentialJob, QgsMapSettings,
                           QgsMarkerSymbol, QgsRasterLayer, QgsSingleSymbolRenderer, QgsVectorLayer, Qgis)
    from qgis.PyQt.QtCore import QPointF, QRectF, QSize, Qt
    from qgis.PyQt.QtGui import QColor, QFont, QImage, QLinearGradient, QPainter

    app = QgsApplication([], False)
    app.setPrefixPath("/usr", True)
    app.initQgis()

    image = QgsRasterLayer(os.path.join(SAMPLES, "massachusetts-buildings", "22978945_15.tif"), "image", "gdal")
    cost = QgsRasterLayer(os.path.join(demo_dir, "cost.tif"), "cost", "gdal")  # loads cost.qml beside it
    zone = QgsVectorLayer(os.path.join(SAMPLES, "demo", "exclusion.geojson"), "zone", "ogr")
    route = QgsVectorLayer(os.path.join(demo_dir, "route.geojson"), "route", "ogr")
    for layer in (image, cost, zone, route):
        if not layer.isValid():
            print(f"error: QGIS could not open {layer.source()}", file=sys.stderr)
            return 1
    route.setSubsetString('"name" = \'route\'')
    route.setRenderer(QgsSingleSymbolRenderer(QgsLineSymbol.createSimple(
        {"color": "230,30,30,255", "width": "0.7", "capstyle": "round", "joinstyle": "round"})))
    zone.setRenderer(QgsSingleSymbolRenderer(QgsFillSymbol.createSimple(
        {"color": "255,60,60,90", "outline_color": "255,60,60,255", "outline_width": "0.5"})))
    waypoints = QgsVectorLayer(os.path.join(demo_dir, "route.geojson"), "legs", "ogr")
    waypoints.setSubsetString('"name" <> \'route\'')
    sym = QgsMarkerSymbol.createSimple({"name": "circle", "color": "255,255,255,255", "outline_color": "230,30,30,255",
                                        "outline_width": "0.6", "size": "2.6"})
    from qgis.core import QgsMarkerLineSymbolLayer
    line = QgsLineSymbol()
    line.deleteSymbolLayer(0)
    for where in (QgsMarkerLineSymbolLayer.FirstVertex, QgsMarkerLineSymbolLayer.LastVertex):
        ends = QgsMarkerLineSymbolLayer()
        ends.setPlacement(where)
        ends.setSubSymbol(sym.clone())
        line.appendSymbolLayer(ends)
    waypoints.setRenderer(QgsSingleSymbolRenderer(line))

    extent = cost.extent()
    height_px = round(width_px * extent.height() / extent.width())

    def render(layers):
        ms = QgsMapSettings()
        ms.setLayers(layers)
        ms.setDestinationCrs(cost.crs())
        ms.setExtent(extent)
        ms.setOutputSize(QSize(width_px, height_px))
        ms.setBackgroundColor(QColor(255, 255, 255))
        job = QgsMapRendererSequentialJob(ms)
        job.start()
        job.waitForFinished()
        return job.renderedImage()

    left = render([waypoints, route, zone, image])
    right = render([waypoints, route, zone, cost])

    gap, title_h, legend_h = 12, 34, 46
    out = QImage(2 * width_px + gap, title_h + height_px + legend_h, QImage.Format_ARGB32)
    out.fill(QColor(255, 255, 255))
    p = QPainter(out)
    p.setRenderHint(QPainter.Antialiasing)
    font = QFont("DejaVu Sans", 11)
    p.setFont(font)
    p.setPen(QColor(20, 20, 20))
    p.drawText(QRectF(0, 0, width_px, title_h), Qt.AlignCenter, "orthophoto, route and exclusion zone")
    p.drawText(QRectF(width_px + gap, 0, width_px, title_h), Qt.AlignCenter,
               "cost.tif styled by cost.qml (cost per metre)")
    p.drawImage(QPointF(0, title_h), left)
    p.drawImage(QPointF(width_px + gap, title_h), right)
    # the cost ramp as QGIS holds it after loading the style
    shader = cost.renderer().shader().rasterShaderFunction()
    lo, hi = shader.minimumValue(), shader.maximumValue()
    x0, y0, bar_w, bar_h = width_px + gap + 60, title_h + height_px + 10, width_px - 120, 12
    grad = QLinearGradient(x0, 0, x0 + bar_w, 0)
    ramp = shader.sourceColorRamp()
    grad.setColorAt(0, ramp.color1())
    grad.setColorAt(1, ramp.color2())
    p.fillRect(QRectF(x0, y0, bar_w, bar_h), grad)
    p.setPen(QColor(60, 60, 60))
    p.drawRect(QRectF(x0, y0, bar_w, bar_h))
    small = QFont("DejaVu Sans", 9)
    p.setFont(small)
    p.drawText(QRectF(x0 - 60, y0 + bar_h + 2, 160, 18), Qt.AlignLeft, f"{lo:.3g} (cheap)")
    p.drawText(QRectF(x0 + bar_w - 100, y0 + bar_h + 2, 160, 18), Qt.AlignRight, f"{hi:.3g} (expensive)")
    p.drawText(QRectF(8, title_h + height_px + 8, width_px, 36), Qt.AlignLeft,
               f"rendered by QGIS {Qgis.version().split('-')[0]} from the demo's outputs; red: route, "
               f"shaded: exclusion zone")
    p.end()
    ok = out.save(png, "JPG" if png.lower().endswith((".jpg", ".jpeg")) else "PNG", 88)
    print(f"wrote {png}" if ok else f"error: could not write {png}")
    return 0 if ok else 1


if __name__ == "__main__":
    if len(sys.argv) < 3:
        print(__doc__)
        os._exit(2)
    code = main(sys.argv[1], sys.argv[2])
    sys.stdout.flush()
    os._exit(code)  # QGIS 3.22 may crash while the interpreter exits
