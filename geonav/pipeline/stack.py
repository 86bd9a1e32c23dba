"""``stack``: single-band files (R, G, B, NIR ...) -> one multi-band VRT (see :mod:`geonav.io.bandstack`)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

__all__ = ["StackSummary", "stack_band_files"]


@dataclass(frozen=True)
class StackSummary:
    """What :func:`stack_band_files` wrote."""

    path: str
    height: int
    width: int
    band_names: tuple[str, ...]
    dtype: str


def stack_band_files(paths: Sequence[str | os.PathLike], output: str | os.PathLike, *,
                     names: Sequence[str] | None = None) -> StackSummary:
    """Write a VRT stacking band 1 of each file and read it back (grid, band names, type).

    Raises
    ------
    InputError
        As :func:`geonav.io.bandstack.stack_bands` (files on different grids or types, several bands).
    """
    from geonav.io.bandstack import stack_bands
    from geonav.io.rasters import open_raster

    path = stack_bands(paths, output, names=names)
    with open_raster(path) as src:
        return StackSummary(path=path, height=src.grid.height, width=src.grid.width,
                            band_names=tuple(src.band_names), dtype=str(src.dataset.dtypes[0]))
