"""GDAL VRT mosaics: many GeoTIFF tiles on one pixel grid read as one raster.

A VRT (GDAL's Virtual Raster format, https://gdal.org/drivers/raster/vrt.html) is an XML file that
places each tile's pixels at an integer offset of one mosaic grid; GDAL reads any window of it from
the tiles it touches. We write the XML ourselves (rasterio bundles GDAL but not ``gdalbuildvrt``),
with the same structure ``gdalbuildvrt`` writes: one ``SimpleSource`` per tile and band, a
``NoDataValue`` when the tiles have one, else a mask band from the tiles' masks, so that pixels no tile
covers are nodata rather than zeros. GDAL itself then opens and reads the file.

:func:`vrt_tiles` reads the tile rectangles (``DstRect``) back out of a VRT, so a user's VRT can be
processed tile by tile; file names found in it are only ever used as *names*, never as places to write.
"""
from __future__ import annotations

import contextlib
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Iterator, Mapping, Sequence
from xml.sax.saxutils import escape, quoteattr

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["VrtSource", "vrt_xml", "write_vrt", "vrt_in_memory", "vrt_tiles", "raster_metadata", "remove_stale_mosaics"]

_GDAL_TYPES = {"uint8": "Byte", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32", "int32": "Int32",
               "float32": "Float32", "float64": "Float64"}


@dataclass(frozen=True)
class VrtSource:
    """One tile of a mosaic: its file and where its pixels go on the mosaic grid.

    Attributes
    ----------
    path : str
        The tile file; written relative to the VRT's folder when ``relative`` is true.
    window : Window
        The tile's rectangle on the mosaic grid (pixels), the tile's full extent.
    relative : bool
    """

    path: str
    window: Window
    relative: bool = False


def _number(v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(float(v)) if isinstance(v, float) else str(v)


def vrt_xml(grid: RasterGrid, sources: Sequence[VrtSource], *, count: int, dtype: str,
            nodata: float | None = None, mask_from_sources: bool = False,
            band_names: Sequence[str] | None = None, color_interp: Sequence[str] | None = None,
            scales: Sequence[float] | None = None, offsets: Sequence[float] | None = None,
            metadata: Mapping[str, str] | None = None, block_px: int = 512,
            overview: VrtSource | None = None) -> str:
    """The XML text of a VRT mosaic.

    Parameters
    ----------
    grid : RasterGrid
        The mosaic grid.
    sources : sequence of VrtSource
        Later sources are drawn over earlier ones where they overlap (GDAL's rule).
    count, dtype : int, str
        Bands per tile and their numpy dtype name.
    nodata : float, optional
        The tiles' nodata value; uncovered pixels read as it.
    mask_from_sources : bool
        Without ``nodata``: add a dataset mask built from each tile's mask of band 1 (all valid inside
        tiles without a mask), so uncovered pixels are masked out.
    band_names, color_interp, scales, offsets : per band, optional
    metadata : mapping, optional
        Dataset metadata items (e.g. the ``lrnav_*`` tags of the tiles).
    overview : VrtSource, optional
        A raster of the whole mosaic at a coarser resolution (same bands), listed as every band's
        overview: GDAL (and QGIS) read it instead of the tiles when zoomed out.
    """
    return "".join(_vrt_chunks(grid, sources, count=count, dtype=dtype, nodata=nodata,
                               mask_from_sources=mask_from_sources, band_names=band_names,
                               color_interp=color_interp, scales=scales, offsets=offsets, metadata=metadata,
                               block_px=block_px, overview=overview))


def _vrt_chunks(grid: RasterGrid, sources: Sequence[VrtSource], *, count: int, dtype: str,
                nodata: float | None = None, mask_from_sources: bool = False,
                band_names: Sequence[str] | None = None, color_interp: Sequence[str] | None = None,
                scales: Sequence[float] | None = None, offsets: Sequence[float] | None = None,
                metadata: Mapping[str, str] | None = None, block_px: int = 512,
                overview: VrtSource | None = None) -> Iterator[str]:
    """:func:`vrt_xml` as pieces of text (a 10^5-tile mosaic is written without holding all of it)."""
    if dtype not in _GDAL_TYPES:
        raise InputError(f"tiles of type {dtype} cannot be mosaicked; use uint8, integer or float tiles")
    if not sources:
        raise InputError("a VRT mosaic needs at least one tile")
    gdal_type = _GDAL_TYPES[dtype]
    t = grid.transform
    head = [f'<VRTDataset rasterXSize="{grid.width}" rasterYSize="{grid.height}">',
            f'  <SRS dataAxisToSRSAxisMapping="1,2">{escape(grid.crs.to_wkt())}</SRS>',
            f"  <GeoTransform>{t.c!r}, {t.a!r}, {t.b!r}, {t.f!r}, {t.d!r}, {t.e!r}</GeoTransform>"]
    if metadata:
        head.append("  <Metadata>")
        head += [f"    <MDI key={quoteattr(str(k))}>{escape(str(v))}</MDI>" for k, v in metadata.items()]
        head.append("  </Metadata>")
    yield "\n".join(head) + "\n"
    # the part of each source's XML that does not depend on the band, built once
    parts = []
    for s in sources:
        w = s.window
        parts.append((f'<SourceFilename relativeToVRT="{int(s.relative)}">{escape(s.path)}</SourceFilename>',
                      f'RasterXSize="{w.width}" RasterYSize="{w.height}"',
                      f'BlockXSize="{min(block_px, w.width)}" BlockYSize="{min(block_px, w.height)}"/>',
                      f'<SrcRect xOff="0" yOff="0" xSize="{w.width}" ySize="{w.height}"/>'
                      f'<DstRect xOff="{w.col_off}" yOff="{w.row_off}" xSize="{w.width}" ySize="{w.height}"/>'))

    def simple_sources(indent: str, band: str, source_type: str) -> Iterator[str]:
        batch = []
        for fname, size, block, rects in parts:
            batch.append(f"{indent}<SimpleSource>{fname}<SourceBand>{band}</SourceBand>"
                         f'<SourceProperties {size} DataType="{source_type}" {block}{rects}</SimpleSource>\n')
            if len(batch) >= 4096:
                yield "".join(batch)
                batch = []
        if batch:
            yield "".join(batch)

    for b in range(1, count + 1):
        lines = [f'  <VRTRasterBand dataType="{gdal_type}" band="{b}">']
        if band_names and band_names[b - 1]:
            lines.append(f"    <Description>{escape(band_names[b - 1])}</Description>")
        if nodata is not None:
            lines.append(f"    <NoDataValue>{_number(nodata)}</NoDataValue>")
        if color_interp and color_interp[b - 1]:
            lines.append(f"    <ColorInterp>{escape(color_interp[b - 1])}</ColorInterp>")
        if offsets is not None:
            lines.append(f"    <Offset>{_number(float(offsets[b - 1]))}</Offset>")
        if scales is not None:
            lines.append(f"    <Scale>{_number(float(scales[b - 1]))}</Scale>")
        if overview is not None:
            lines.append(f'    <Overview><SourceFilename relativeToVRT="{int(overview.relative)}">'
                         f"{escape(overview.path)}</SourceFilename><SourceBand>{b}</SourceBand></Overview>")
        yield "\n".join(lines) + "\n"
        yield from simple_sources("    ", str(b), gdal_type)
        yield "  </VRTRasterBand>\n"
    if nodata is None and mask_from_sources:
        yield "  <MaskBand>\n    <VRTRasterBand dataType=\"Byte\">\n"
        yield from simple_sources("      ", "mask,1", "Byte")
        yield "    </VRTRasterBand>\n  </MaskBand>\n"
    yield "</VRTDataset>\n"


def write_vrt(path: str | os.PathLike, grid: RasterGrid, sources: Sequence[VrtSource], **kwargs) -> str:
    """Write a VRT mosaic atomically (see :func:`vrt_xml` for the options), piece by piece; returns the path."""
    from geonav.io.atomic import atomic_path
    path = os.fspath(path)
    chunks = _vrt_chunks(grid, sources, **kwargs)
    first = next(chunks)  # argument errors before any file is created
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(first)
            for c in chunks:
                f.write(c)
    return path


@contextlib.contextmanager
def vrt_in_memory(grid: RasterGrid, sources: Sequence[VrtSource], **kwargs) -> Iterator[str]:
    """A VRT mosaic in GDAL's memory file system (``/vsimem/``), for the enclosed block; yields its path.

    Source paths must be absolute (the file has no folder to be relative to)."""
    from rasterio.io import MemoryFile
    with MemoryFile(vrt_xml(grid, sources, **kwargs).encode("utf-8"), ext=".vrt") as mf:
        yield mf.name


def vrt_tiles(path: str | os.PathLike) -> list[tuple[str, Window]]:
    """The tiles of a VRT: ``(source file as written in the VRT, rectangle on the VRT grid)``.

    Read from the first band's sources (``SimpleSource``/``ComplexSource``/``AveragedSource``
    ``DstRect``). Sources with fractional or resampled rectangles are refused: such a VRT is not a
    mosaic of tiles on one grid.

    Raises
    ------
    InputError
        The file is not a VRT, has no sources, or a source is resampled.
    """
    path = os.fspath(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise InputError(f"{path}: not a readable GDAL VRT ({exc}); check the file (gdalinfo {path})") from None
    band = root.find("VRTRasterBand")
    if root.tag != "VRTDataset" or band is None:
        raise InputError(f"{path}: not a GDAL VRT mosaic (no VRTRasterBand); build one with gdalbuildvrt")
    out = []
    for src in band:
        if not src.tag.endswith("Source"):
            continue
        name = (src.findtext("SourceFilename") or "").strip()
        dst, rect = src.find("DstRect"), src.find("SrcRect")
        if not name or dst is None:
            continue
        try:
            d = [float(dst.get(k)) for k in ("yOff", "xOff", "ySize", "xSize")]
            s = [float(rect.get(k)) for k in ("ySize", "xSize")] if rect is not None else d[2:]
        except (TypeError, ValueError):
            raise InputError(f"{path}: source {name} has an incomplete DstRect; rebuild the VRT with gdalbuildvrt") from None
        if any(v != round(v) for v in d) or s != d[2:]:
            raise InputError(f"{path}: source {name} is resampled or placed at a fractional pixel, so the VRT is not "
                             f"a mosaic of tiles on one grid; rebuild it with gdalbuildvrt from tiles of one resolution")
        out.append((name, Window(*(int(round(v)) for v in d))))
    if not out:
        raise InputError(f"{path}: the VRT has no tile sources; build one with gdalbuildvrt")
    return out


def raster_metadata(path: str | os.PathLike) -> tuple[dict, str, tuple[str, ...]]:
    """``(dataset tags, dtype of band 1, band descriptions)`` of a raster, to describe a mosaic of its kind."""
    import rasterio
    with rasterio.open(path) as ds:
        return ds.tags(), ds.dtypes[0], tuple(d or "" for d in ds.descriptions)


def remove_stale_mosaics(folder: str | os.PathLike, keep: set[str]) -> None:
    """Remove the batch mosaics (``probs[-gN].vrt``, ``cost[-gN].vrt|qml|png``, ``*.overview.tif``) of an
    earlier run of the folder that are not in ``keep`` (e.g. ``probs.vrt`` once the inputs form two groups)."""
    import re
    for n in os.listdir(folder):
        if re.fullmatch(r"(probs|cost)(-g\d+)?\.(vrt|qml|png|overview\.tif)", n) and n not in keep:
            os.remove(os.path.join(folder, n))
