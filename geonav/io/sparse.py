"""Where a raster holds data: its blocks that were ever written (sparse GeoTIFFs), or its VRT sources.

A country mosaic is mostly empty between flight strips, and a GeoTIFF written with GDAL's ``SPARSE_OK``
stores nothing for a block that was never written (its offset and byte count are 0; GDAL reads it as
nodata). Reading such a block costs nothing on disk but GDAL still fills it, block after block: a
200 000 x 200 000 px mosaic holding one 1 m tile took 40 minutes to rasterize. :func:`data_coverage`
reads the file's block layout instead (the ``TileByteCounts`` / ``StripByteCounts`` array of its
first image, one read; the same answer as GDAL's per-block ``BLOCK_SIZE_x_y`` items, tested), so a
pipeline can skip every block that holds nothing. A VRT mosaic's data is where its sources are.
Anything else (or a file it cannot parse) counts as data everywhere.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from geonav.grid import Window

__all__ = ["DataCoverage", "data_coverage"]


@dataclass(frozen=True)
class DataCoverage:
    """Which blocks of a raster hold data.

    Attributes
    ----------
    height, width : int
        Raster size (pixels).
    block : (int, int)
        Block height and width (pixels).
    present : ndarray of bool, shape (ceil(height / bh), ceil(width / bw)), or None
        True where a block may hold data; None: everywhere (nothing known).
    """

    height: int
    width: int
    block: tuple[int, int]
    present: np.ndarray | None

    @property
    def full(self) -> bool:
        """Nothing to skip: data may be everywhere."""
        return self.present is None or bool(self.present.all())

    @property
    def fraction(self) -> float:
        """Share of the raster's blocks that hold data."""
        return 1.0 if self.present is None else float(self.present.mean()) if self.present.size else 0.0

    def _summed(self) -> np.ndarray:
        s = getattr(self, "_sat", None)
        if s is None:
            s = np.zeros((self.present.shape[0] + 1, self.present.shape[1] + 1), dtype=np.int64)
            s[1:, 1:] = self.present.astype(np.int64).cumsum(0).cumsum(1)
            object.__setattr__(self, "_sat", s)
        return s

    def any_in(self, window: Window) -> bool:
        """Whether any block under ``window`` (pixels; may reach past the raster) may hold data."""
        if self.present is None:
            return True
        w = window.intersection(Window(0, 0, self.height, self.width))
        if w.height == 0 or w.width == 0:
            return False
        bh, bw = self.block
        r0, r1 = w.row_off // bh, (w.row_off + w.height - 1) // bh + 1
        c0, c1 = w.col_off // bw, (w.col_off + w.width - 1) // bw + 1
        s = self._summed()
        return bool(s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0] > 0)

    def data_px(self) -> int:
        """Pixels in blocks that may hold data (an upper bound of the valid pixels)."""
        if self.present is None:
            return self.height * self.width
        bh, bw = self.block
        n = int(self.present.sum()) * bh * bw
        return min(n, self.height * self.width)


def _full(ds) -> DataCoverage:
    bh, bw = ds.block_shapes[0] if ds.block_shapes else (ds.height, ds.width)
    return DataCoverage(ds.height, ds.width, (int(bh), int(bw)), None)


def data_coverage(dataset) -> DataCoverage:
    """The blocks of an open rasterio dataset that may hold data (see the module docstring).

    A GeoTIFF: the blocks whose byte count is not 0 (in any band of a band-separate file). A VRT
    mosaic: 512-px blocks under its sources' rectangles. Anything else: everything.
    """
    try:
        driver = dataset.driver
        name = dataset.name
    except Exception:  # noqa: BLE001 - a warped VRT or an in-memory dataset: nothing known
        return _full(dataset)
    if driver == "GTiff" and os.path.isfile(name):
        try:
            cov = _tiff_coverage(name, dataset.height, dataset.width)
        except (OSError, ValueError, struct.error):
            cov = None
        if cov is not None:
            return cov
    if driver == "VRT" and os.path.isfile(name):
        return _vrt_coverage(name, dataset.height, dataset.width)
    return _full(dataset)


_TYPES = {3: ("H", 2), 4: ("I", 4), 16: ("Q", 8), 13: ("I", 4), 18: ("Q", 8)}


def _tiff_coverage(path: str, height: int, width: int) -> DataCoverage | None:
    """Coverage from the first IFD's block byte counts (None when the file is not a plain tiled/stripped TIFF
    of that size)."""
    with open(path, "rb") as f:
        head = f.read(16)
        if head[:2] not in (b"II", b"MM"):
            return None
        e = "<" if head[:2] == b"II" else ">"
        magic = struct.unpack(e + "H", head[2:4])[0]
        if magic == 42:
            big, (ifd,) = False, struct.unpack(e + "I", head[4:8])
        elif magic == 43:
            big, (ifd,) = True, struct.unpack(e + "Q", head[8:16])
        else:
            return None
        f.seek(ifd)
        if big:
            (n,) = struct.unpack(e + "Q", f.read(8))
            raw = f.read(20 * n)
        else:
            (n,) = struct.unpack(e + "H", f.read(2))
            raw = f.read(12 * n)
        tags: dict[int, tuple[int, int, bytes]] = {}
        size = 20 if big else 12
        for k in range(n):
            ent = raw[k * size:(k + 1) * size]
            if big:
                tag, typ, count = struct.unpack(e + "HHQ", ent[:12])
                value = ent[12:20]
            else:
                tag, typ, count = struct.unpack(e + "HHI", ent[:8])
                value = ent[8:12]
            tags[tag] = (typ, count, value)

        def values(tag: int) -> np.ndarray | None:
            if tag not in tags:
                return None
            typ, count, value = tags[tag]
            if typ not in _TYPES:
                return None
            code, nbytes = _TYPES[typ]
            total = count * nbytes
            if total <= len(value):
                data = value[:total]
            else:
                (off,) = struct.unpack(e + ("Q" if big else "I"), value)
                f.seek(off)
                data = f.read(total)
                if len(data) != total:
                    raise ValueError("short read")
            return np.frombuffer(data, dtype=np.dtype(code).newbyteorder(e), count=count)

        w, h = values(256), values(257)
        if w is None or h is None or int(w[0]) != width or int(h[0]) != height:
            return None
        planar = values(284)
        spp = values(277)
        separate = planar is not None and int(planar[0]) == 2
        bands = int(spp[0]) if spp is not None else 1
        if 322 in tags and 323 in tags:
            bw, bh = int(values(322)[0]), int(values(323)[0])
            counts = values(325)
        else:
            rps = values(278)
            bh = min(int(rps[0]), height) if rps is not None else height
            bw = width
            counts = values(279)
        if counts is None or bh <= 0 or bw <= 0:
            return None
        nby, nbx = -(-height // bh), -(-width // bw)
        per_band = nby * nbx
        if separate:
            if counts.size != per_band * bands:
                return None
            present = (counts.reshape(bands, nby, nbx) > 0).any(axis=0)
        else:
            if counts.size != per_band:
                return None
            present = (counts.reshape(nby, nbx) > 0)
    return DataCoverage(height, width, (bh, bw), np.ascontiguousarray(present))


def _vrt_coverage(path: str, height: int, width: int, block_px: int = 512) -> DataCoverage:
    from geonav.errors import InputError
    from geonav.io.vrt import vrt_tiles
    nby, nbx = -(-height // block_px), -(-width // block_px)
    try:
        tiles = vrt_tiles(path)
    except InputError:
        return DataCoverage(height, width, (block_px, block_px), None)
    present = np.zeros((nby, nbx), dtype=bool)
    for _, w in tiles:
        w = w.intersection(Window(0, 0, height, width))
        if w.height and w.width:
            present[w.row_off // block_px:(w.row_off + w.height - 1) // block_px + 1,
                    w.col_off // block_px:(w.col_off + w.width - 1) // block_px + 1] = True
    return DataCoverage(height, width, (block_px, block_px), present)
