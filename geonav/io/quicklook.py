"""PNG quicklooks: an image with coloured masks, lines and points drawn over it (pillow).

Generic, shared by every command that wants a picture of its output:

- :func:`stretch_to_uint8` — any raster (C, H, W) or (H, W) to uint8 by a percentile stretch.
- :func:`colorize` — a float raster (H, W) to RGB (3, H, W) uint8 with a colour map (NaN/invalid grey).
- :func:`read_preview` — a decimated RGB preview of an open :class:`~geonav.io.rasters.RasterSource`.
- :func:`save_quicklook` — write ``rgb`` (3, H, W) uint8 with ``overlays=[(mask (H, W) bool, (r, g, b),
  alpha)]``, optional ``lines=[(rows, cols, (r, g, b), width_px)]``, ``points=[(row, col)]``,
  a ``legend=[(name, (r, g, b))]`` and a ``title``; written atomically.
"""
from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

from geonav.errors import InputError

__all__ = ["stretch_to_uint8", "colorize", "read_preview", "save_quicklook", "class_colors", "preview_step"]

RGB = tuple[int, int, int]

#: colours for well-known class names; others cycle through :data:`PALETTE`
NAMED_COLORS: dict[str, RGB] = {
    "forest": (34, 139, 34), "tree": (34, 139, 34), "trees": (34, 139, 34), "vegetation": (60, 179, 60),
    "grass": (124, 200, 80), "water": (30, 110, 255), "road": (255, 165, 0), "roads": (255, 165, 0),
    "building": (230, 30, 30), "buildings": (230, 30, 30), "railway": (150, 75, 200),
}
PALETTE: tuple[RGB, ...] = ((230, 30, 30), (30, 110, 255), (34, 139, 34), (255, 165, 0), (150, 75, 200),
                            (0, 200, 200), (240, 220, 0), (140, 90, 40), (255, 105, 180), (128, 128, 128))

# viridis sampled at 9 points (enough for a quicklook; no matplotlib needed)
_VIRIDIS = np.array([[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
                     [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=np.float64)
_MAGMA = np.array([[0, 0, 4], [28, 16, 68], [79, 18, 123], [129, 37, 129], [181, 54, 122],
                   [229, 80, 100], [251, 135, 97], [254, 194, 135], [252, 253, 191]], dtype=np.float64)
_GRAY = np.array([[0, 0, 0], [255, 255, 255]], dtype=np.float64)
_CMAPS = {"viridis": _VIRIDIS, "magma": _MAGMA, "gray": _GRAY}


def class_colors(names: Sequence[str]) -> list[RGB]:
    """A distinct colour per class name (well-known names get their usual colour)."""
    out: list[RGB] = []
    used: set[RGB] = set()
    for n in names:
        c = NAMED_COLORS.get(str(n).lower())
        if c is None or c in used:
            c = next((x for x in PALETTE if x not in used), PALETTE[len(out) % len(PALETTE)])
        used.add(c)
        out.append(c)
    return out


def stretch_to_uint8(data: np.ndarray, valid: np.ndarray | None = None, *,
                     percentiles: tuple[float, float] = (2.0, 98.0), per_band: bool = True) -> np.ndarray:
    """Linear percentile stretch of a raster to uint8.

    Parameters
    ----------
    data : ndarray, shape (C, H, W) or (H, W), any numeric dtype
    valid : ndarray of bool, shape (H, W), optional
        Pixels used for the percentiles (NaN are always ignored); invalid pixels become 0.
    percentiles : (low, high)
        Mapped to 0 and 255.
    per_band : bool
        Stretch each band on its own (True) or all bands together.

    Returns
    -------
    ndarray of uint8, same shape as ``data``
    """
    arr = np.asarray(data, dtype=np.float64)
    two_d = arr.ndim == 2
    if two_d:
        arr = arr[None]
    if arr.ndim != 3:
        raise InputError(f"stretch_to_uint8 needs (C, H, W) or (H, W), got shape {np.shape(data)}")
    ok = np.isfinite(arr)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)[None]
    out = np.zeros(arr.shape, dtype=np.uint8)
    groups = [[i] for i in range(arr.shape[0])] if per_band else [list(range(arr.shape[0]))]
    for g in groups:
        vals = arr[g][ok[g]]
        if vals.size == 0:
            continue
        lo, hi = np.percentile(vals, percentiles)
        if hi <= lo:
            hi = lo + 1.0
        scaled = np.clip((arr[g] - lo) / (hi - lo) * 255.0, 0, 255)
        out[g] = np.where(ok[g], np.nan_to_num(scaled), 0).astype(np.uint8)
    return out[0] if two_d else out


def colorize(values: np.ndarray, *, vmin: float | None = None, vmax: float | None = None,
             cmap: str = "viridis", valid: np.ndarray | None = None,
             invalid_color: RGB = (128, 128, 128)) -> np.ndarray:
    """Map a float raster to RGB with a colour map.

    Parameters
    ----------
    values : ndarray, shape (H, W)
    vmin, vmax : float, optional
        Value range mapped to the ends of the colour map (default: 2nd and 98th percentile).
    cmap : {"viridis", "magma", "gray"}
    valid : ndarray of bool, shape (H, W), optional
        Pixels drawn in ``invalid_color`` where False (NaN and inf always are).

    Returns
    -------
    ndarray of uint8, shape (3, H, W)
    """
    if cmap not in _CMAPS:
        raise InputError(f"unknown colour map {cmap!r}; use one of {', '.join(_CMAPS)}")
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise InputError(f"colorize needs an (H, W) raster, got shape {v.shape}")
    ok = np.isfinite(v) if valid is None else np.isfinite(v) & np.asarray(valid, dtype=bool)
    if vmin is None or vmax is None:
        lo, hi = np.percentile(v[ok], (2, 98)) if ok.any() else (0.0, 1.0)
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    span = (vmax - vmin) or 1.0
    t = np.clip((np.where(ok, v, vmin) - vmin) / span, 0.0, 1.0)
    lut = _CMAPS[cmap]
    pos = t * (len(lut) - 1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), len(lut) - 2)
    f = (pos - i0)[..., None]
    rgb = lut[i0] * (1 - f) + lut[i0 + 1] * f
    rgb[~ok] = invalid_color
    return np.moveaxis(np.rint(rgb).astype(np.uint8), -1, 0)


def preview_step(height: int, width: int, max_side_px: int) -> int:
    """Integer decimation step so that the longer side is at most ``max_side_px``."""
    return max(1, math.ceil(max(height, width) / max(1, max_side_px)))


def read_preview(source, *, max_side_px: int = 1500, bands: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Decimated preview of an open raster: ``(rgb (3, h, w) uint8, valid (h, w) bool, step)``.

    Pixel ``(i, j)`` of the preview is pixel ``(i*step, j*step)`` of the raster (nearest), so a full-size
    mask ``m`` lines up as ``m[::step, ::step]``. Uses the first three of ``bands`` (default: the
    source's bands; a single band is shown grey), stretched with :func:`stretch_to_uint8` unless uint8.
    """
    ds = source.dataset
    bands = list(bands or source.bands)[:3]
    step = preview_step(ds.height, ds.width, max_side_px)
    rows = np.arange(0, ds.height, step)
    cols = np.arange(0, ds.width, step)
    if step == 1:
        data = ds.read(bands)
        masks = ds.read_masks(bands)
    else:
        # read row strips, keep every step-th pixel: exact nearest sampling, bounded memory; in a sparse
        # file only the stretch of each row whose blocks hold data (the rest is nodata)
        from rasterio.windows import Window as RioWindow

        from geonav.io.sparse import data_coverage
        cov = data_coverage(ds)
        data = np.zeros((len(bands), len(rows), len(cols)), dtype=ds.dtypes[bands[0] - 1])
        masks = np.zeros((len(bands), len(rows), len(cols)), dtype=np.uint8)
        for i, r in enumerate(rows):
            j0, j1 = 0, len(cols)
            if not cov.full:
                have = np.flatnonzero(cov.present[int(r) // cov.block[0]])
                if have.size == 0:
                    continue
                c0, c1 = int(have[0]) * cov.block[1], min(ds.width, (int(have[-1]) + 1) * cov.block[1])
                j0, j1 = -(-c0 // step), -(-c1 // step)
                if j1 <= j0:
                    continue
            x0 = int(cols[j0])
            win = RioWindow(x0, int(r), int(cols[j1 - 1]) + 1 - x0, 1)
            data[:, i, j0:j1] = ds.read(bands, window=win)[:, 0, ::step]
            masks[:, i, j0:j1] = ds.read_masks(bands, window=win)[:, 0, ::step]
    valid = np.all(masks > 0, axis=0)
    if data.dtype.kind == "f":  # NaN is never data (as in read_window)
        valid &= np.isfinite(data).all(axis=0)
    if data.dtype != np.uint8:
        data = stretch_to_uint8(data, valid)
    if data.shape[0] == 1:
        data = np.repeat(data, 3, axis=0)
    elif data.shape[0] == 2:
        data = np.concatenate([data, data[:1]], axis=0)
    return data, valid, step


def save_quicklook(path: str | os.PathLike, rgb: np.ndarray, overlays: Sequence[tuple[np.ndarray, RGB, float]] = (),
                   *, points: Sequence[tuple[float, float]] | None = None, point_color: RGB = (255, 255, 0),
                   lines: Sequence[tuple[np.ndarray, np.ndarray, RGB, int]] = (),
                   legend: Sequence[tuple[str, RGB]] = (), title: str | None = None,
                   invalid: np.ndarray | None = None) -> None:
    """Write a PNG of ``rgb`` with masks blended over it (atomically).

    Parameters
    ----------
    path : path-like
        Output ``.png``.
    rgb : ndarray of uint8, shape (3, H, W)
    overlays : sequence of (mask (H, W) bool, (r, g, b), alpha in [0, 1])
        Blended in order.
    points : sequence of (row, col), optional
        Pixel positions drawn as small circles in ``point_color`` (e.g. waypoints).
    lines : sequence of (rows (N,), cols (N,), (r, g, b), width_px)
        Polylines in pixel coordinates (e.g. routes).
    legend : sequence of (name, (r, g, b))
        Drawn as swatches in the top-left corner.
    title : str, optional
        Drawn on a strip above the image.
    invalid : ndarray of bool, shape (H, W), optional
        Pixels drawn dark grey (no data).

    Raises
    ------
    InputError
        Shapes do not match.
    """
    from PIL import Image, ImageDraw

    from geonav.io.atomic import atomic_path

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[0] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"quicklook image must be (3, H, W) uint8, got {rgb.shape} {rgb.dtype}")
    h, w = rgb.shape[1:]
    img = np.moveaxis(rgb, 0, -1).astype(np.float32)
    if invalid is not None:
        img[np.asarray(invalid, dtype=bool)] = (40, 40, 40)
    for mask, color, alpha in overlays:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (h, w):
            raise InputError(f"overlay mask {mask.shape} does not match the image {(h, w)}")
        a = float(np.clip(alpha, 0.0, 1.0))
        img[mask] = img[mask] * (1 - a) + np.asarray(color, dtype=np.float32) * a
    pil = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8), "RGB")
    draw = ImageDraw.Draw(pil)
    for rows, cols, color, width in lines:
        xy = list(zip((np.asarray(cols, dtype=float) + 0.5).tolist(), (np.asarray(rows, dtype=float) + 0.5).tolist()))
        if len(xy) >= 2:
            draw.line(xy, fill=tuple(color), width=int(width), joint="curve")
    radius = max(3, min(h, w) // 150)
    for r, c in (points or ()):
        x, y = float(c) + 0.5, float(r) + 0.5
        draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=(0, 0, 0), fill=tuple(point_color))
    for i, (name, color) in enumerate(legend):
        y0 = 4 + i * 16
        draw.rectangle([4, y0, 16, y0 + 12], fill=tuple(color), outline=(0, 0, 0))
        draw.text((21, y0), str(name), fill=(255, 255, 255), stroke_width=1, stroke_fill=(0, 0, 0))
    if title:
        strip = Image.new("RGB", (w, 18), (255, 255, 255))
        ImageDraw.Draw(strip).text((4, 3), title, fill=(0, 0, 0))
        full = Image.new("RGB", (w, h + 18))
        full.paste(strip, (0, 0))
        full.paste(pil, (0, 18))
        pil = full
    with atomic_path(path) as tmp:
        # zlib level 1: measured on a 833 x 851 cost quicklook, 43 ms and 913 kB against PIL's default
        # level 6 (184 ms, 1 022 kB: its filter heuristics suit photographs, not ramps and overlays)
        pil.save(tmp, format="PNG", compress_level=1)
