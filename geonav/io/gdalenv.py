"""GDAL settings that keep block-by-block processing in bounded memory.

GDAL's raster block cache defaults to 5 % of the machine's RAM; a pipeline that streams a scene through
it (reading input tiles, writing output tiles, building overviews, rewriting as COG) would otherwise
grow with the scene up to that size. :func:`bounded_gdal_cache` caps it for the duration of a task.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

__all__ = ["bounded_gdal_cache", "DEFAULT_GDAL_CACHE_MB"]

#: block cache used while classifying: a few 512 x 512 blocks of input and output
DEFAULT_GDAL_CACHE_MB = 64


@contextlib.contextmanager
def bounded_gdal_cache(cache_mb: int = DEFAULT_GDAL_CACHE_MB) -> Iterator[None]:
    """Run the enclosed GDAL work with the block cache capped at ``cache_mb`` megabytes."""
    import rasterio
    with rasterio.Env(GDAL_CACHEMAX=int(cache_mb) * 1024 * 1024):
        yield
