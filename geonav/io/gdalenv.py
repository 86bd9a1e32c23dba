"""GDAL settings that keep block-by-block processing in bounded memory.

GDAL's raster block cache defaults to 5 % of the machine's RAM; a pipeline that streams a scene through
it (reading input tiles, writing output tiles, building overviews, rewriting as COG) would otherwise
grow with the scene up to that size. :func:`bounded_gdal_cache` caps it for the duration of a task.
"""
from __future__ import annotations

import contextlib
import math
from typing import Iterator

__all__ = ["bounded_gdal_cache", "block_row_cache_mb", "DEFAULT_GDAL_CACHE_MB", "MIN_GDAL_CACHE_MB"]

#: block cache used while classifying: a few 512 x 512 blocks of input and output (the most
#: :func:`block_row_cache_mb` gives)
DEFAULT_GDAL_CACHE_MB = 64
#: the least :func:`block_row_cache_mb` gives
MIN_GDAL_CACHE_MB = 16


def block_row_cache_mb(*, in_width: int, in_rows: int, in_tile_rows: int, in_bytes_px: int, out_width: int,
                       out_rows: int, out_bytes_px: int, cap_mb: int = DEFAULT_GDAL_CACHE_MB,
                       floor_mb: int = MIN_GDAL_CACHE_MB) -> int:
    """The block cache a row-major block loop needs, in MB, within ``[floor_mb, cap_mb]``.

    The next row of blocks re-reads the input tiles its halo shares with this one: up to two rows of
    input tiles (``in_tile_rows`` image rows each, ``in_bytes_px`` bytes per pixel over all bands)
    across the image must stay cached, plus the few input blocks in flight (``in_rows`` square each)
    and the output blocks being written (``out_rows`` square, ``out_bytes_px`` bytes per pixel over
    every output file; an output tile evicted before it is complete is written and read back
    uncompressed, which costs little). Measured on a 10 000 px wide image: through 24 MB each input
    tile is decoded once, through 16 MB reading takes 40 % longer; a larger cache only adds memory
    that grows with the scene (docs/benchmarks.md, issue 14, fourth pass).
    """
    need = (2 * in_tile_rows * in_width * in_bytes_px + 4 * in_rows * in_rows * in_bytes_px
            + 2 * out_rows * out_rows * out_bytes_px) * 1.25
    return int(min(cap_mb, max(floor_mb, math.ceil(need / 2 ** 20))))


@contextlib.contextmanager
def bounded_gdal_cache(cache_mb: int = DEFAULT_GDAL_CACHE_MB) -> Iterator[None]:
    """Run the enclosed GDAL work with the block cache capped at ``cache_mb`` megabytes."""
    import rasterio
    with rasterio.Env(GDAL_CACHEMAX=int(cache_mb) * 1024 * 1024):
        yield
