"""Average overviews built from the blocks as they are written, so finishing a COG never re-reads it.

GDAL's ``BuildOverviews`` reads the whole full-resolution file back (decompressing it) to average it
down; for a classification that pass took about as long as compressing the output. Here every block
handed to :meth:`BlockOverviews.add` is averaged down in memory, level by level, the way GDAL does it
(level ``2f`` from level ``f``; a coarse pixel is the mean of the valid pixels under it, nodata where
there is none; integer data rounded to nearest; or, for class masks, ``nearest``: the pixel at the
middle of each ``f x f`` cell), and written into one uncompressed, sparse GeoTIFF per level (a block of
the full resolution that was never written is left out of every level too: it reads as nodata).
:meth:`BlockOverviews.attach` then returns a VRT of the full-resolution file that lists those files
as its overviews; GDAL's COG driver copies them (``OVERVIEWS=FORCE_USE_EXISTING``) instead of
computing them, and the result is an ordinary COG.

This only works when every block starts on a multiple of the largest overview factor (otherwise a
coarse pixel would straddle two blocks); :meth:`accepts` says whether a window does, and the writer
falls back to GDAL's own overview building when one does not.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from typing import Sequence

import numpy as np
import rasterio
import rasterio.shutil
from affine import Affine

from geonav.grid import RasterGrid, Window

__all__ = ["BlockOverviews", "mosaic_overview_factor", "write_mosaic_overview"]


class BlockOverviews:
    """Average overview levels of a raster written block by block.

    Parameters
    ----------
    base_path : str
        The full-resolution (temporary) GeoTIFF; the levels are written beside it as
        ``<base_path>.ovr<factor>.tif``.
    grid : RasterGrid
        Grid of the full-resolution raster.
    factors : sequence of int
        Overview factors, powers of two in increasing order (e.g. ``[2, 4, 8]``).
    count : int
    dtype : str
    nodata : float or int, optional
        Pixels with this value (NaN included) do not enter the averages.
    """

    def __init__(self, base_path: str, grid: RasterGrid, factors: Sequence[int], *, count: int, dtype: str,
                 nodata: float | int | None, resampling: str = "average") -> None:
        self.base_path = base_path
        self.grid = grid
        self.factors = [int(f) for f in factors]
        if any(f & (f - 1) or f < 2 for f in self.factors) or self.factors != sorted(self.factors):
            raise ValueError(f"overview factors {self.factors} must be increasing powers of two")
        if resampling not in ("average", "nearest"):
            raise ValueError(f"overview resampling {resampling!r} is not average or nearest")
        self.resampling = resampling
        self.count, self.dtype, self.nodata = count, np.dtype(dtype), nodata
        self.paths = [f"{base_path}.ovr{f}.tif" for f in self.factors]
        self._ds = []

    def accepts(self, window: Window) -> bool:
        """Whether ``window`` starts on the coarsest level's pixel grid and ends on it or at the raster edge."""
        f = self.factors[-1] if self.factors else 1
        end_r, end_c = window.row_off + window.height, window.col_off + window.width
        return (window.row_off % f == 0 and window.col_off % f == 0
                and (end_r % f == 0 or end_r == self.grid.height) and (end_c % f == 0 or end_c == self.grid.width))

    def open(self) -> "BlockOverviews":
        for f, path in zip(self.factors, self.paths):
            h, w = -(-self.grid.height // f), -(-self.grid.width // f)
            prof = dict(driver="GTiff", height=h, width=w, count=self.count, dtype=self.dtype.name,
                        crs=self.grid.crs.to_wkt(), transform=self.grid.transform @ Affine.scale(f),
                        BIGTIFF="IF_SAFER", SPARSE_OK="TRUE", tiled=h >= 16 and w >= 16, blockxsize=256,
                        blockysize=256)
            if self.nodata is not None:
                prof["nodata"] = self.nodata
            self._ds.append(rasterio.open(path, "w", **prof))
        return self

    def add(self, data: np.ndarray, window: Window) -> None:
        """Average ``data`` ``(C, h, w)`` at ``window`` (see :meth:`accepts`) into every level."""
        level = data
        prev = 1
        for f, ds in zip(self.factors, self._ds):
            if self.resampling == "nearest":  # the pixel at the middle of each f x f cell (the block's last at its edge)
                rows = np.minimum(np.arange(0, data.shape[1], f) + f // 2, data.shape[1] - 1)
                cols = np.minimum(np.arange(0, data.shape[2], f) + f // 2, data.shape[2] - 1)
                level = data[:, rows][:, :, cols]
            else:
                level = _halve_until(level, f // prev, self.nodata)
            prev = f
            r0, c0 = window.row_off // f, window.col_off // f
            ds.write(level, window=rasterio.windows.Window(c0, r0, level.shape[2], level.shape[1]))

    def close(self) -> None:
        for ds in self._ds:
            ds.close()
        self._ds = []

    def remove(self) -> None:
        self.close()
        for p in self.paths:
            if os.path.exists(p):
                os.remove(p)

    def attach(self, vrt_path: str) -> str:
        """Write ``vrt_path``: the full-resolution file with the levels as its overviews (all metadata kept)."""
        self.close()
        rasterio.shutil.copy(self.base_path, vrt_path, driver="VRT")
        tree = ET.parse(vrt_path)
        root = tree.getroot()
        for band in root.findall("VRTRasterBand"):
            for path in self.paths:
                ov = ET.SubElement(band, "Overview")
                ET.SubElement(ov, "SourceFilename", relativeToVRT="0").text = os.path.abspath(path)
                ET.SubElement(ov, "SourceBand").text = band.get("band")
        tree.write(vrt_path)
        return vrt_path


def _halve_until(a: np.ndarray, k: int, nodata) -> np.ndarray:
    """``k`` (a power of two) halvings of ``(C, h, w)``: each a 2 x 2 mean of the valid pixels."""
    while k > 1:
        a = _halve(a, nodata)
        k //= 2
    return a


def _halve(a: np.ndarray, nodata) -> np.ndarray:
    """One 2 x 2 halving: the mean of the valid pixels of each cell (NaN, or ``nodata``, where none is).

    Four strided views summed in float32 (a masked sum and count only where something is missing):
    ``np.nanmean`` over a reshaped copy did the same about 5x slower and was most of the writer's CPU.
    """
    C, h, w = a.shape
    h2, w2 = -(-h // 2), -(-w // 2)
    x = a if a.dtype == np.float32 else a.astype(np.float32)
    if h % 2 or w % 2:  # a partial last row/column: its coarse pixel averages what is there
        x = np.pad(x, ((0, 0), (0, h2 * 2 - h), (0, w2 * 2 - w)), constant_values=np.nan)
    q = (x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2])
    miss = [np.isnan(v) for v in q] if (a.dtype.kind == "f" or h % 2 or w % 2) else None
    if nodata is not None and not (isinstance(nodata, float) and np.isnan(nodata)):
        eq = [v == np.float32(nodata) for v in q]
        miss = eq if miss is None else [m | e for m, e in zip(miss, eq)]
    if miss is None or not any(m.any() for m in miss):
        m = (q[0] + q[1]) + (q[2] + q[3])
        m *= np.float32(0.25)
    else:
        s = np.zeros(q[0].shape, np.float32)
        n = np.zeros(q[0].shape, np.float32)
        for v, mm in zip(q, miss):
            s += np.where(mm, np.float32(0), v)
            n += ~mm
        with np.errstate(invalid="ignore", divide="ignore"):
            m = s / n  # 0 / 0: NaN, a cell with no valid pixel
    if a.dtype.kind == "f":
        if nodata is not None and not np.isnan(nodata):
            m = np.where(np.isnan(m), np.float32(nodata), m)
        return m.astype(a.dtype, copy=False)
    fill = nodata if nodata is not None else 0
    return np.where(np.isnan(m), fill, np.floor(m + 0.5)).astype(a.dtype)


def mosaic_overview_factor(windows: Sequence[Window], *, block_px: int = 256) -> int:
    """The overview factor of a mosaic's overview COG: the smallest power of two (at least 2) at which its
    median tile is at most ``block_px`` across (one block per tile: zoomed out that far, a viewer reads
    one file instead of every tile's)."""
    sides = sorted(max(w.height, w.width) for w in windows if w.height and w.width) or [block_px]
    side = sides[len(sides) // 2]
    f = 2
    while side / f > block_px and f < 4096:
        f *= 2
    return f


def write_mosaic_overview(vrt_path: str, out_path: str, *, factor: int, windows: Sequence[Window],
                          block_px: int = 512) -> str:
    """Write a COG of a VRT mosaic at ``1/factor`` of its resolution (with its own overviews); returns its path.

    Block by block over the coarse grid, each block read from the mosaic with GDAL's ``average``
    resampling (GDAL reads the tiles' own overviews); blocks no tile covers (``windows``: the tiles'
    rectangles on the mosaic) are not read and stay unwritten (nodata). Band names, nodata, scales and
    metadata are those of the mosaic.
    """
    from rasterio.enums import Resampling as R

    from geonav.io.geotiff import GeoTiffWriter
    from geonav.io.rasters import grid_of

    with rasterio.open(vrt_path) as ds:
        grid = grid_of(ds, path=vrt_path)
        h, w = -(-grid.height // factor), -(-grid.width // factor)
        coarse = RasterGrid(h, w, grid.transform @ Affine.scale(factor), grid.crs)
        nodata = ds.nodata
        covered = np.zeros((-(-h // block_px), -(-w // block_px)), dtype=bool)
        step = block_px * factor
        for win in windows:
            if win.height and win.width:
                covered[win.row_off // step:(win.row_off + win.height - 1) // step + 1,
                        win.col_off // step:(win.col_off + win.width - 1) // step + 1] = True
        tags = {k: v for k, v in ds.tags().items()}
        tags["lrnav_overview_of"] = os.path.basename(vrt_path)
        tags["lrnav_overview_factor"] = str(factor)
        data_px = int(covered.sum()) * block_px * block_px
        with GeoTiffWriter(out_path, coarse, count=ds.count, dtype=ds.dtypes[0], nodata=nodata,
                           band_names=[d or "" for d in ds.descriptions], geotiff_tile_px=block_px, cog=True,
                           tags=tags, scales=ds.scales, offsets=ds.offsets, compress="zstd", level=1,
                           data_px=data_px, skip_empty=True) as out:
            for bi, bj in np.argwhere(covered):
                r0, c0 = int(bi) * block_px, int(bj) * block_px
                bh, bw = min(block_px, h - r0), min(block_px, w - c0)
                y0, x0 = r0 * factor, c0 * factor  # the last row/column of blocks: what is left of the mosaic
                src = rasterio.windows.Window(x0, y0, min(bw * factor, grid.width - x0),
                                              min(bh * factor, grid.height - y0))
                data = ds.read(window=src, out_shape=(ds.count, bh, bw), resampling=R.average)
                out.write(data, Window(r0, c0, bh, bw))
    return out_path
