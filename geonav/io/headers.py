"""Raster headers of many files, read fast: what batch planning needs of each of 10^5 tiles.

A header is a file's size, geotransform, CRS (as WKT), band count, data type, nodata value, colour
interpretation and, for a VRT, how many sources its first band has (one: the VRT is a *tile*, like a
GeoTIFF; more: a *mosaic*). What made reading them slow at country scale, and is avoided here:

* GDAL lists the whole folder on every open to find sidecar files (``.aux.xml``, ``.ovr``, ``.msk``):
  with 100 000 tiles in one folder each open read 100 000 names, so planning was quadratic.
  ``GDAL_DISABLE_READDIR_ON_OPEN=TRUE`` makes GDAL probe the few sidecar names it needs one by one
  instead (the same sidecars are found);
* GDAL opens run in a few threads (GDAL releases the GIL while it opens a file);
* headers are cached by file identity (path, size, modification time): a rerun takes an unchanged
  file's header from the manifest instead of opening it (:func:`stat_key`);
* a VRT's header (a tile's or a mosaic's) is read from its XML (:func:`_vrt_header`) rather than through a
  GDAL open (which costs about ten times as much): the VRT format spells out every field a header
  needs. The CRS is the one exception: the first VRT of each ``<SRS>`` text is opened with GDAL and the
  WKT GDAL gives for it is reused for the others with the same text, so the headers are the ones GDAL
  gives. Anything the XML reader does not cover (GCPs, a VRT subclass, an unknown band type or colour
  name, a sidecar ``.aux.xml``/``.ovr``/``.msk`` that could override a field, a ``/vsi`` or driver-prefixed
  source, a nodata value its band type cannot hold) goes through GDAL as before. VRTs are read in the
  calling thread (parsing XML holds Python's lock: threads only contended for it).

Nothing here builds a ``pyproj.CRS`` per file: files that share a WKT share one CRS, parsed once by
the caller.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

__all__ = ["RasterHeader", "HeaderError", "read_headers", "stat_key", "GDAL_FAST_OPEN"]

#: GDAL settings while opening many files (see the module docstring)
GDAL_FAST_OPEN = {"GDAL_DISABLE_READDIR_ON_OPEN": "TRUE"}


@dataclass(frozen=True, slots=True)  # slots: 10^5 of them in a batch plan
class RasterHeader:
    """What one raster file's header says (plain values; see :meth:`to_record`).

    Attributes
    ----------
    path : str
        Absolute path.
    height, width : int
    transform : tuple of 6 float
        ``(a, b, c, d, e, f)`` of the affine geotransform.
    crs_wkt : str or None
    count : int
    dtype : str
        numpy name of band 1's type.
    nodata : float or None
        Band 1's nodata value (NaN allowed).
    band_nodata : int
        How many distinct nodata values the bands have (more than 1 is refused by the planner).
    color_interp : tuple of str
    gcps : int
        Number of GCPs (a GCP-only raster is refused by the planner).
    vrt_sources : int
        A VRT's number of sources in band 1 (0 for any other format).
    source_files : tuple of str
        Files a VRT reads (absolute; for its fingerprint).
    stat : tuple of int
        ``(size, mtime_ns)`` of the file when it was read.
    """

    path: str
    height: int
    width: int
    transform: tuple[float, float, float, float, float, float]
    crs_wkt: str | None
    count: int
    dtype: str
    nodata: float | None
    band_nodata: int
    color_interp: tuple[str, ...]
    gcps: int
    vrt_sources: int
    source_files: tuple[str, ...]
    stat: tuple[int, int]

    @property
    def is_mosaic(self) -> bool:
        """A VRT with more than one source: a mosaic of tiles, not one tile."""
        return self.vrt_sources > 1

    def to_record(self) -> dict:
        """A JSON-able dict (the CRS is left out: the caller stores it once per distinct WKT)."""
        return {"h": self.height, "w": self.width, "t": list(self.transform), "n": self.count, "dt": self.dtype,
                "nd": _nodata_out(self.nodata), "nnd": self.band_nodata, "ci": list(self.color_interp),
                "gcps": self.gcps, "vs": self.vrt_sources, "sf": list(self.source_files), "st": list(self.stat)}

    @classmethod
    def from_record(cls, path: str, rec: dict, crs_wkt: str | None, *, shared: dict | None = None) -> "RasterHeader":
        """The header :meth:`to_record` stored (raises ``KeyError``/``TypeError``/``ValueError`` when damaged).

        ``shared``: a dict kept over many calls, so that equal type names, colour interpretations and
        source lists of 10^5 headers are one object each."""
        t = tuple(float(v) for v in rec["t"])
        if len(t) != 6:
            raise ValueError("transform")
        dt, ci, sf = str(rec["dt"]), tuple(str(c) for c in rec["ci"]), tuple(str(s) for s in rec["sf"])
        if shared is not None:
            dt, ci, sf = shared.setdefault(dt, dt), shared.setdefault(ci, ci), shared.setdefault(sf, sf)
        return cls(path, int(rec["h"]), int(rec["w"]), t, crs_wkt, int(rec["n"]), dt,
                   _nodata_in(rec["nd"]), int(rec["nnd"]), ci, int(rec["gcps"]),
                   int(rec["vs"]), sf, (int(rec["st"][0]), int(rec["st"][1])))


@dataclass(frozen=True)
class HeaderError:
    """A file GDAL cannot open (``message`` is one line naming it)."""

    path: str
    message: str


def _nodata_out(v):
    if v is None:
        return None
    return "nan" if math.isnan(v) else float(v)


def _nodata_in(v):
    if v is None:
        return None
    return float("nan") if v == "nan" else float(v)


def stat_key(path: str) -> tuple[int, int] | None:
    """``(size, mtime_ns)`` of a file, or None when it cannot be stat'ed."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (int(st.st_size), int(st.st_mtime_ns))


def _vrt_root(path: str):
    """The parsed XML of a VRT, or None when it cannot be parsed (GDAL decides later)."""
    try:
        return ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return None


def _vrt_sources(root) -> int:
    """Number of sources of a VRT's first band (0 when it cannot be parsed: GDAL decides later)."""
    band = root.find("VRTRasterBand") if root is not None else None
    if band is None:
        return 0
    return sum(1 for e in band if e.tag.endswith("Source"))


#: GDAL's band type names (a VRT's ``dataType``) -> numpy names, as rasterio reports them
_VRT_DTYPES = {"Byte": "uint8", "Int8": "int8", "UInt16": "uint16", "Int16": "int16", "UInt32": "uint32",
               "Int32": "int32", "UInt64": "uint64", "Int64": "int64", "Float32": "float32", "Float64": "float64"}
_INT_RANGES = {"uint8": (0, 255), "int8": (-128, 127), "uint16": (0, 65535), "int16": (-32768, 32767),
               "uint32": (0, 2 ** 32 - 1), "int32": (-2 ** 31, 2 ** 31 - 1), "uint64": (0, 2 ** 64 - 1),
               "int64": (-2 ** 63, 2 ** 63 - 1)}
#: GDAL's colour interpretation names (case-insensitive in a VRT) -> what :func:`_read_one` records
_VRT_COLORS = {n: n.capitalize() for n in ("undefined", "gray", "palette", "red", "green", "blue", "alpha", "hue",
                                           "saturation", "lightness", "cyan", "magenta", "yellow", "black")}
#: a VRT's ``<SRS>`` (text and attributes) -> the WKT GDAL gives for it, learnt from the first VRT of that SRS
#: that GDAL opened (bounded: a batch has a handful of CRSs)
_SRS_WKT: dict[tuple, str] = {}
_SRS_WKT_MAX = 256


def _srs_key(root) -> tuple | None:
    srs = root.find("SRS")
    if srs is None or not (srs.text or "").strip():
        return None
    return (srs.text, tuple(sorted(srs.attrib.items())))


class _Seen:
    """What reading many VRTs of few folders repeats, done once per call of :func:`read_headers`: each
    folder's file names (for the sidecar test) and each source name resolved to an absolute path."""

    def __init__(self, list_folders: bool = True) -> None:
        self.list_folders = list_folders
        self.folders: dict[str, frozenset[str] | None] = {}
        self.names: dict[tuple[str, str, bool], str | None] = {}

    def has_sidecar(self, path: str) -> bool:
        folder, base = os.path.split(path)
        names = self.folders.get(folder, ()) if self.list_folders else None
        if names == ():
            try:
                names = frozenset(os.listdir(folder))
            except OSError:
                names = None
            self.folders[folder] = names
        if names is None:
            return any(os.path.exists(path + ext) for ext in _SIDECARS)
        return any(base + ext in names for ext in _SIDECARS)

    def source(self, folder: str, name: str, relative: bool) -> str | None:
        key = (folder, name, relative)
        full = self.names.get(key, "")
        if full == "":
            full = None if name.startswith("/vsi") or ":" in name else \
                os.path.abspath(os.path.join(folder, name) if relative else name)
            self.names[key] = full
        return full


#: files beside a raster that GDAL reads (and that may override what its own header says)
_SIDECARS = (".aux.xml", ".ovr", ".msk")


def _vrt_header(path: str, st: tuple[int, int], root, seen: _Seen | None = None) -> RasterHeader | None:
    """A VRT's header from its XML, as GDAL reads it; None where GDAL must decide (see the module docstring)."""
    if root is None or root.tag != "VRTDataset" or root.get("subClass") or root.find("GCPList") is not None:
        return None
    key = _srs_key(root)
    wkt = _SRS_WKT.get(key) if key is not None else None
    gt = root.findtext("GeoTransform")
    bands = root.findall("VRTRasterBand")
    if wkt is None or gt is None or not bands:
        return None
    seen = seen or _Seen(list_folders=False)
    if seen.has_sidecar(path):
        return None
    try:
        height, width = int(root.get("rasterYSize")), int(root.get("rasterXSize"))
        parts = gt.split(",")
        if len(parts) != 6:
            return None
        c, a, b, f, d, e = (float(v) for v in parts)
        dtypes = [_VRT_DTYPES[bd.get("dataType")] for bd in bands]
        nodatas = []
        for bd in bands:
            nd = bd.findtext("NoDataValue")
            v = None if nd is None else float(nd)
            lo_hi = _INT_RANGES.get(dtypes[0])
            if v is not None and lo_hi is not None and not (math.isfinite(v) and v == int(v)
                                                            and lo_hi[0] <= v <= lo_hi[1]):
                return None  # a value the band type cannot hold: what GDAL and rasterio make of it, they decide
            nodatas.append(v)
        ci = tuple(_VRT_COLORS[(bd.findtext("ColorInterp") or "Undefined").strip().lower()] for bd in bands)
    except (KeyError, TypeError, ValueError):
        return None
    if (a, b, c, d, e, f) == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0):  # GDAL's default: a raster without a geotransform
        return None
    base = os.path.dirname(path)
    files: list[str] = []
    for bd in bands:
        for src in bd:
            if not src.tag.endswith("Source"):
                continue
            el = src.find("SourceFilename")
            name = el.text if el is not None else None
            if not name:
                continue
            full = seen.source(base, name, el.get("relativeToVRT") == "1")
            if full is None:
                return None
            if full not in files:
                files.append(full)
    distinct = {("nan" if v is not None and math.isnan(v) else v) for v in nodatas}
    return RasterHeader(path, height, width, (a, b, c, d, e, f), wkt, len(bands), dtypes[0], nodatas[0],
                        len(distinct), ci, 0, _vrt_sources(root), tuple(files), st)


def _read_one(path: str, seen: _Seen | None = None) -> RasterHeader | HeaderError:
    import warnings

    st = stat_key(path)
    if st is None:
        return HeaderError(path, f"{path}: no such file; check the path")
    root = _vrt_root(path) if path.lower().endswith(".vrt") else None
    if root is not None:
        head = _vrt_header(path, st, root, seen)
        if head is not None:
            return head

    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                crs = ds.crs.to_wkt() if ds.crs is not None else None
                nodatas = {("nan" if v is not None and math.isnan(v) else v) for v in ds.nodatavals}
                nd = ds.nodatavals[0] if ds.count else None
                ci = tuple(c.name.capitalize() if c is not None else "" for c in (ds.colorinterp or ()))
                is_vrt = ds.driver == "VRT"
                files = tuple(os.path.abspath(f) for f in ds.files[1:]) if is_vrt else ()
                if is_vrt and root is None:  # a VRT named otherwise
                    root = _vrt_root(path)
                gcps = len(ds.gcps[0]) if not crs or ds.transform.is_identity else 0
                t = ds.transform
                head = RasterHeader(path, ds.height, ds.width, (t.a, t.b, t.c, t.d, t.e, t.f), crs, ds.count,
                                    ds.dtypes[0] if ds.count else "uint8", None if nd is None else float(nd),
                                    len(nodatas), ci, gcps, _vrt_sources(root) if is_vrt else 0, files, st)
            if is_vrt and crs is not None and root is not None and len(_SRS_WKT) < _SRS_WKT_MAX:
                key = _srs_key(root)
                if key is not None:
                    _SRS_WKT.setdefault(key, crs)
    except RasterioIOError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return HeaderError(path, f"{path}: GDAL cannot open it as a raster ({first}); the file may be damaged "
                                 f"(gdalinfo {path})")
    except Exception as exc:  # noqa: BLE001 - GDAL errors of a damaged file: that file fails, the others go on
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return HeaderError(path, f"{path}: GDAL cannot read it ({first}); the file may be damaged")
    return head


def read_headers(paths: Sequence[str], *, cached: Callable[[str], RasterHeader | None] | None = None,
                 threads: int | None = None, progress: Callable[[int, int], None] | None = None
                 ) -> list[RasterHeader | HeaderError]:
    """The header of every file, in order (a :class:`HeaderError` for a file GDAL cannot open).

    Parameters
    ----------
    paths : sequence of str
        Absolute file paths.
    cached : callable(path) -> RasterHeader or None, optional
        A header known from an earlier run (the caller checks it is still valid, e.g. by
        :func:`stat_key`); such files are not opened.
    threads : int, optional
        Threads opening the files that are not VRTs (default: up to 4, at most the cores); VRTs are read
        in the calling thread (their XML is parsed holding Python's lock).
    progress : callable(done, total), optional
    """
    import rasterio

    out: list[RasterHeader | HeaderError | None] = [None] * len(paths)
    todo = []
    for i, p in enumerate(paths):
        h = cached(p) if cached is not None else None
        if h is not None:
            out[i] = h
        else:
            todo.append(i)
    done = len(paths) - len(todo)
    if todo:  # VRTs first, in this thread: parsing their XML holds the GIL (threads would only contend for it)
        seen = _Seen()
        rest = []
        with rasterio.Env(**GDAL_FAST_OPEN):
            for i in todo:
                if paths[i].lower().endswith(".vrt"):
                    out[i] = _read_one(paths[i], seen)
                    done += 1
                    if progress is not None and done % 256 == 0:
                        progress(done, len(paths))
                else:
                    rest.append(i)
        if progress is not None and len(rest) < len(todo):
            progress(done, len(paths))
        todo = rest
    if todo:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = threads or max(1, min(4, cores))
        chunk = 256
        batches = [todo[k:k + chunk] for k in range(0, len(todo), chunk)]

        def run(batch: list[int]) -> list[tuple[int, RasterHeader | HeaderError]]:
            with rasterio.Env(**GDAL_FAST_OPEN):
                return [(i, _read_one(paths[i])) for i in batch]

        if n == 1 or len(batches) == 1:
            results: Iterable = map(run, batches)
        else:
            pool = ThreadPoolExecutor(n, "lrnav-headers")
            results = pool.map(run, batches)
        try:
            for res in results:
                for i, h in res:
                    out[i] = h
                done += len(res)
                if progress is not None:
                    progress(done, len(paths))
        finally:
            if not (n == 1 or len(batches) == 1):
                pool.shutdown(wait=True)
    return out  # type: ignore[return-value]
