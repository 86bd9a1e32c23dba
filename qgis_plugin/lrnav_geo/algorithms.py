"""Processing algorithms, one per lrnav-geo command: QGIS parameters in, ``lrnav-geo`` arguments out.

Each algorithm only translates parameters into the command's options and runs it through
:func:`.runner.run_lrnav`; every check of the inputs is the command's own, so the Toolbox and the
terminal refuse the same inputs with the same one-line message.
"""
import json
import os
import re

from qgis.core import (
    QgsCoordinateReferenceSystem,
    QgsLineSymbol,
    QgsProcessing,
    QgsProcessingAlgorithm,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingLayerPostProcessorInterface,
    QgsProcessingOutputBoolean,
    QgsProcessingOutputFile,
    QgsProcessingOutputNumber,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterCrs,
    QgsProcessingParameterEnum,
    QgsProcessingParameterField,
    QgsProcessingParameterFile,
    QgsProcessingParameterFileDestination,
    QgsProcessingParameterFolderDestination,
    QgsProcessingParameterMultipleLayers,
    QgsProcessingParameterNumber,
    QgsProcessingParameterPoint,
    QgsProcessingParameterRasterDestination,
    QgsProcessingParameterRasterLayer,
    QgsProcessingParameterString,
    QgsProcessingParameterVectorLayer,
    QgsProviderRegistry,
    QgsSingleSymbolRenderer,
)

from .runner import run_lrnav

DEVICES = ["auto", "cpu", "cuda"]


class StyleLoader(QgsProcessingLayerPostProcessorInterface):
    """Applies a layer's style once Processing has loaded it into the project.

    ``qml``: a ``.qml`` file beside a raster (the cost style ``lrnav-geo`` writes); ``route=True``: a
    red line for a route. Instances are kept in :attr:`_alive` because Processing holds only a raw
    pointer to them.
    """

    _alive = []

    def __init__(self, qml=None, route=False):
        super().__init__()
        self.qml = qml
        self.route = route
        StyleLoader._alive.append(self)

    def postProcessLayer(self, layer, context, feedback):  # noqa: N802 - QGIS's name
        if self.qml and os.path.exists(self.qml):
            message, ok = layer.loadNamedStyle(self.qml)
            if not ok and feedback is not None:
                feedback.reportError(f"could not apply the style {self.qml}: {message}")
        elif self.route and hasattr(layer, "setRenderer"):
            symbol = QgsLineSymbol.createSimple({"color": "230,30,30,255", "width": "0.8", "capstyle": "round"})
            layer.setRenderer(QgsSingleSymbolRenderer(symbol))
        layer.triggerRepaint()


class LrnavAlgorithm(QgsProcessingAlgorithm):
    """Shared plumbing: names, help, turning layers into file paths, loading outputs with styles."""

    NAME = ""
    DISPLAY = ""
    GROUP = ""
    HELP = ""
    #: command-line option -> parameter name, to translate options named in the command's messages
    FLAGS = {}

    def name(self):
        return self.NAME

    def displayName(self):  # noqa: N802
        return self.DISPLAY

    def group(self):
        return {"labels": "1 Labels and training", "maps": "2 Classification and cost",
                "routes": "3 Routes", "export": "4 Export (Nav2, GPX, KML)", "demo": "0 Demo"}[self.GROUP]

    def groupId(self):  # noqa: N802
        return self.GROUP

    def shortHelpString(self):  # noqa: N802
        return self.HELP

    def createInstance(self):  # noqa: N802
        return type(self)()

    def helpUrl(self):  # noqa: N802
        return "https://github.com/lrnav-geo/lrnav-geo/blob/main/docs/guide-qgis.md"

    # -- inputs -------------------------------------------------------------------------------------------------
    def raster_file(self, parameters, name, context):
        """Path of a raster layer parameter (``None`` when an optional one is empty)."""
        if _empty(parameters.get(name)):
            return None
        layer = self.parameterAsRasterLayer(parameters, name, context)
        if layer is None:
            raise QgsProcessingException(f"{self.parameterDefinition(name).description()}: "
                                         f"{parameters.get(name)!r} is not a raster layer or file")
        if layer.providerType() != "gdal":
            raise QgsProcessingException(f"{layer.name()} is a {layer.providerType()} layer; lrnav-geo reads "
                                         f"raster files: save it as a GeoTIFF first")
        return layer.source()

    def vector_file(self, layer):
        """Path of a file-based vector layer (its only or first layer; refused otherwise, with the fix)."""
        if layer.providerType() != "ogr":
            raise QgsProcessingException(f"{layer.name()} is a {layer.providerType()} layer; lrnav-geo reads "
                                         f"vector files: save it as a GeoPackage first (Export > Save Features As)")
        parts = QgsProviderRegistry.instance().decodeUri("ogr", layer.source())
        path = parts.get("path") or layer.source()
        wanted = parts.get("layerName") or ""
        if wanted:
            from osgeo import ogr
            ds = ogr.Open(path)
            first = ds.GetLayer(0).GetName() if ds is not None and ds.GetLayerCount() else ""
            if first != wanted:
                raise QgsProcessingException(f"{path} holds several layers and lrnav-geo reads the first ({first}); "
                                             f"save the layer {wanted} to its own file first")
        if layer.subsetString():
            raise QgsProcessingException(f"{layer.name()} has a filter ({layer.subsetString()}); lrnav-geo reads the "
                                         f"whole file: save the filtered features to a file first")
        return path

    def vector_param(self, parameters, name, context):
        if _empty(parameters.get(name)):
            return None
        layer = self.parameterAsVectorLayer(parameters, name, context)
        if layer is None:
            raise QgsProcessingException(f"{self.parameterDefinition(name).description()}: "
                                         f"{parameters.get(name)!r} is not a vector layer or file")
        return self.vector_file(layer)

    def file_param(self, parameters, name, context):
        value = self.parameterAsFile(parameters, name, context)
        return value or None

    def out_path(self, parameters, name, context):
        if name in parameters and _empty(parameters.get(name)):
            return None
        dest = self.parameterDefinition(name)
        if isinstance(dest, QgsProcessingParameterRasterDestination):
            value = self.parameterAsOutputLayer(parameters, name, context)
        else:
            value = self.parameterAsFileOutput(parameters, name, context)
        return value or None

    @staticmethod
    def crs_text(crs):
        if crs is None or not crs.isValid():
            return None
        return crs.authid() or crs.toWkt()

    def run_command(self, command, args, feedback):
        """Run the command; on failure, say which parameter an option named in the message is."""
        try:
            return run_lrnav(command, args, feedback)
        except QgsProcessingException as exc:
            message = str(exc)
            if feedback is not None:
                for flag, pname in self.FLAGS.items():
                    if re.search(r"(?<![\w-])" + re.escape(flag) + r"(?![\w-])", message) and self.parameterDefinition(pname) is not None:
                        feedback.pushInfo(f"in the Toolbox, {flag} is the parameter "
                                          f"'{self.parameterDefinition(pname).description()}'")
            raise

    # -- outputs ------------------------------------------------------------------------------------------------
    def load_on_completion(self, context, path, name, output_name, *, qml=None, route=False, force=False):
        """Style ``path`` when Processing loads it (the user ticked "Open output file"), or load it (``force``)."""
        if not path or not os.path.exists(path) or context.project() is None:
            return
        if not context.willLoadLayerOnCompletion(path):
            if not force:
                return
            context.addLayerToLoadOnCompletion(path, QgsProcessingContext.LayerDetails(name, context.project(), output_name))
        details = context.layerToLoadOnCompletionDetails(path)
        details.name = name
        details.setPostProcessor(StyleLoader(qml=qml, route=route))


def _empty(value):
    return value is None or (isinstance(value, str) and value.strip() == "")


def _add_risk(alg, what):
    """The risk λ of the mission profile, overridable here (--risk); hazard limits come from the profile."""
    alg.addParameter(QgsProcessingParameterNumber("RISK", f"Risk λ: {what} expected cost + λ standard deviations "
                                                  "(empty: the profile's [cost] risk, 0)",
                                                  QgsProcessingParameterNumber.Double, optional=True, minValue=0.0))


def _risk_args(alg, parameters, context):
    if _empty(parameters.get("RISK")):
        return []
    return ["--risk", repr(alg.parameterAsDouble(parameters, "RISK", context))]


def _qml_beside(path):
    return os.path.splitext(path)[0] + ".qml" if path else None


class Rasterize(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "rasterize", "Rasterize labels to class masks", "labels"
    FLAGS = {"--class-field": "CLASS_FIELD", "--classes": "CLASSES", "--buffer-m": "BUFFER_M", "--labels-crs": "LABELS_CRS", "--crs": "RASTER_CRS"}
    HELP = ("Burns vector labels into one 0/1 band per class plus a 'labelled' band on the exact grid of the "
            "image (lrnav-geo rasterize). Either a class field with a value-to-name map (e.g. 1=forest,2=water) "
            "or, for a layer of one class, only the map (1=building) with the field holding 1.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Image"))
        self.addParameter(QgsProcessingParameterVectorLayer("LABELS", "Label polygons (lines/points with a buffer)",
                                                            [QgsProcessing.TypeVectorAnyGeometry]))
        self.addParameter(QgsProcessingParameterField("CLASS_FIELD", "Class field", parentLayerParameterName="LABELS",
                                                      optional=True))
        self.addParameter(QgsProcessingParameterString("CLASSES", "Classes (value=name,..., in output order)",
                                                       optional=True))
        self.addParameter(QgsProcessingParameterNumber("BUFFER_M", "Buffer width for lines and points (m)",
                                                       QgsProcessingParameterNumber.Double, optional=True, minValue=0))
        self.addParameter(QgsProcessingParameterBoolean("ALL_TOUCHED", "Burn every pixel a polygon touches",
                                                        defaultValue=False))
        self.addParameter(QgsProcessingParameterCrs("LABELS_CRS", "CRS to assume for labels without one",
                                                    optional=True))
        self.addParameter(QgsProcessingParameterCrs("RASTER_CRS", "CRS to assume for an image without one",
                                                    optional=True))
        self.addParameter(QgsProcessingParameterRasterDestination("OUTPUT", "Class masks"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = [self.raster_file(parameters, "INPUT", context), self.vector_param(parameters, "LABELS", context)]
        fields = self.parameterAsFields(parameters, "CLASS_FIELD", context)
        if fields:
            args += ["--class-field", fields[0]]
        classes = self.parameterAsString(parameters, "CLASSES", context)
        if classes:
            args += ["--classes", classes]
        if not _empty(parameters.get("BUFFER_M")):
            args += ["--buffer-m", repr(self.parameterAsDouble(parameters, "BUFFER_M", context))]
        if self.parameterAsBoolean(parameters, "ALL_TOUCHED", context):
            args.append("--all-touched")
        for pname, flag in (("LABELS_CRS", "--labels-crs"), ("RASTER_CRS", "--crs")):
            crs = self.crs_text(self.parameterAsCrs(parameters, pname, context))
            if crs:
                args += [flag, crs]
        self.run_command("rasterize", args + ["-o", out], feedback)
        self.load_on_completion(context, out, "class masks", "OUTPUT")
        return {"OUTPUT": out}


class Dataset(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "dataset", "Build a training set", "labels"
    FLAGS = {"--masks": "MASKS", "--class-field": "CLASS_FIELD", "--classes": "CLASSES", "--method": "METHOD",
             "--background": "BACKGROUND", "--count": "COUNT", "--split": "SPLIT", "--chip-px": "CHIP_PX",
             "--gsd": "GSD"}
    METHODS = ["chips", "A", "B"]
    HELP = ("Cuts a training set with disjoint train/validation/test/calibration regions (lrnav-geo dataset): "
            "chips with a label on every pixel for the context network (the default), or Method A (presence of "
            "each class in the patch) / Method B (class of the centre pixel) patches for the thesis's reference "
            "network. Give label polygons with their class field and classes, the class masks from 'Rasterize "
            "labels', or a label raster on the image's grid with a value map in Classes (e.g. 255=building).")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Image"))
        self.addParameter(QgsProcessingParameterRasterLayer("MASKS", "Class masks (from Rasterize labels) or a label "
                                                            "raster", optional=True))
        self.addParameter(QgsProcessingParameterVectorLayer("LABELS", "Or: label polygons", optional=True))
        self.addParameter(QgsProcessingParameterField("CLASS_FIELD", "Class field", parentLayerParameterName="LABELS",
                                                      optional=True))
        self.addParameter(QgsProcessingParameterString("CLASSES", "Classes (value=name,...)", optional=True))
        self.addParameter(QgsProcessingParameterEnum("METHOD", "Method", self.METHODS, defaultValue=0))
        self.addParameter(QgsProcessingParameterString("BACKGROUND", "Class for unlabelled pixels (e.g. other)",
                                                       optional=True))
        self.addParameter(QgsProcessingParameterNumber("COUNT", "Patches (chips: most chips; 0 = the default)",
                                                       defaultValue=0, minValue=0))
        self.addParameter(QgsProcessingParameterNumber("CHIP_PX", "Chips: chip side (px)", defaultValue=256,
                                                       minValue=32))
        self.addParameter(QgsProcessingParameterNumber("GSD", "Resample every image to this GSD (m; 0 = as they are)",
                                                       type=QgsProcessingParameterNumber.Double, defaultValue=0.0,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterString("SPLIT", "Split (halves, halves:lr, blocks:B, images, areas, "
                                                       "none)", defaultValue="halves"))
        self.addParameter(QgsProcessingParameterNumber("SEED", "Seed", defaultValue=0))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "Training set",
                                                                "Chips set (*.lrchips);;Patch set (*.npz)"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = [self.raster_file(parameters, "INPUT", context)]
        labels = self.vector_param(parameters, "LABELS", context)
        if labels:
            args.append(labels)
        masks = self.raster_file(parameters, "MASKS", context)
        if masks:
            args += ["--masks", masks]
        fields = self.parameterAsFields(parameters, "CLASS_FIELD", context)
        if fields:
            args += ["--class-field", fields[0]]
        classes = self.parameterAsString(parameters, "CLASSES", context)
        if classes:
            args += ["--classes", classes]
        method = self.METHODS[self.parameterAsEnum(parameters, "METHOD", context)]
        args += ["--method", method]
        background = self.parameterAsString(parameters, "BACKGROUND", context)
        if background:
            args += ["--background", background]
        count = self.parameterAsInt(parameters, "COUNT", context)
        if count:
            args += ["--count", count]
        if method == "chips":
            args += ["--chip-px", self.parameterAsInt(parameters, "CHIP_PX", context)]
        gsd = self.parameterAsDouble(parameters, "GSD", context)
        if gsd > 0:
            args += ["--gsd", gsd]
        args += ["--split", self.parameterAsString(parameters, "SPLIT", context),
                 "--seed", self.parameterAsInt(parameters, "SEED", context), "-o", out]
        self.run_command("dataset", args, feedback)
        return {"OUTPUT": out}


class Train(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "train", "Train the classifier", "labels"
    FLAGS = {"--epochs": "EPOCHS", "--device": "DEVICE", "--arch": "ARCH", "--time-budget": "MINUTES"}
    ARCHS = ["auto", "context", "reference"]
    HELP = ("Trains a network on a training set and calibrates its outputs into probabilities (lrnav-geo "
            "train): the context network on a chips set, the thesis's reference CNN on a patch set (auto). Early "
            "stopping on the validation chips / the test region.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterFile("DATASET", "Training set (.lrchips or .npz)",
                                                     fileFilter="Training sets (*.lrchips *.npz);;All files (*)"))
        self.addParameter(QgsProcessingParameterEnum("ARCH", "Network", self.ARCHS, defaultValue=0))
        self.addParameter(QgsProcessingParameterNumber("EPOCHS", "Most epochs (0 = the network's default)",
                                                       defaultValue=0, minValue=0))
        self.addParameter(QgsProcessingParameterNumber("MINUTES", "Context network: most minutes of training "
                                                       "(0 = no limit)", type=QgsProcessingParameterNumber.Double,
                                                       defaultValue=0.0, minValue=0.0))
        self.addParameter(QgsProcessingParameterNumber("SEED", "Seed", defaultValue=0))
        self.addParameter(QgsProcessingParameterEnum("DEVICE", "Device", DEVICES, defaultValue=0))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "Model", "lrnav-geo model (*.lrnav)"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = [self.file_param(parameters, "DATASET", context), "-o", out,
                "--arch", self.ARCHS[self.parameterAsEnum(parameters, "ARCH", context)],
                "--seed", self.parameterAsInt(parameters, "SEED", context),
                "--device", DEVICES[self.parameterAsEnum(parameters, "DEVICE", context)]]
        epochs = self.parameterAsInt(parameters, "EPOCHS", context)
        if epochs:
            args += ["--epochs", epochs]
        minutes = self.parameterAsDouble(parameters, "MINUTES", context)
        if minutes > 0:
            args += ["--time-budget", minutes]
        self.run_command("train", args, feedback)
        return {"OUTPUT": out}


class Classify(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "classify", "Classify an image (probabilities and cost)", "maps"
    FLAGS = {"--crs": "RASTER_CRS", "--profile": "PROFILE", "--mode": "MODE", "--dtype": "DTYPE", "--cost": "COST", "--device": "DEVICE", "--risk": "RISK", "-o": "OUTPUT"}
    HELP = ("Writes a probability GeoTIFF (one band per class) and, optionally, a cost GeoTIFF (cost per metre) "
            "with its QGIS style, block by block (lrnav-geo classify). Pixels within 14 px of the image edge or "
            "near nodata are nodata. The mission profile (TOML) holds the class weights, the risk λ and the "
            "hazard limits ([cost.hazards]: pixels at or above a class's probability limit are impassable); "
            "the risk λ can be set here too.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterFile("MODEL", "Model (.lrnav)", extension="lrnav"))
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Image"))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        self.addParameter(QgsProcessingParameterEnum("MODE", "Mode (fast: stride 4, 16x less work)",
                                                     ["dense", "fast"], defaultValue=0))
        self.addParameter(QgsProcessingParameterEnum("DTYPE", "Probability type", ["float32", "uint8"],
                                                     defaultValue=0))
        self.addParameter(QgsProcessingParameterCrs("RASTER_CRS", "CRS to assume for an image without one",
                                                    optional=True))
        self.addParameter(QgsProcessingParameterEnum("DEVICE", "Device", DEVICES, defaultValue=0))
        _add_risk(self, "the cost is the")
        self.addParameter(QgsProcessingParameterRasterDestination("OUTPUT", "Probabilities"))
        self.addParameter(QgsProcessingParameterRasterDestination("COST", "Cost per metre", optional=True,
                                                                  createByDefault=True))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        cost = self.out_path(parameters, "COST", context)
        args = [self.file_param(parameters, "MODEL", context), self.raster_file(parameters, "INPUT", context),
                "-o", out, "--mode", ["dense", "fast"][self.parameterAsEnum(parameters, "MODE", context)],
                "--dtype", ["float32", "uint8"][self.parameterAsEnum(parameters, "DTYPE", context)],
                "--device", DEVICES[self.parameterAsEnum(parameters, "DEVICE", context)]]
        if cost:
            args += ["--cost", cost]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        args += _risk_args(self, parameters, context)
        crs = self.crs_text(self.parameterAsCrs(parameters, "RASTER_CRS", context))
        if crs:
            args += ["--crs", crs]
        self.run_command("classify", args, feedback)
        self.load_on_completion(context, out, "probabilities", "OUTPUT")
        self.load_on_completion(context, cost, "cost per metre", "COST", qml=_qml_beside(cost))
        return {"OUTPUT": out, "COST": cost}


class Costmap(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "costmap", "Recompute a cost map", "maps"
    FLAGS = {"--profile": "PROFILE", "--risk": "RISK", "-o": "OUTPUT"}
    HELP = ("Recomputes the cost GeoTIFF of a probability GeoTIFF with a mission profile's class weights, risk λ "
            "and hazard limits, without running the classifier again (lrnav-geo costmap). Writes the QGIS style "
            "beside it. Set the risk λ here to try a more cautious cost without editing the profile.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Probabilities (from Classify)"))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        _add_risk(self, "the cost is the")
        self.addParameter(QgsProcessingParameterRasterDestination("OUTPUT", "Cost per metre"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = [self.raster_file(parameters, "INPUT", context), "-o", out]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        args += _risk_args(self, parameters, context)
        self.run_command("costmap", args, feedback)
        self.load_on_completion(context, out, "cost per metre", "OUTPUT", qml=_qml_beside(out))
        return {"OUTPUT": out}


ROUTE_NUMBERS = (("LENGTH_M", "length_m", "Length (m)"), ("COST", "cost", "Cost"),
                 ("TIME_S", "time_s", "Time (s)"), ("ENERGY_KJ", "energy_kj", "Energy (kJ)"))


def _add_route_outputs(alg):
    for key, _, label in ROUTE_NUMBERS:
        alg.addOutput(QgsProcessingOutputNumber(key, label))
    alg.addOutput(QgsProcessingOutputBoolean("BATTERY_OK", "The battery suffices"))


def _route_results(path):
    """Totals of the whole route (the last feature of a route GeoJSON)."""
    with open(path, encoding="utf-8") as f:
        props = json.load(f)["features"][-1]["properties"]
    out = {key: props.get(field) for key, field, _ in ROUTE_NUMBERS}
    out["BATTERY_OK"] = bool(props.get("battery_ok"))
    return out


class Route(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "route", "Plan a least-cost route", "routes"
    FLAGS = {"--start": "START", "--goal": "GOAL", "--waypoints-crs": "START", "--via": "VIA", "--points": "POINTS", "--order-field": "ORDER_FIELD", "--exclude": "EXCLUDE", "--safety": "SAFETY", "--margin-m": "MARGIN_M", "--profile": "PROFILE", "--gpkg": "GPKG", "--probs": "PROBS", "--risk": "RISK", "--risk-points": "RISK_POINTS", "-o": "OUTPUT"}
    HELP = ("Plans the least-cost route on a cost raster through start, via and goal points picked on the map "
            "(or a point layer with an order field), never entering nodata or exclusion zones (lrnav-geo route). "
            "Writes a GeoJSON (EPSG:4326) with one line per leg plus the whole route: length_m, cost, time_s, "
            "energy_kj, shares over low-confidence and high-cost ground, and the battery verdict. With the "
            "probabilities behind the cost raster (recorded by Classify, or given here) each line also carries a "
            "risk report (expected metres per class, the highest hazard probability met); a risk λ re-prices the "
            "cost from them, and 'Riskiest spots' writes that many points to check on the orthophoto "
            "(<route>_risk.geojson, styled).")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Cost raster (cost per metre)"))
        self.addParameter(QgsProcessingParameterPoint("START", "Start", optional=True))
        self.addParameter(QgsProcessingParameterPoint("VIA", "Via point", optional=True))
        self.addParameter(QgsProcessingParameterPoint("VIA2", "Second via point", optional=True))
        self.addParameter(QgsProcessingParameterPoint("GOAL", "Goal", optional=True))
        self.addParameter(QgsProcessingParameterVectorLayer("POINTS", "Or: waypoint layer",
                                                            [QgsProcessing.TypeVectorPoint], optional=True))
        self.addParameter(QgsProcessingParameterField("ORDER_FIELD", "Waypoint order field",
                                                      parentLayerParameterName="POINTS", optional=True))
        self.addParameter(QgsProcessingParameterMultipleLayers("EXCLUDE", "Exclusion zones",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterMultipleLayers("SAFETY", "Safety zones (travel only inside)",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterNumber("MARGIN_M", "Soft margin around exclusion zones (m)",
                                                       QgsProcessingParameterNumber.Double, defaultValue=0.0,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        self.addParameter(QgsProcessingParameterEnum("CONNECTIVITY", "Neighbours", ["8", "16"], defaultValue=0))
        self.addParameter(QgsProcessingParameterRasterLayer("PROBS", "Probabilities behind the cost raster (empty: "
                                                            "the ones it records)", optional=True))
        _add_risk(self, "re-price the cost from the probabilities:")
        self.addParameter(QgsProcessingParameterNumber("RISK_POINTS", "Riskiest spots to write (0: none)",
                                                       QgsProcessingParameterNumber.Integer, defaultValue=0,
                                                       minValue=0))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "Route", "GeoJSON (*.geojson)"))
        self.addParameter(QgsProcessingParameterFileDestination("GPKG", "Route in the raster CRS",
                                                                "GeoPackage (*.gpkg)", optional=True,
                                                                createByDefault=False))
        _add_route_outputs(self)
        self.addOutput(QgsProcessingOutputFile("RISK_POINTS_OUTPUT", "Riskiest spots (GeoJSON)"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        gpkg = self.out_path(parameters, "GPKG", context) if not _empty(parameters.get("GPKG")) else None
        cost = self.raster_file(parameters, "INPUT", context)
        args = [cost, "-o", out]
        names = [n for n in ("START", "VIA", "VIA2", "GOAL") if not _empty(parameters.get(n))]
        if names:
            # the points go to the command in the CRS they were given in (the first point's), so the
            # Toolbox and the terminal route from the same numbers
            crs = self.parameterAsPointCrs(parameters, names[0], context)
            if not crs.isValid():
                layer = self.parameterAsRasterLayer(parameters, "INPUT", context)
                crs = layer.crs() if layer is not None else QgsCoordinateReferenceSystem()
            for n in names:
                p = self.parameterAsPoint(parameters, n, context, crs)
                flag = {"START": "--start", "GOAL": "--goal"}.get(n, "--via")
                args += [flag, f"{p.x()!r},{p.y()!r}"]
            if crs.isValid():
                args += ["--waypoints-crs", self.crs_text(crs)]
        points = self.vector_param(parameters, "POINTS", context)
        if points:
            args += ["--points", points]
            fields = self.parameterAsFields(parameters, "ORDER_FIELD", context)
            if fields:
                args += ["--order-field", fields[0]]
        for pname, flag in (("EXCLUDE", "--exclude"), ("SAFETY", "--safety")):
            for layer in self.parameterAsLayerList(parameters, pname, context):
                args += [flag, self.vector_file(layer)]
        margin = self.parameterAsDouble(parameters, "MARGIN_M", context)
        if margin:
            args += ["--margin-m", repr(margin)]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        args += ["--connectivity", ["8", "16"][self.parameterAsEnum(parameters, "CONNECTIVITY", context)]]
        if gpkg:
            args += ["--gpkg", gpkg]
        probs = self.raster_file(parameters, "PROBS", context)
        if probs:
            args += ["--probs", probs]
        args += _risk_args(self, parameters, context)
        n_points = self.parameterAsInt(parameters, "RISK_POINTS", context)
        if n_points > 0:
            args += ["--risk-points", n_points]
        self.run_command("route", args, feedback)
        self.load_on_completion(context, out, "route", "OUTPUT", route=True, force=True)
        points = os.path.splitext(out)[0] + "_risk.geojson" if n_points > 0 else None  # the command's name for it
        if points and os.path.exists(points):
            self.load_on_completion(context, points, "riskiest spots", "OUTPUT", qml=_qml_beside(points), force=True)
        else:
            points = None
        return {"OUTPUT": out, "GPKG": gpkg, "RISK_POINTS_OUTPUT": points, **_route_results(out)}


class Estimate(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "estimate", "Estimate time and energy of a route", "routes"
    FLAGS = {"--profile": "PROFILE", "-o": "OUTPUT"}
    HELP = ("Time and energy of a route per leg and in total over a cost raster, and whether the battery "
            "(minus the reserve) suffices (lrnav-geo estimate). The route is written again with these numbers.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterVectorLayer("ROUTE", "Route (GeoJSON from Plan a route)",
                                                            [QgsProcessing.TypeVectorLine]))
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Cost raster"))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "Route with the estimate",
                                                                "GeoJSON (*.geojson)"))
        _add_route_outputs(self)

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = [self.vector_param(parameters, "ROUTE", context), self.raster_file(parameters, "INPUT", context),
                "-o", out]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        self.run_command("estimate", args, feedback)
        return {"OUTPUT": out, **_route_results(out)}


class Demo(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "demo", "Run the demo on the sample tiles", "demo"
    HELP = ("Runs the whole pipeline (rasterize, dataset, train, classify, cost, route, estimate) on the bundled "
            "Massachusetts sample tile into a folder and loads the probabilities, the styled cost map and the "
            "route (lrnav-geo demo). A rerun keeps finished steps.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterFile("SAMPLES", "sample_tiles folder (empty: the installed checkout's)",
                                                     behavior=QgsProcessingParameterFile.Folder, optional=True))
        self.addParameter(QgsProcessingParameterNumber("EPOCHS", "Most training epochs", defaultValue=20, minValue=1))
        self.addParameter(QgsProcessingParameterEnum("DEVICE", "Device", DEVICES, defaultValue=0))
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", "Output folder"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        args = ["--out", out, "--epochs", self.parameterAsInt(parameters, "EPOCHS", context),
                "--device", DEVICES[self.parameterAsEnum(parameters, "DEVICE", context)]]
        samples = self.file_param(parameters, "SAMPLES", context)
        if samples:
            args += ["--samples", samples]
        self.run_command("demo", args, feedback)
        cost = os.path.join(out, "cost.tif")
        self.load_on_completion(context, os.path.join(out, "probs.tif"), "probabilities", "OUTPUT", force=True)
        self.load_on_completion(context, cost, "cost per metre", "OUTPUT", qml=_qml_beside(cost), force=True)
        self.load_on_completion(context, os.path.join(out, "route.geojson"), "route", "OUTPUT", route=True,
                                force=True)
        return {"OUTPUT": out}


class Batch(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "batch", "Classify many tiles (batch, Dask)", "maps"
    FLAGS = {"--profile": "PROFILE", "--mode": "MODE", "--dtype": "DTYPE", "--workers": "WORKERS",
             "--retry-failed": "RETRY_FAILED", "--costmap-only": "COSTMAP_ONLY", "-o": "OUTPUT"}
    HELP = ("Classifies many GeoTIFF tiles on a local Dask cluster into per-tile COGs and seamless VRT mosaics "
            "(probs.vrt, cost.vrt with cost.qml) with a manifest; a rerun skips finished tiles (lrnav-geo batch). "
            "Give the tiles as raster layers, or as files, folders, quoted globs or @list.txt in the text field. "
            "Needs a lrnav-geo version that has the batch command.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterFile("MODEL", "Model (.lrnav)", extension="lrnav"))
        self.addParameter(QgsProcessingParameterMultipleLayers("INPUT", "Tiles (raster layers)",
                                                               QgsProcessing.TypeRaster, optional=True))
        self.addParameter(QgsProcessingParameterString("INPUT_TEXT", "Or: files, folders, globs, @list.txt "
                                                       "(separated by ;)", optional=True))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        self.addParameter(QgsProcessingParameterEnum("MODE", "Mode", ["dense", "fast"], defaultValue=0))
        self.addParameter(QgsProcessingParameterEnum("DTYPE", "Probability type", ["float32", "uint8"],
                                                     defaultValue=0))
        self.addParameter(QgsProcessingParameterNumber("WORKERS", "Worker processes (empty: one per core)",
                                                       optional=True, minValue=1))
        self.addParameter(QgsProcessingParameterBoolean("COSTMAP_ONLY", "Only recompute the cost tiles",
                                                        defaultValue=False))
        self.addParameter(QgsProcessingParameterBoolean("RETRY_FAILED", "Redo tiles recorded as failed",
                                                        defaultValue=False))
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", "Output folder"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        inputs = [layer.source() for layer in self.parameterAsLayerList(parameters, "INPUT", context)]
        text = self.parameterAsString(parameters, "INPUT_TEXT", context)
        inputs += [t.strip() for t in (text or "").split(";") if t.strip()]
        if not inputs:
            raise QgsProcessingException("no tiles given: choose raster layers or type files, folders or globs")
        args = [self.file_param(parameters, "MODEL", context), *inputs, "-o", out,
                "--mode", ["dense", "fast"][self.parameterAsEnum(parameters, "MODE", context)],
                "--dtype", ["float32", "uint8"][self.parameterAsEnum(parameters, "DTYPE", context)]]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        if not _empty(parameters.get("WORKERS")):
            args += ["--workers", self.parameterAsInt(parameters, "WORKERS", context)]
        if self.parameterAsBoolean(parameters, "COSTMAP_ONLY", context):
            args.append("--costmap-only")
        if self.parameterAsBoolean(parameters, "RETRY_FAILED", context):
            args.append("--retry-failed")
        self.run_command("batch", args, feedback)
        cost = os.path.join(out, "cost.vrt")
        self.load_on_completion(context, os.path.join(out, "probs.vrt"), "probabilities (mosaic)", "OUTPUT", force=True)
        self.load_on_completion(context, cost, "cost per metre (mosaic)", "OUTPUT", qml=_qml_beside(cost), force=True)
        return {"OUTPUT": out}


NAV2_MODES = ["trinary", "scale"]


class ExportNav2(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "export_nav2", "Export a Nav2 map, keepout mask and waypoints", "export"
    FLAGS = {"--route": "ROUTE", "--exclude": "EXCLUDE", "--safety": "SAFETY", "--mode": "MODE",
             "--free-cost": "FREE_COST", "--occupied-cost": "OCCUPIED_COST", "--profile": "PROFILE", "--map-crs": "CRS",
             "--resolution-m": "RESOLUTION_M", "--spacing-m": "SPACING_M", "--max-cells": "MAX_CELLS", "-o": "OUTPUT"}
    HELP = ("Writes a ROS 2 Nav2 map of a cost raster into a folder (lrnav-geo export nav2): map.yaml + map.pgm "
            "(map.png in scale mode) for the map_server, keepout.yaml + keepout.pgm (a keepout filter mask of the "
            "exclusion zones and the outside of the safety zones), waypoints.yaml (the route's waypoints and a path "
            "of poses x, y, yaw every few metres) and frame.json (the map frame's CRS and origin). Cells cheaper "
            "than the free cost are free, from the occupied cost on occupied (default: the profile's "
            "high_cost_per_m), nodata unknown. See docs/guide-export.md.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterRasterLayer("INPUT", "Cost raster (cost per metre)"))
        self.addParameter(QgsProcessingParameterVectorLayer("ROUTE", "Route (GeoJSON from Plan a route)",
                                                            [QgsProcessing.TypeVectorLine], optional=True))
        self.addParameter(QgsProcessingParameterMultipleLayers("EXCLUDE", "Exclusion zones",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterMultipleLayers("SAFETY", "Safety zones (travel only inside)",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterEnum("MODE", "Occupancy", NAV2_MODES, defaultValue=0))
        self.addParameter(QgsProcessingParameterNumber("FREE_COST", "Free below this cost per metre (empty: default)",
                                                       QgsProcessingParameterNumber.Double, optional=True,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterNumber("OCCUPIED_COST", "Occupied from this cost per metre "
                                                       "(empty: the profile's high_cost_per_m)",
                                                       QgsProcessingParameterNumber.Double, optional=True,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterFile("PROFILE", "Mission profile (.toml)", extension="toml",
                                                     optional=True))
        self.addParameter(QgsProcessingParameterCrs("CRS", "Map frame CRS (empty: the raster's own if in metres, "
                                                    "else its UTM zone)", optional=True))
        self.addParameter(QgsProcessingParameterNumber("RESOLUTION_M", "Cell size (m; empty: the raster's)",
                                                       QgsProcessingParameterNumber.Double, optional=True,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterNumber("SPACING_M", "Distance between path poses (m)",
                                                       QgsProcessingParameterNumber.Double, defaultValue=5.0,
                                                       minValue=0.0))
        self.addParameter(QgsProcessingParameterNumber("MAX_CELLS", "Largest map (cells)", defaultValue=100000000,
                                                       minValue=1))
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", "Output folder"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        args = ["nav2", self.raster_file(parameters, "INPUT", context), "-o", out,
                "--mode", NAV2_MODES[self.parameterAsEnum(parameters, "MODE", context)],
                "--spacing-m", repr(self.parameterAsDouble(parameters, "SPACING_M", context)),
                "--max-cells", self.parameterAsInt(parameters, "MAX_CELLS", context)]
        route = self.vector_param(parameters, "ROUTE", context)
        if route:
            args += ["--route", route]
        for pname, flag in (("EXCLUDE", "--exclude"), ("SAFETY", "--safety")):
            for layer in self.parameterAsLayerList(parameters, pname, context):
                args += [flag, self.vector_file(layer)]
        for pname, flag in (("FREE_COST", "--free-cost"), ("OCCUPIED_COST", "--occupied-cost"),
                            ("RESOLUTION_M", "--resolution-m")):
            if not _empty(parameters.get(pname)):
                args += [flag, repr(self.parameterAsDouble(parameters, pname, context))]
        profile = self.file_param(parameters, "PROFILE", context)
        if profile:
            args += ["--profile", profile]
        crs = self.crs_text(self.parameterAsCrs(parameters, "CRS", context))
        if crs:
            args += ["--map-crs", crs]
        self.run_command("export", args, feedback)
        return {"OUTPUT": out}


class ExportGpx(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "export_gpx", "Export a route as GPX (handheld GPS)", "export"
    FLAGS = {"-o": "OUTPUT"}
    HELP = ("Writes a route as GPX 1.1 for a handheld GPS (lrnav-geo export gpx): one waypoint per start, via and "
            "goal point and one route, lengths in the descriptions, no elevation.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterVectorLayer("ROUTE", "Route (GeoJSON from Plan a route)",
                                                            [QgsProcessing.TypeVectorLine]))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "GPX file", "GPX (*.gpx)"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        self.run_command("export", ["gpx", self.vector_param(parameters, "ROUTE", context), "-o", out], feedback)
        return {"OUTPUT": out}


class ExportKml(LrnavAlgorithm):
    NAME, DISPLAY, GROUP = "export_kml", "Export a plan as KML/KMZ (Google Earth)", "export"
    FLAGS = {"--zones": "ZONES", "--safety": "SAFETY", "--cost": "COST", "--overlay-px": "OVERLAY_PX", "-o": "OUTPUT"}
    HELP = ("Writes the route, its waypoints, zones and (optionally) the cost map as a ground overlay for Google "
            "Earth (lrnav-geo export kml). A .kmz holds everything in one file; a .kml has its overlay image "
            "beside it.")

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(QgsProcessingParameterVectorLayer("ROUTE", "Route (GeoJSON from Plan a route)",
                                                            [QgsProcessing.TypeVectorLine]))
        self.addParameter(QgsProcessingParameterMultipleLayers("ZONES", "Exclusion zones",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterMultipleLayers("SAFETY", "Safety zones",
                                                               QgsProcessing.TypeVectorPolygon, optional=True))
        self.addParameter(QgsProcessingParameterRasterLayer("COST", "Cost raster for the ground overlay",
                                                            optional=True))
        self.addParameter(QgsProcessingParameterNumber("OVERLAY_PX", "Overlay image size (longest side, px)",
                                                       defaultValue=2048, minValue=1))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", "KML or KMZ file",
                                                                "KMZ (*.kmz);;KML (*.kml)"))

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        out = self.out_path(parameters, "OUTPUT", context)
        args = ["kml", self.vector_param(parameters, "ROUTE", context), "-o", out,
                "--overlay-px", self.parameterAsInt(parameters, "OVERLAY_PX", context)]
        for pname, flag in (("ZONES", "--zones"), ("SAFETY", "--safety")):
            for layer in self.parameterAsLayerList(parameters, pname, context):
                args += [flag, self.vector_file(layer)]
        cost = self.raster_file(parameters, "COST", context)
        if cost:
            args += ["--cost", cost]
        self.run_command("export", args, feedback)
        return {"OUTPUT": out}


ALGORITHMS = [Demo, Rasterize, Dataset, Train, Classify, Costmap, Batch, Route, Estimate, ExportNav2, ExportGpx,
              ExportKml]
