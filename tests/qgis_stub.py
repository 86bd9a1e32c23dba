"""A stand-in for the part of ``qgis.core`` the plugin's algorithms use, so that their definitions and their
translation of parameters into ``lrnav-geo`` arguments run without QGIS (tests/test_qgis_plugin.py).

Only what ``qgis_plugin/lrnav_geo/algorithms.py`` and ``runner.py`` touch: parameter classes that record
their name, description and options; an algorithm base class that stores them and answers
``parameterAs*`` from a plain ``{name: value}`` dict (layers are file paths); layers with a provider and a
source. ``tests/test_qgis.py`` runs the real plugin in QGIS where QGIS is installed.
"""
from __future__ import annotations

import contextlib
import sys
import types


class _Param:
    """A Processing parameter: ``(name, description, *options)``."""

    Double, Integer = "double", "integer"
    File, Folder = "file", "folder"

    def __init__(self, name, description="", *args, **kwargs):
        self._name, self._description, self.args, self.kwargs = name, description, args, kwargs

    def name(self):
        return self._name

    def description(self):
        return self._description

    @property
    def optional(self):
        return bool(self.kwargs.get("optional"))


def _param_class(cls_name, base=_Param):
    return type(cls_name, (base,), {})


class _Layer:
    def __init__(self, path, provider):
        self.path, self.provider = str(path), provider

    def providerType(self):  # noqa: N802
        return self.provider

    def source(self):
        return self.path

    def name(self):
        return self.path.rsplit("/", 1)[-1]

    def subsetString(self):  # noqa: N802
        return ""


class _Crs:
    def __init__(self, text=None):
        self.text = text

    def isValid(self):  # noqa: N802
        return bool(self.text)

    def authid(self):
        return self.text or ""

    def toWkt(self):  # noqa: N802
        return ""


class QgsProcessingException(Exception):
    pass


class QgsProcessingAlgorithm:
    def __init__(self):
        self._defs, self._outputs = {}, {}

    # definitions
    def addParameter(self, p):  # noqa: N802
        assert p.name() not in self._defs, f"parameter {p.name()} defined twice"
        self._defs[p.name()] = p

    def addOutput(self, o):  # noqa: N802
        self._outputs[o.name()] = o

    def parameterDefinition(self, name):  # noqa: N802
        return self._defs.get(name)

    def parameterDefinitions(self):  # noqa: N802
        return list(self._defs.values())

    # values
    def _value(self, parameters, name):
        assert name in self._defs, f"parameter {name} read but not defined"
        v = parameters.get(name)
        return self._defs[name].kwargs.get("defaultValue") if v is None else v

    def parameterAsString(self, parameters, name, context):  # noqa: N802
        v = self._value(parameters, name)
        return "" if v is None else str(v)

    def parameterAsInt(self, parameters, name, context):  # noqa: N802
        return int(self._value(parameters, name))

    def parameterAsDouble(self, parameters, name, context):  # noqa: N802
        return float(self._value(parameters, name))

    def parameterAsEnum(self, parameters, name, context):  # noqa: N802
        return int(self._value(parameters, name) or 0)

    def parameterAsBoolean(self, parameters, name, context):  # noqa: N802
        return bool(self._value(parameters, name))

    def parameterAsFile(self, parameters, name, context):  # noqa: N802
        v = self._value(parameters, name)
        return "" if v is None else str(v)

    parameterAsFileOutput = parameterAsFile  # noqa: N815
    parameterAsOutputLayer = parameterAsFile  # noqa: N815

    def parameterAsRasterLayer(self, parameters, name, context):  # noqa: N802
        v = self._value(parameters, name)
        return None if v is None else _Layer(v, "gdal")

    def parameterAsVectorLayer(self, parameters, name, context):  # noqa: N802
        v = self._value(parameters, name)
        return None if v is None else _Layer(v, "ogr")

    def parameterAsLayerList(self, parameters, name, context):  # noqa: N802
        return [_Layer(v, "ogr") for v in (self._value(parameters, name) or [])]

    def parameterAsCrs(self, parameters, name, context):  # noqa: N802
        return _Crs(self._value(parameters, name))

    def parameterAsFields(self, parameters, name, context):  # noqa: N802
        v = self._value(parameters, name)
        return [] if not v else [v]


class _Registry:
    @staticmethod
    def instance():
        return _Registry()

    def decodeUri(self, provider, uri):  # noqa: N802
        return {"path": uri}


class _Context:
    class LayerDetails:
        def __init__(self, *args):
            self.args = args

    def project(self):
        return None


def module() -> types.ModuleType:
    """A ``qgis.core`` module object with every name the plugin imports."""
    core = types.ModuleType("qgis.core")
    names = ["QgsProcessingParameterBoolean", "QgsProcessingParameterCrs", "QgsProcessingParameterEnum",
             "QgsProcessingParameterField", "QgsProcessingParameterFile", "QgsProcessingParameterFileDestination",
             "QgsProcessingParameterFolderDestination", "QgsProcessingParameterMultipleLayers",
             "QgsProcessingParameterNumber", "QgsProcessingParameterPoint", "QgsProcessingParameterRasterDestination",
             "QgsProcessingParameterRasterLayer", "QgsProcessingParameterString", "QgsProcessingParameterVectorLayer",
             "QgsProcessingOutputBoolean", "QgsProcessingOutputFile", "QgsProcessingOutputNumber"]
    for n in names:
        setattr(core, n, _param_class(n))
    core.QgsProcessing = types.SimpleNamespace(TypeVectorAnyGeometry=-1, TypeVectorPoint=0, TypeVectorLine=1,
                                               TypeVectorPolygon=2, TypeRaster=3)
    core.QgsProcessingAlgorithm = QgsProcessingAlgorithm
    core.QgsProcessingException = QgsProcessingException
    core.QgsProcessingContext = _Context
    core.QgsProcessingLayerPostProcessorInterface = type("QgsProcessingLayerPostProcessorInterface", (), {})
    core.QgsProviderRegistry = _Registry
    core.QgsCoordinateReferenceSystem = _Crs
    core.QgsLineSymbol = type("QgsLineSymbol", (), {"createSimple": staticmethod(lambda props: props)})
    core.QgsSingleSymbolRenderer = type("QgsSingleSymbolRenderer", (), {"__init__": lambda self, s: None})
    return core


@contextlib.contextmanager
def installed(plugin_dir):
    """Import ``lrnav_geo.algorithms`` from ``plugin_dir`` against the stub; restore ``sys.modules`` after."""
    saved = {k: sys.modules[k] for k in list(sys.modules) if k == "qgis" or k.startswith(("qgis.", "lrnav_geo"))}
    for k in saved:
        del sys.modules[k]
    qgis = types.ModuleType("qgis")
    qgis.core = module()
    sys.modules["qgis"], sys.modules["qgis.core"] = qgis, qgis.core
    sys.path.insert(0, str(plugin_dir))
    try:
        import lrnav_geo.algorithms as algorithms
        yield algorithms
    finally:
        sys.path.remove(str(plugin_dir))
        for k in [k for k in sys.modules if k == "qgis" or k.startswith(("qgis.", "lrnav_geo"))]:
            del sys.modules[k]
        sys.modules.update(saved)
