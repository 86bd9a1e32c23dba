"""Bands from separate files: one GDAL VRT that stacks single-band rasters (R, G, B, NIR ...) as one image.

Satellite products often ship one GeoTIFF per band. :func:`stack_bands` writes a small VRT (GDAL's
XML virtual raster; nothing is copied) whose band ``i`` is band 1 of file ``i``, with a band
description (``red``, ``green``, ``blue``, ``nir`` or the name given) and the matching colour
interpretation, so that every command reads it as one multi-band image and a model records what its
bands are. It is what ``gdalbuildvrt -separate stack.vrt R.tif G.tif B.tif N.tif`` builds (plus the
band names), without needing the GDAL command-line tools. The files must share one grid (size,
transform, CRS) and data type; nodata values are carried per band.
"""
from __future__ import annotations

import os
import re
from typing import Sequence
from xml.sax.saxutils import escape

import rasterio

from geonav.errors import InputError
from geonav.io.rasters import grid_of

__all__ = ["stack_bands", "band_name_from_path"]

_HINTS = {"r": "red", "red": "red", "g": "green", "green": "green", "b": "blue", "blue": "blue",
          "n": "nir", "nir": "nir", "nir1": "nir", "ir": "nir", "re": "rededge", "rededge": "rededge"}
_COLORINTERP = {"red": "Red", "green": "Green", "blue": "Blue", "gray": "Gray", "grey": "Gray",
                "nir": "NIR", "rededge": "RedEdge"}
_GDAL_TYPES = {"uint8": "Byte", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32", "int32": "Int32",
               "float32": "Float32", "float64": "Float64"}


def band_name_from_path(path: str | os.PathLike) -> str:
    """A band name from a file name's last ``_``/``-`` part: ``..._R.tif`` -> ``red``, ``..._N.tif`` -> ``nir``."""
    stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    last = re.split(r"[_\-. ]", stem)[-1].lower()
    return _HINTS.get(last, last or stem)


def stack_bands(paths: Sequence[str | os.PathLike], output: str | os.PathLike, *,
                names: Sequence[str] | None = None) -> str:
    """Write a VRT stacking band 1 of each file, in order (see the module docstring).

    Parameters
    ----------
    paths : sequence of path-like
        Single-band rasters on one grid (only band 1 of each is used).
    output : path-like
        The ``.vrt`` to write (atomically). Sources are referenced by absolute path.
    names : sequence of str, optional
        Band descriptions; default from the file names (:func:`band_name_from_path`).

    Returns
    -------
    str
        ``output``.

    Raises
    ------
    InputError
        Fewer than one file, names of the wrong count, files on different grids or of different types.
    """
    from geonav.io.atomic import atomic_path

    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise InputError("no band files given; give one single-band raster per band, e.g. R.tif G.tif B.tif N.tif")
    names = list(names) if names is not None else [band_name_from_path(p) for p in paths]
    if len(names) != len(paths):
        raise InputError(f"{len(names)} band names for {len(paths)} band files; give one name per file")
    first = None
    bands_xml = []
    for i, (p, name) in enumerate(zip(paths, names), 1):
        if not os.path.exists(p):
            raise InputError(f"{p}: no such file; check the band file paths")
        with rasterio.open(p) as ds:
            grid = grid_of(ds, path=p)
            dtype, nodata = ds.dtypes[0], ds.nodata
            if ds.count > 1:
                raise InputError(f"{p} has {ds.count} bands; band files must hold one band each (only band 1 "
                                 f"would be used): pick one with gdal_translate -b N {os.path.basename(p)} band.tif")
            block = ds.block_shapes[0]
        if first is None:
            first = (p, grid, dtype)
        else:
            if not grid.same_as(first[1], tol=1e-6):
                raise InputError(f"{p} ({grid!r}) is not on the grid of {first[0]} ({first[1]!r}); band files must "
                                 f"share size, transform and CRS: warp them onto one grid first (gdalwarp -tr -te)")
            if dtype != first[2]:
                raise InputError(f"{p} is {dtype} but {first[0]} is {first[2]}; band files must share one data type "
                                 f"(gdal_translate -ot {_GDAL_TYPES.get(first[2], first[2])})")
        ci = _COLORINTERP.get(name.lower(), "Undefined")
        nd = "" if nodata is None else f"\n    <NoDataValue>{nodata!r}</NoDataValue>"
        bands_xml.append(
            f'  <VRTRasterBand dataType="{_GDAL_TYPES.get(dtype, "Float32")}" band="{i}">\n'
            f"    <Description>{escape(name)}</Description>\n    <ColorInterp>{ci}</ColorInterp>{nd}\n"
            f"    <SimpleSource>\n"
            f'      <SourceFilename relativeToVRT="0">{escape(os.path.abspath(p))}</SourceFilename>\n'
            f"      <SourceBand>1</SourceBand>\n"
            f'      <SourceProperties RasterXSize="{grid.width}" RasterYSize="{grid.height}" '
            f'DataType="{_GDAL_TYPES.get(dtype, "Float32")}" BlockXSize="{block[1]}" BlockYSize="{block[0]}"/>\n'
            f'      <SrcRect xOff="0" yOff="0" xSize="{grid.width}" ySize="{grid.height}"/>\n'
            f'      <DstRect xOff="0" yOff="0" xSize="{grid.width}" ySize="{grid.height}"/>\n'
            f"    </SimpleSource>\n  </VRTRasterBand>\n")
    _, grid, _ = first
    t = grid.transform
    xml = (f'<VRTDataset rasterXSize="{grid.width}" rasterYSize="{grid.height}">\n'
           f"  <SRS>{escape(grid.crs.to_wkt())}</SRS>\n"
           f"  <GeoTransform>{t.c!r}, {t.a!r}, {t.b!r}, {t.f!r}, {t.d!r}, {t.e!r}</GeoTransform>\n"
           + "".join(bands_xml) + "</VRTDataset>\n")
    output = os.fspath(output)
    if not os.path.isdir(os.path.dirname(os.path.abspath(output))):
        raise InputError(f"{output}: output folder does not exist; create it first")
    with atomic_path(output) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(xml)
    return output
