"""lrnav-geo: overhead imagery to long-range navigation cost maps and routes.

The public API is the names in ``__all__``, importable from ``geonav`` directly; everything else is
one import deeper (``geonav.core``, ``geonav.io``, ``geonav.ml``, ``geonav.pipeline``). Array
functions take arrays and a :class:`RasterGrid` and return arrays or dataclasses; path functions
(``*_image``, ``*_raster``, ``write_*``) read and write files. Names load lazily (PEP 562), so
``import geonav`` is light and imports torch only when a model function is first used.

>>> import geonav
>>> sorted(geonav.__all__)[:4]
['GeonavError', 'ModelBundle', 'Probabilities', 'RasterGrid']

The library logs through :mod:`logging` and never prints; the ``lrnav-geo`` CLI renders progress.
Errors are :class:`geonav.errors.GeonavError` subclasses whose ``param`` names the parameter at fault.
"""
from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

#: public name -> module that defines it (imported on first access)
_API: dict[str, str] = {
    # georeferencing
    "RasterGrid": "geonav.grid",
    "Window": "geonav.grid",
    # reading
    "open_raster": "geonav.io.rasters",
    "read_labels": "geonav.io.vectors",
    "load_profile": "geonav.io.profiles",
    # labels and training sets
    "burn_labels": "geonav.core.masks",
    "make_dataset": "geonav.pipeline.dataset",
    # models (torch)
    "ModelBundle": "geonav.ml.bundle",
    "load_model": "geonav.ml.bundle",
    "save_model": "geonav.ml.bundle",
    "train_network": "geonav.ml.train",
    # classification and cost
    "Probabilities": "geonav.core.cost",
    "classify_array": "geonav.pipeline.classify",
    "classify_image": "geonav.pipeline.classify",
    "cost_from_probabilities": "geonav.core.cost",
    "recompute_cost": "geonav.pipeline.costmap",
    # routing
    "Route": "geonav.core.route",
    "route_on_array": "geonav.pipeline.route",
    "route_on_raster": "geonav.pipeline.route",
    "route_risk": "geonav.core.risk",
    "write_route": "geonav.io.geojson",
    # exports: ROS 2 Nav2, GPX, KML
    "export_nav2": "geonav.pipeline.export",
    "export_gpx": "geonav.pipeline.export",
    "export_kml": "geonav.pipeline.export",
    # errors
    "GeonavError": "geonav.errors",
}

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'geonav' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # static analysers and IDEs see the real objects
    from geonav.core.cost import Probabilities, cost_from_probabilities
    from geonav.core.masks import burn_labels
    from geonav.core.risk import route_risk
    from geonav.core.route import Route
    from geonav.errors import GeonavError
    from geonav.grid import RasterGrid, Window
    from geonav.io.geojson import write_route
    from geonav.io.profiles import load_profile
    from geonav.io.rasters import open_raster
    from geonav.io.vectors import read_labels
    from geonav.ml.bundle import ModelBundle, load_model, save_model
    from geonav.ml.train import train_network
    from geonav.pipeline.classify import classify_array, classify_image
    from geonav.pipeline.costmap import recompute_cost
    from geonav.pipeline.dataset import make_dataset
    from geonav.pipeline.export import export_gpx, export_kml, export_nav2
    from geonav.pipeline.route import route_on_array, route_on_raster
