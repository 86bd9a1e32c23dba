"""Open lrnav-geo's outputs in QGIS and report what QGIS sees; render cost + route to a PNG.

Args (JSON): {"profile": a fresh profile folder, "rasters": {key: path}, "vectors": {key: path}, "render": {"cost": path, "route": path,
"png": path, "width_px": int}}. Report: per raster: valid, crs, size, bands (QGIS's band names),
nodata, pyramids, renderer type and ramp after loading the layer with its default style (the ``.qml``
beside it); per vector: valid, crs, feature count, fields, geometry type, attributes; the render's
extent and size.
"""
from qgis_start import run, start


def raster_facts(path):
    from qgis.core import QgsRasterLayer
    layer = QgsRasterLayer(path, "r", "gdal")  # loads the default style (.qml beside the file) like QGIS does
    facts = {"valid": layer.isValid()}
    if not layer.isValid():
        facts["error"] = layer.error().summary()
        return facts
    dp = layer.dataProvider()
    facts.update(crs=layer.crs().authid(), width=layer.width(), height=layer.height(), band_count=layer.bandCount(),
                 band_names=[layer.bandName(i) for i in range(1, layer.bandCount() + 1)],
                 band_descriptions=[dp.generateBandName(i) for i in range(1, layer.bandCount() + 1)],
                 has_nodata=[dp.sourceHasNoDataValue(i) for i in range(1, layer.bandCount() + 1)],
                 nodata=[dp.sourceNoDataValue(i) if dp.sourceHasNoDataValue(i) else None
                         for i in range(1, layer.bandCount() + 1)],
                 pyramids=[{"level_px": [p.getXDim(), p.getYDim()], "exists": p.getExists()}
                           for p in dp.buildPyramidList()],
                 has_pyramids=dp.hasPyramids(), renderer=layer.renderer().type(),
                 extent=[layer.extent().xMinimum(), layer.extent().yMinimum(), layer.extent().xMaximum(),
                         layer.extent().yMaximum()])
    r = layer.renderer()
    if r.type() == "singlebandpseudocolor":
        fn = r.shader().rasterShaderFunction()
        items = fn.colorRampItemList()
        facts.update(band=r.band(), classification_min=r.classificationMin(), classification_max=r.classificationMax(),
                     ramp_type=fn.colorRampType(),
                     ramp_items=[{"value": it.value, "color": it.color.name(), "label": it.label} for it in items])
        src = fn.sourceColorRamp()
        if src is not None:
            facts["source_ramp"] = {"type": src.type(), "color1": src.color1().name(), "color2": src.color2().name()}
    stats = dp.bandStatistics(1)
    facts["stats_band1"] = {"min": stats.minimumValue, "max": stats.maximumValue}
    return facts


def vector_facts(path):
    from qgis.core import QgsVectorLayer, QgsWkbTypes
    layer = QgsVectorLayer(path, "v", "ogr")
    facts = {"valid": layer.isValid()}
    if not layer.isValid():
        return facts
    feats = list(layer.getFeatures())
    facts.update(crs=layer.crs().authid(), feature_count=layer.featureCount(),
                 fields=[f.name() for f in layer.fields()],
                 geometry_type=QgsWkbTypes.displayString(layer.wkbType()),
                 attributes=[{k: (v if isinstance(v, (int, float, str, bool)) or v is None else str(v))
                              for k, v in zip([f.name() for f in layer.fields()], ft.attributes())} for ft in feats],
                 vertices=[[(p.x(), p.y()) for p in ft.geometry().vertices()] for ft in feats])
    return facts


def render(spec):
    from qgis.core import (QgsLineSymbol, QgsMapRendererSequentialJob, QgsMapSettings, QgsRasterLayer,
                           QgsSingleSymbolRenderer, QgsVectorLayer)
    from qgis.PyQt.QtCore import QSize
    from qgis.PyQt.QtGui import QColor
    cost = QgsRasterLayer(spec["cost"], "cost", "gdal")
    route = QgsVectorLayer(spec["route"], "route", "ogr")
    route.setSubsetString('"name" = \'route\'')  # the whole route only (legs repeat it)
    route.setRenderer(QgsSingleSymbolRenderer(QgsLineSymbol.createSimple(
        {"color": "255,0,0,255", "width": spec.get("line_mm", "0.6")})))
    extent = cost.extent()
    width = int(spec.get("width_px", 600))
    height = max(1, round(width * extent.height() / extent.width()))
    ms = QgsMapSettings()
    ms.setLayers([route, cost])
    ms.setDestinationCrs(cost.crs())
    ms.setExtent(extent)
    ms.setOutputSize(QSize(width, height))
    ms.setBackgroundColor(QColor(255, 255, 255))
    job = QgsMapRendererSequentialJob(ms)
    job.start()
    job.waitForFinished()
    img = job.renderedImage()
    ok = img.save(spec["png"], "PNG")
    vis = ms.visibleExtent()
    return {"saved": ok, "width": img.width(), "height": img.height(), "crs": cost.crs().authid(),
            "visible_extent": [vis.xMinimum(), vis.yMinimum(), vis.xMaximum(), vis.yMaximum()],
            "cost_renderer": cost.renderer().type(), "route_features": route.featureCount()}


def main(args):
    start(args.get("profile"))
    report = {"rasters": {k: raster_facts(p) for k, p in args.get("rasters", {}).items()},
              "vectors": {k: vector_facts(p) for k, p in args.get("vectors", {}).items()}}
    if args.get("render"):
        report["render"] = render(args["render"])
    from qgis.core import Qgis
    report["qgis_version"] = Qgis.version()
    return report


if __name__ == "__main__":
    run(main)
