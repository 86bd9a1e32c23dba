"""Install the plugin ZIP into a fresh QGIS profile, load it, run its algorithms, report what happened.

Args (JSON): zip, profile (an empty folder: the fresh profile), out (output folder), crop, nocrs
(the crop without a CRS), model, profile_toml, start/via/goal (x, y in EPSG:26986). The lrnav-geo
executable comes from ``$LRNAV_GEO`` (the plugin's own fallback when its setting is empty).
Report: where the plugin was loaded from, its algorithms, each run's results, progress and log, the
layers loaded into the project with their renderers, and the messages of the bad-input runs.
"""
import os
import sys
import zipfile

from qgis_start import run, start


def make_feedback():
    from qgis.core import QgsProcessingFeedback

    class Recorder(QgsProcessingFeedback):
        def __init__(self, cancel=False):
            super().__init__()
            self.log = []
            self.errors = []
            self.progress = []
            self.texts = []
            self.progressChanged.connect(self.progress.append)
            if cancel:
                self.cancel()

        def reportError(self, error, fatalError=False):  # noqa: N802 - QGIS's name
            self.errors.append(error)
            self.log.append(("error", error))

        def pushInfo(self, info):  # noqa: N802
            self.log.append(("info", info))

        def pushWarning(self, warning):  # noqa: N802
            self.log.append(("warning", warning))

        def pushCommandInfo(self, info):  # noqa: N802
            self.log.append(("command", info))

        def pushConsoleInfo(self, info):  # noqa: N802
            self.log.append(("console", info))

        def pushDebugInfo(self, info):  # noqa: N802
            self.log.append(("debug", info))

        def setProgressText(self, text):  # noqa: N802
            self.texts.append(text)

        def report(self):
            return {"log": self.log, "errors": self.errors, "progress": self.progress, "texts": self.texts}

    return Recorder


def project_layers():
    from qgis.core import QgsProject
    out = []
    for layer in QgsProject.instance().mapLayers().values():
        facts = {"name": layer.name(), "source": layer.source().split("|")[0], "valid": layer.isValid()}
        renderer = layer.renderer()
        if renderer is not None:
            facts["renderer"] = renderer.type()
            if renderer.type() == "singleSymbol":
                facts["color"] = renderer.symbol().color().name()
            if renderer.type() == "singlebandpseudocolor":
                ramp = renderer.shader().rasterShaderFunction().sourceColorRamp()
                facts["ramp"] = [ramp.color1().name(), ramp.color2().name()] if ramp else None
        out.append(facts)
    return out


def run_gui_style(alg_id, params, cancel=False):
    """Run as the Toolbox dialog does: exceptions are caught by QGIS and go to the log via reportError."""
    from qgis.core import QgsApplication, QgsProcessingContext, QgsProject
    Recorder = make_feedback()
    feedback = Recorder(cancel=cancel)
    context = QgsProcessingContext()
    context.setProject(QgsProject.instance())
    alg = QgsApplication.processingRegistry().createAlgorithmById(alg_id)
    ok_params, why = alg.checkParameterValues(params, context)
    results, ok = alg.run(params, context, feedback, {}, True)
    return {"ok": bool(ok), "params_ok": bool(ok_params), "params_msg": why, "results": results or {},
            **feedback.report()}


def main(args):
    plugins = os.path.join(args["profile"], "python", "plugins")
    os.makedirs(plugins, exist_ok=True)
    with zipfile.ZipFile(args["zip"]) as zf:  # what QGIS's "Install from ZIP" does
        zf.extractall(plugins)
    start(args["profile"], processing=True)
    import qgis.utils
    from qgis.core import QgsApplication, QgsProcessingException, QgsProject
    import processing

    report = {"settings_dir": QgsApplication.qgisSettingsDirPath()}
    qgis.utils.plugin_paths = [plugins]
    sys.path.insert(0, plugins)
    qgis.utils.updateAvailablePlugins()
    report["available"] = "lrnav_geo" in qgis.utils.available_plugins
    report["metadata_version"] = qgis.utils.pluginMetadata("lrnav_geo", "version")
    report["loaded"] = qgis.utils.loadPlugin("lrnav_geo")
    report["started"] = qgis.utils.startProcessingPlugin("lrnav_geo")
    report["module_file"] = sys.modules["lrnav_geo"].__file__
    provider = QgsApplication.processingRegistry().providerById("lrnavgeo")
    report["provider"] = provider.name() if provider else None
    report["algorithms"] = sorted(a.id() for a in provider.algorithms()) if provider else []
    report["point_params"] = [p.name() for p in provider.algorithm("route").parameterDefinitions()
                              if p.type() == "point"] if provider else []

    out = args["out"]
    Recorder = make_feedback()
    fb = Recorder()
    classify = processing.runAndLoadResults("lrnavgeo:classify", {
        "MODEL": args["model"], "INPUT": args["crop"], "OUTPUT": os.path.join(out, "probs.tif"),
        "COST": os.path.join(out, "cost.tif")}, feedback=fb)
    report["classify"] = {"results": classify, **fb.report()}
    pt = lambda xy: f"{xy[0]!r},{xy[1]!r} [EPSG:26986]"  # noqa: E731 - as the map canvas writes a picked point
    fb = Recorder()
    route = processing.runAndLoadResults("lrnavgeo:route", {
        "INPUT": os.path.join(out, "cost.tif"), "START": pt(args["start"]), "VIA": pt(args["via"]),
        "GOAL": pt(args["goal"]), "PROFILE": args["profile_toml"], "OUTPUT": os.path.join(out, "route.geojson"),
        "GPKG": os.path.join(out, "route.gpkg")}, feedback=fb)
    report["route"] = {"results": route, **fb.report()}
    # the risk options: a risk λ re-prices from the probabilities classify recorded; the riskiest spots
    fb = Recorder()
    risky = processing.runAndLoadResults("lrnavgeo:route", {
        "INPUT": os.path.join(out, "cost.tif"), "START": pt(args["start"]), "GOAL": pt(args["goal"]),
        "RISK": 0.5, "RISK_POINTS": 2, "OUTPUT": os.path.join(out, "risky.geojson")}, feedback=fb)
    report["route_risk"] = {"results": risky, **fb.report()}
    report["layers"] = project_layers()

    # bad input, the Toolbox way (QGIS catches the exception and logs its message) ...
    report["bad_nocrs"] = run_gui_style("lrnavgeo:classify", {
        "MODEL": args["model"], "INPUT": args["nocrs"], "OUTPUT": os.path.join(out, "bad", "probs.tif")})
    report["bad_outside"] = run_gui_style("lrnavgeo:route", {
        "INPUT": os.path.join(out, "cost.tif"), "START": "0.0,0.0 [EPSG:26986]", "GOAL": pt(args["goal"]),
        "OUTPUT": os.path.join(out, "bad", "route.geojson")})
    # ... and the script way (processing.run raises QgsProcessingException with the message)
    try:
        processing.run("lrnavgeo:classify", {"MODEL": args["model"], "INPUT": args["nocrs"],
                                             "OUTPUT": os.path.join(out, "bad", "probs2.tif")})
        report["raised"] = None
    except QgsProcessingException as exc:
        report["raised"] = str(exc)
    # cancelled before it finishes: the process is stopped and leaves no output
    report["cancelled"] = run_gui_style("lrnavgeo:classify", {
        "MODEL": args["model"], "INPUT": args["crop"], "OUTPUT": os.path.join(out, "cancel", "probs.tif")},
        cancel=True)
    report["cancel_dir"] = sorted(os.listdir(os.path.join(out, "cancel")))
    QgsProject.instance().clear()
    return report


if __name__ == "__main__":
    run(main)
