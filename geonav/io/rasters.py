"""Reading georeferenced rasters: one grid, one validity mask, windowed reads.

Low-level functions take an *open* :class:`rasterio.DatasetReader`; :func:`open_raster` opens one and
checks its georeference once at the boundary.
"""
from __future__ import annotations

import contextlib
import logging
import os
import warnings
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import rasterio
from pyproj import CRS
from rasterio.enums import MaskFlags
from rasterio.errors import NodataShadowWarning, NotGeoreferencedWarning, RasterioIOError

from geonav.errors import InputError, MissingCRS, RasterReadError, UnsupportedGeoreference
from geonav.grid import RasterGrid, Window

log = logging.getLogger(__name__)
_SHADOW_WARNED: set[str] = set()  # files whose nodata-over-alpha warning was given
_NAN_WARNED: set[str] = set()  # files whose "NaN is nodata" note was given

__all__ = ["RasterSource", "open_raster", "read_window", "parse_bands", "grid_of", "alpha_bands", "read_pixels",
           "sample_pixels", "sample_band_stats", "sample_value_range"]


def parse_bands(text: str | Sequence[int] | None, count: int | None = None, *, path: str = "") -> tuple[int, ...] | None:
    """Parse ``"1,2,3[,4]"`` into a tuple of 1-based band indexes (validated against ``count`` if given)."""
    if text is None or text == "":
        return None
    if isinstance(text, str):
        try:
            bands = tuple(int(b) for b in text.replace(" ", "").split(","))
        except ValueError:
            raise InputError(f"`bands` {text!r} is not a comma-separated list of band numbers; use e.g. `bands` 1,2,3") from None
    else:
        bands = tuple(int(b) for b in text)
    if not bands:
        raise InputError("`bands` is empty; use e.g. `bands` 1,2,3")
    if count is not None:
        bad = [b for b in bands if b < 1 or b > count]
        if bad:
            raise InputError(f"{path or 'raster'} has {count} band(s); band(s) {bad} do not exist; pick `bands` from 1..{count}")
    return bands


@dataclass(frozen=True)
class RasterSource:
    """An open raster with its checked grid and the bands to read.

    ``dataset`` is the open rasterio dataset; close it with :meth:`close` or use :func:`open_raster`
    as a context manager.
    """

    path: str
    dataset: "rasterio.io.DatasetReader"
    grid: RasterGrid
    bands: tuple[int, ...]
    native_grid: RasterGrid | None = None

    @property
    def count(self) -> int:
        return len(self.bands)

    @property
    def band_names(self) -> tuple[str, ...]:
        d = self.dataset.descriptions
        ci = self.dataset.colorinterp
        out = []
        for b in self.bands:
            name = d[b - 1] or (ci[b - 1].name if ci and ci[b - 1] is not None else f"band{b}")
            out.append(str(name))
        return tuple(out)

    def read(self, window: Window | None = None, *, boundless: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Read ``(C, H, W)`` pixels and the ``(H, W)`` validity mask of a window (see :func:`read_window`)."""
        return read_window(self.dataset, window or self.grid.full_window(), bands=self.bands, boundless=boundless)

    def close(self) -> None:
        self.dataset.close()


def grid_of(dataset, *, path: str = "", crs_override: str | CRS | None = None) -> RasterGrid:
    """Build and check the :class:`RasterGrid` of an open dataset.

    Raises
    ------
    MissingCRS
        The raster has no CRS and none was supplied.
    UnsupportedGeoreference
        GCP-only, rotated or otherwise not north-up.
    """
    name = path or dataset.name
    gcps, _ = dataset.gcps
    if crs_override is not None:
        try:
            crs = CRS.from_user_input(crs_override)
        except Exception:
            raise InputError(f"`crs` {crs_override!r} is not a CRS pyproj understands; use e.g. `crs` EPSG:32633") from None
    elif dataset.crs is not None:
        crs = CRS.from_user_input(dataset.crs.to_wkt())
    elif gcps:
        crs = None
    else:
        raise MissingCRS(f"{name} has no CRS; pass `crs` EPSG:xxxx (e.g. for a JPEG with a world file) or fix the file with gdal_edit.py -a_srs")
    t = dataset.transform
    if gcps and (t.is_identity or crs is None):
        raise UnsupportedGeoreference(
            f"{name} is georeferenced only by {len(gcps)} GCPs; warp it to a grid first: gdalwarp -r bilinear {os.path.basename(name)} warped.tif")
    if t.is_identity and dataset.crs is None and crs_override is None:
        raise MissingCRS(f"{name} has no georeference; pass `crs` and give it a world file, or fix the file")
    if t.is_identity and dataset.crs is None:
        raise UnsupportedGeoreference(
            f"{name} has no geotransform (no world file found), so `crs` alone cannot place it; add a world file "
            f"beside it (e.g. .wld/.jgw/.pgw) or georeference it: gdal_translate -a_ullr ULX ULY LRX LRY -a_srs "
            f"{crs_override} {os.path.basename(name)} georef.tif")
    if t.b != 0 or t.d != 0:
        raise UnsupportedGeoreference(
            f"{name} is rotated or sheared; warp it north-up first: gdalwarp -r bilinear {os.path.basename(name)} north_up.tif")
    return RasterGrid(dataset.height, dataset.width, t, crs)


@contextlib.contextmanager
def open_raster(path: str | os.PathLike, *, bands: str | Sequence[int] | None = None,
                crs: str | CRS | None = None, gsd_m: float | None = None) -> Iterator[RasterSource]:
    """Open any GDAL raster (GeoTIFF, COG, VRT, ...) and check its georeference.

    With ``gsd_m`` the image is seen resampled to that ground sample distance (ground metres per
    pixel), on a grid aligned with the image (:func:`geonav.core.gsd.grid_at_gsd`), through a GDAL
    warped VRT: ``average`` resampling when the pixels grow, ``bilinear`` when they shrink; nodata,
    masks and alpha carry over as GDAL's warper handles them. An image already within 2 % of
    ``gsd_m`` is read as it is. ``RasterSource.native_grid`` keeps the file's own grid.

    Parameters
    ----------
    path : path-like
        The raster file.
    bands : "1,2,3" or sequence of int, optional
        1-based bands to read; default all bands except an alpha band.
    crs : CRS-like, optional
        CRS to assume when the file has none (e.g. a JPEG with a world file).
    gsd_m : float, optional
        Resample to this GSD in ground metres (see above).

    Yields
    ------
    RasterSource
        ``.grid`` (:class:`~geonav.grid.RasterGrid`), ``.bands``, ``.read(window)`` -> ``(pixels (C, h, w),
        valid (h, w))``, ``.dataset`` (the open rasterio dataset).

    Raises
    ------
    RasterReadError, MissingCRS, UnsupportedGeoreference, InputError

    Examples
    --------
    >>> from geonav import Window, open_raster
    >>> from geonav.io.samples import sample_path
    >>> with open_raster(sample_path("massachusetts-buildings", "22978945_15.tif")) as src:
    ...     pixels, valid = src.read(Window(0, 0, 64, 96))
    ...     src.grid.shape, src.grid.crs.to_epsg(), src.bands
    ((901, 1182), 26986, (1, 2, 3))
    >>> pixels.shape, pixels.dtype, valid.shape
    ((3, 64, 96), dtype('uint8'), (64, 96))
    """
    path = os.fspath(path)
    if not os.path.exists(path) and "://" not in path and not path.startswith("/vsi"):
        raise RasterReadError(f"{path}: no such file; check the path")
    try:
        with warnings.catch_warnings():
            # we check the georeference ourselves and raise a clear error; GDAL's warning would be noise
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            ds = rasterio.open(path)
    except RasterioIOError as exc:
        raise RasterReadError(f"{path}: GDAL cannot open it as a raster ({_first_line(exc)}); check that it is an image GDAL reads (gdalinfo {path})") from None
    try:
        grid = grid_of(ds, path=path, crs_override=crs)
        chosen = parse_bands(bands, ds.count, path=path)
        if chosen is None:
            ci = ds.colorinterp
            chosen = tuple(i + 1 for i in range(ds.count)
                           if not (ci and ci[i] == rasterio.enums.ColorInterp.alpha))
        ci = ds.colorinterp or ()
        if (rasterio.enums.ColorInterp.alpha in ci and any(v is not None for v in ds.nodatavals)
                and path not in _SHADOW_WARNED):
            _SHADOW_WARNED.add(path)
            log.warning("%s has a nodata value and an alpha band; as in GDAL, the nodata value decides "
                        "which pixels are valid and the alpha band is ignored (gdal_edit.py -unsetnodata "
                        "%s to use the alpha band)", path, path)
        vrt = None
        native = grid
        if gsd_m is not None:
            vrt, grid = _warped_to_gsd(ds, grid, float(gsd_m), crs_override=crs)
        src = RasterSource(path=path, dataset=vrt if vrt is not None else ds, grid=grid, bands=chosen,
                           native_grid=native)
    except BaseException:
        ds.close()
        raise
    try:
        yield src
    finally:
        if vrt is not None:
            vrt.close()
        ds.close()


def _warped_to_gsd(ds, grid: RasterGrid, gsd_m: float, *, crs_override=None):
    """``(WarpedVRT or None, grid)`` of ``ds`` seen at ``gsd_m`` (None when already within tolerance)."""
    from rasterio.enums import Resampling
    from rasterio.vrt import WarpedVRT

    from geonav.core.gsd import ground_gsd_m, grid_at_gsd, same_gsd

    native = ground_gsd_m(grid)
    if same_gsd(native, gsd_m):
        return None, grid
    target = grid_at_gsd(grid, gsd_m)
    method = Resampling.average if gsd_m > native else Resampling.bilinear
    kw = {}
    if crs_override is not None or ds.crs is None:
        kw["src_crs"] = rasterio.crs.CRS.from_wkt(grid.crs.to_wkt())
    has_mask = any(MaskFlags.all_valid not in f for f in ds.mask_flag_enums)
    vrt = WarpedVRT(ds, crs=rasterio.crs.CRS.from_wkt(grid.crs.to_wkt()), transform=target.transform,
                    width=target.width, height=target.height, resampling=method,
                    add_alpha=not has_mask and ds.nodata is None, **kw)
    log.info("%s: %.3g m GSD resampled to %.3g m (%s), %dx%d -> %dx%d px", ds.name, native, gsd_m, method.name,
             grid.height, grid.width, target.height, target.width)
    return vrt, target


def read_window(dataset, window: Window, *, bands: Sequence[int], boundless: bool = True,
                out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read pixels and the validity mask of a window of an open dataset.

    The validity mask combines band nodata values, internal/external masks and an alpha band (GDAL's
    mask flags, via ``read_masks``): a pixel is invalid where an internal/external mask or alpha says so,
    or where *every* requested band holds its nodata value (as rasterio's ``dataset_mask``).
    Parts of the window outside the raster are invalid (filled with 0) when ``boundless``. In a
    floating-point image a NaN or infinite value in any band makes the pixel invalid, whether or not
    the file declares a nodata value (GDAL would otherwise call an untagged NaN image all valid).

    ``out``, optional: an array of shape (C, H, W) and the dataset's dtype (it may be a strided view, e.g.
    of a :func:`geonav.core.astar.cost_buffer`) to read into instead of a new one.

    Returns
    -------
    pixels : ndarray, shape (C, H, W), the dataset's dtype (``out`` when given)
    valid : ndarray of bool, shape (H, W)
    """
    bands = list(bands)
    H, W = dataset.height, dataset.width
    inner = window.intersection(Window(0, 0, H, W))
    shape, dtype = (len(bands), window.height, window.width), np.dtype(dataset.dtypes[bands[0] - 1])
    if out is None:
        out = np.zeros(shape, dtype=dtype)
    elif out.shape != shape or out.dtype != dtype:
        raise ValueError(f"read_window: out has shape {out.shape} and dtype {out.dtype}; expected {shape} {dtype}")
    elif inner != window:
        out[...] = 0
    valid = np.zeros((window.height, window.width), dtype=bool)
    if inner.height == 0 or inner.width == 0:
        return out, valid
    if not boundless and inner != window:
        raise InputError(f"window {window} extends outside the raster ({W}x{H} px)")
    r0 = inner.row_off - window.row_off
    c0 = inner.col_off - window.col_off
    sl = (slice(r0, r0 + inner.height), slice(c0, c0 + inner.width))
    flags = dataset.mask_flag_enums
    all_valid = all(flags[b - 1] == [MaskFlags.all_valid] for b in bands)
    floating = out.dtype.kind == "f"
    try:
        if inner == window:
            dataset.read(bands, window=inner.to_rasterio(), out=out)  # straight into the output
        else:
            out[:, sl[0], sl[1]] = dataset.read(bands, window=inner.to_rasterio())
        if all_valid:  # no nodata, mask or alpha: skip reading masks that are all 255
            valid[sl] = True
        elif _mask_is_nodata_value(dataset, bands, flags):
            # masks from a nodata value alone are the pixels != nodata: computed here from the pixels
            # already read instead of having GDAL decode the window a second time (same result)
            valid[sl] = _valid_from_nodata(out[:, sl[0], sl[1]], dataset, bands)
        else:
            with warnings.catch_warnings():  # nodata shadowing alpha is reported once by open_raster
                warnings.simplefilter("ignore", NodataShadowWarning)
                masks = dataset.read_masks(bands, window=inner.to_rasterio())
            valid[sl] = _combine_masks(dataset, bands, masks)
    except RasterioIOError as exc:
        raise RasterReadError(f"{dataset.name}: read failed at {inner} ({_first_line(exc)}); the file may be truncated") from None
    if floating:  # NaN/inf is never data, nodata tag or not: a NaN in any band makes the pixel invalid
        finite = np.isfinite(out).all(axis=0)
        if not finite[sl].all() and dataset.name not in _NAN_WARNED and all(
                dataset.nodatavals[b - 1] is None for b in bands):
            _NAN_WARNED.add(dataset.name)  # said once per file
            log.warning("%s holds NaN/inf pixels and has no nodata value; they are treated as nodata", dataset.name)
        valid &= finite
    return out, valid


def _mask_is_nodata_value(dataset, bands: Sequence[int], flags) -> bool:
    """True when every band's mask comes from its nodata value alone, and that value compares exactly
    (an integer band, or NaN): then ``valid`` is computable from the pixels without GDAL's mask band."""
    for b in bands:
        if flags[b - 1] != [MaskFlags.nodata]:
            return False
        nd = dataset.nodatavals[b - 1]
        kind = np.dtype(dataset.dtypes[b - 1]).kind
        if nd is None or not (kind in "iu" or (kind == "f" and np.isnan(nd))):
            return False
    return True


def _valid_from_nodata(pixels: np.ndarray, dataset, bands: Sequence[int]) -> np.ndarray:
    """Valid where *any* band differs from its nodata value (as ``dataset_mask`` and :func:`_combine_masks`)."""
    valid = np.zeros(pixels.shape[1:], dtype=bool)
    for i, b in enumerate(bands):
        nd = dataset.nodatavals[b - 1]
        if isinstance(nd, float) and np.isnan(nd):
            valid |= ~np.isnan(pixels[i])
        else:
            info = np.iinfo(pixels.dtype)
            if not (info.min <= nd <= info.max and float(nd).is_integer()):
                valid[...] = True  # a nodata value the band cannot hold never matches
                continue
            valid |= pixels[i] != pixels.dtype.type(nd)
    return valid


def _combine_masks(dataset, bands: Sequence[int], masks: np.ndarray) -> np.ndarray:
    """One (h, w) validity from per-band GDAL masks.

    Bands masked by a *nodata value* are combined like rasterio's ``dataset_mask``: a pixel is nodata
    only where every such band holds the nodata value (an RGB pixel with red = 255 and nodata 255 is a
    saturated pixel, not a hole). Internal/external masks and alpha are per-dataset and must all be valid.
    """
    flags = dataset.mask_flag_enums
    by_value = np.array([MaskFlags.nodata in flags[b - 1] for b in bands], dtype=bool)
    ok = masks > 0
    valid = np.ones(masks.shape[1:], dtype=bool)
    if (~by_value).any():
        valid &= ok[~by_value].all(axis=0)
    if by_value.any():
        valid &= ok[by_value].any(axis=0)
    return valid


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def sample_pixels(source: RasterSource, *, max_side_px: int = 1024,
                  decode_budget_px: int = 4 * 1024 * 1024) -> tuple[np.ndarray, np.ndarray]:
    """``(pixels (C, h, w), valid (h, w))``: a spatially even sample of the raster's pixels, for statistics.

    A raster with overviews, or one small enough that decoding all of it costs at most
    ``decode_budget_px`` pixels, is read whole, decimated to at most ``max_side_px`` on its longer side
    (nearest neighbour; GDAL uses the overviews). A larger one without overviews would have every block
    decoded by such a read (2.4 s of a 9.6 s classification of a 10 000 px square deflate image,
    measured), so whole storage blocks spread evenly over the raster are read instead, up to
    ``decode_budget_px`` pixels in all, each thinned to keep about ``max_side_px`` squared pixels; the
    blocks are then laid side by side (the result is a sample, not a map). NaN is invalid.
    """
    ds = source.dataset
    bands = list(source.bands)
    bh, bw = ds.block_shapes[0] if ds.block_shapes else (ds.height, ds.width)
    n_br, n_bc = -(-ds.height // bh), -(-ds.width // bw)
    n_blocks = max(1, decode_budget_px // (bh * bw))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NodataShadowWarning)
            if ds.overviews(bands[0]) or n_br * n_bc <= n_blocks:
                step = max(1, int(np.ceil(max(ds.height, ds.width) / max_side_px)))
                shape = (len(bands), max(1, ds.height // step), max(1, ds.width // step))
                data = ds.read(bands, out_shape=shape, resampling=rasterio.enums.Resampling.nearest)
                masks = ds.read_masks(bands, out_shape=shape, resampling=rasterio.enums.Resampling.nearest)
            else:
                from geonav.io.sparse import data_coverage
                cov = data_coverage(ds)
                present = None if cov.full or cov.block != (bh, bw) else cov.present
                data, masks = _sample_blocks(ds, bands, (bh, bw), (n_br, n_bc), n_blocks, max_side_px ** 2,
                                             present=present)
    except RasterioIOError as exc:
        raise RasterReadError(f"{source.path}: read failed ({_first_line(exc)}); the file may be truncated") from None
    valid = _combine_masks(ds, source.bands, masks)
    if data.dtype.kind == "f":
        valid &= np.isfinite(data).all(axis=0)
    return data, valid


def _sample_blocks(ds, bands: list[int], block: tuple[int, int], n: tuple[int, int], n_blocks: int,
                   keep_px: int, *, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """About ``n_blocks`` whole storage blocks on an even lattice, thinned to ``keep_px`` pixels, side by side.

    ``present`` (a sparse file's blocks that hold data, :func:`geonav.io.sparse.data_coverage`): the
    blocks are drawn evenly from those instead (the others are nodata)."""
    (bh, bw), (n_br, n_bc) = block, n
    if present is not None:
        have = np.argwhere(present)
        if have.size == 0:
            have = np.zeros((1, 2), dtype=int)
        pick = have[np.unique(np.linspace(0, len(have) - 1, min(n_blocks, len(have))).round().astype(int))]
        pairs = [(int(r), int(c)) for r, c in pick]
    else:
        g_r = int(np.clip(round(np.sqrt(n_blocks * n_br / n_bc)), 1, n_br))
        g_c = int(np.clip(n_blocks // g_r, 1, n_bc))
        rows = np.unique(np.linspace(0, n_br - 1, g_r).round().astype(int))
        cols = np.unique(np.linspace(0, n_bc - 1, g_c).round().astype(int))
        pairs = [(int(r), int(c)) for r in rows for c in cols]
    step = max(1, int(np.ceil(np.sqrt(len(pairs) * bh * bw / keep_px))))
    data, masks = [], []
    for r, c in pairs:
        win = rasterio.windows.Window(c * bw, r * bh, min(bw, ds.width - c * bw), min(bh, ds.height - r * bh))
        data.append(ds.read(bands, window=win)[:, ::step, ::step].reshape(len(bands), 1, -1))
        masks.append(ds.read_masks(bands, window=win)[:, ::step, ::step].reshape(len(bands), 1, -1))
    return np.concatenate(data, axis=2), np.concatenate(masks, axis=2)


def sample_band_stats(source: RasterSource, *, max_side_px: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and std (floored at 1e-6) of a raster's valid pixels, from :func:`sample_pixels`
    (:func:`geonav.core.radiometry.band_stats`; every pixel of an image up to ``max_side_px`` on its
    longer side, a nearest-neighbour decimation of a larger one, spread blocks of a large one without overviews)."""
    from geonav.core.radiometry import band_stats

    data, valid = sample_pixels(source, max_side_px=max_side_px)
    return band_stats(data, valid)


def sample_value_range(source: RasterSource, *, max_side_px: int = 1024) -> np.ndarray:
    """Per-band ``[lo, hi]`` percentiles of a raster's valid pixels (see :mod:`geonav.core.radiometry`).

    Reads the whole raster decimated to at most ``max_side_px`` on its longer side (GDAL uses the
    overviews where there are any), so it costs little on a large image.

    Returns
    -------
    ndarray of float64, shape (C, 2), for ``source.bands``
    """
    from geonav.core.radiometry import value_range

    data, valid = sample_pixels(source, max_side_px=max_side_px)
    return value_range(data, valid)


def alpha_bands(dataset) -> tuple[int, ...]:
    """1-based indexes of the alpha bands of an open dataset (colour interpretation ``alpha``)."""
    ci = dataset.colorinterp or ()
    return tuple(i + 1 for i, c in enumerate(ci) if c == rasterio.enums.ColorInterp.alpha)


def read_pixels(dataset, window: Window, *, bands: Sequence[int]) -> np.ndarray:
    """The stored values ``(C, h, w)`` of ``bands`` in a window inside an open dataset (no mask read)."""
    try:
        return dataset.read(list(bands), window=window.to_rasterio())
    except RasterioIOError as exc:
        raise RasterReadError(f"{dataset.name}: read failed at {window} ({_first_line(exc)}); the file may be truncated") from None
