"""One exception tree for lrnav-geo.

Every error a user can cause derives from :class:`GeonavError`; subclasses also inherit the builtin
a caller would expect, so ``except ValueError`` keeps working. Messages name the file, the bad value
and the fix, on one line.

The library speaks in *parameters*, never in command-line options: a message refers to a parameter
as its Python name between single backticks (```labels_crs```), and the error carries the parameter
at fault in :attr:`GeonavError.param`. The command line renders the same message with its option
names (:meth:`GeonavError.render`): a Python caller reads "pass `labels_crs` EPSG:xxxx", a terminal
user reads the same sentence with the command's option for ``labels_crs``.

>>> from geonav.errors import InputError
>>> exc = InputError("labels.gpkg has no CRS; pass `labels_crs` EPSG:xxxx", param="labels_crs")
>>> exc.param
'labels_crs'
>>> exc.render(lambda name: "<" + name.replace("_", "-") + ">")   # the CLI passes its option names
'labels.gpkg has no CRS; pass <labels-crs> EPSG:xxxx'
>>> isinstance(exc, ValueError)
True
"""
from __future__ import annotations

import re
from typing import Callable

__all__ = ["GeonavError", "InputError", "RasterReadError", "VectorReadError", "MissingCRS",
           "UnsupportedGeoreference", "ExtentError", "ClassNameError", "DatasetError", "ModelFileError",
           "ConfigError", "NoRouteError", "CacheError", "OutputError", "PARAM_REF",
           "with_param_renamed"]

#: A parameter reference inside a message: a Python name between single backticks (not a ``:role:`x```).
PARAM_REF = re.compile(r"(?<![:`\w])`([A-Za-z_][A-Za-z0-9_]*)`(?!`)")


class GeonavError(Exception):
    """Root of all lrnav-geo errors (see the module docstring for an example).

    Parameters
    ----------
    message : str
        One line naming the file, the bad value and the fix; parameters appear as ```name```.
    param : str, optional
        The library parameter at fault (e.g. ``"labels_crs"``). Defaults to the first parameter the
        message names, or None.
    """

    def __init__(self, *args: object, param: str | None = None) -> None:
        super().__init__(*args)
        if param is None and args and isinstance(args[0], str):
            m = PARAM_REF.search(args[0])
            param = m.group(1) if m else None
        self.param = param

    def params(self) -> list[str]:
        """Every parameter the message names, in order (``param`` first if it is not named)."""
        names = PARAM_REF.findall(str(self))
        if self.param and self.param not in names:
            names.insert(0, self.param)
        return names

    def render(self, name_of: Callable[[str], str]) -> str:
        """The message with each ```param``` replaced by ``name_of(param)`` (e.g. a CLI flag)."""
        return PARAM_REF.sub(lambda m: name_of(m.group(1)), str(self))

    def __reduce__(self):  # keep ``param`` across pickling (dask workers, process pools)
        return (_rebuild, (type(self), self.args, self.param))


def _rebuild(cls, args, param):
    return cls(*args, param=param)


def with_param_renamed(exc: GeonavError, old: str, new: str) -> GeonavError:
    """``exc`` with its ```old``` references (and ``param``) as ```new```: a function that passes its own
    parameter ``new`` on as a callee's ``old`` (``image_crs`` as the image opener's ``crs``) names its own."""
    if old not in exc.params():
        return exc
    text = PARAM_REF.sub(lambda m: f"`{new}`" if m.group(1) == old else m.group(0), str(exc))
    return type(exc)(text, param=new if exc.param in (None, old) else exc.param)


class InputError(GeonavError, ValueError):
    """A user-supplied value or file content is unusable."""


class RasterReadError(GeonavError, OSError):
    """A raster cannot be opened or read."""


class VectorReadError(GeonavError, OSError):
    """A vector file cannot be opened or read."""


class MissingCRS(InputError):
    """A raster or vector layer has no coordinate reference system."""


class UnsupportedGeoreference(InputError):
    """A raster is rotated, sheared or georeferenced only by GCPs."""


class ExtentError(InputError):
    """Two datasets do not overlap, or a point lies outside a raster."""


class ClassNameError(InputError):
    """A class name or class value is unknown or inconsistent."""


class DatasetError(InputError):
    """A training-set file is missing, corrupt or inconsistent."""


class ModelFileError(GeonavError, OSError):
    """A model file is not a model, is truncated, or does not fit the input."""


class ConfigError(InputError):
    """A mission profile or other configuration is invalid."""


class NoRouteError(GeonavError, RuntimeError):
    """No route exists between two waypoints."""


class CacheError(GeonavError, OSError):
    """The block cache cannot be used."""


class MemoryFileError(InputError):
    """A pattern-memory file is not one, is damaged, or belongs to another model."""


class OutputError(GeonavError, OSError):
    """An output cannot be written: its folder is read-only, the disk is full, the file too large."""
