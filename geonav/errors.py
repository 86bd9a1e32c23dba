"""One exception tree for lrnav-geo.

Every error a user can cause derives from :class:`GeonavError`; subclasses also inherit the builtin
a caller would expect, so ``except ValueError`` keeps working. Messages name the file, the bad value
and the fix, on one line: the CLI prints ``str(exc)`` and exits 1.
"""


class GeonavError(Exception):
    """Root of all lrnav-geo errors."""

    def __init__(self, *args: object, param: str | None = None) -> None:
        super().__init__(*args)
        self.param = param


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
