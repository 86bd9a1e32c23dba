"""Pixel values across image types: value ranges, the range check, rescaling, per-image normalisation.

A model normalises raw pixels as ``(pixel - mean) / std`` with ``mean``/``std`` in the *input units*
of its training images (0..255 for 8-bit RGB, 0..4095 for 12-bit, reflectance for float32). It also
stores the *value range* of its training pixels: per band the 0.5th and 99.5th percentiles
``[lo, hi]`` of the valid pixels. An image is consistent with a model when, per band, with
``S = hi - lo`` (the model's span) and ``[lo_i, hi_i]`` the image's percentiles:

* ``hi_i <= hi + S`` and ``lo_i >= lo - S`` (not far wider: 0..4095 given to a 0..255 model), and
* not ``hi_i < lo + S / 10`` (not all far below: 0..1 reflectance given to a 0..255 model).

Everything else (a darker or brighter scene of the same sensor) passes. An inconsistent image is
refused unless the caller asks for a linear ``rescale`` (see :func:`parse_rescale`), which is folded
into the normalisation (:func:`fold_rescale`) and so costs nothing per pixel.
"""
from __future__ import annotations

import numpy as np

from geonav.errors import InputError

__all__ = ["DTYPES", "PERCENTILES", "patch_dtype", "value_range", "band_stats", "merge_ranges", "check_value_range",
           "parse_rescale", "nominal_range", "fold_rescale", "standardise_patches", "ValueRangeError"]

#: image types carried through datasets, models and classification
DTYPES = ("uint8", "uint16", "int16", "float32")
#: percentiles that define a value range
PERCENTILES = (0.5, 99.5)


class ValueRangeError(InputError):
    """An image's pixel values do not fit the value range a model was trained on."""


def patch_dtype(dtypes) -> np.dtype:
    """The dtype patches of images of ``dtypes`` are stored in.

    One common type keeps it (uint8, uint16, int16, float32); mixed integer types that fit are
    promoted (uint8 + uint16 -> uint16); everything else becomes float32.
    """
    dt = np.result_type(*[np.dtype(d) for d in dtypes])
    return dt if dt.name in DTYPES else np.dtype("float32")


def value_range(pixels: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Per-band ``[lo, hi]`` percentiles (:data:`PERCENTILES`) of the valid, finite pixels.

    Parameters
    ----------
    pixels : ndarray, shape (C, H, W)
    valid : ndarray of bool, shape (H, W), optional

    Returns
    -------
    ndarray of float64, shape (C, 2); NaN rows for a band without any valid pixel.
    """
    c = pixels.shape[0]
    flat = pixels.reshape(c, -1)
    keep = np.ones(flat.shape[1], dtype=bool) if valid is None else np.asarray(valid).reshape(-1)
    out = np.full((c, 2), np.nan)
    for b in range(c):
        v = flat[b, keep]
        if v.dtype.kind == "f":
            v = v[np.isfinite(v)]
        if v.size:
            out[b] = np.percentile(_exact_for_percentile(v), PERCENTILES)
    return out


def _exact_for_percentile(v: np.ndarray) -> np.ndarray:
    """``v`` in a type ``np.percentile`` interpolates exactly as in float64, without a float64 copy:
    unsigned integers as they are (sorted neighbours never wrap), signed ones widened to int32 (an int16
    difference can overflow), anything else float64 (checked equal on random uint8/uint16/int16 data)."""
    if v.dtype.kind == "u" and v.dtype.itemsize <= 4:
        return v
    if v.dtype.kind == "i" and v.dtype.itemsize <= 2:
        return v.astype(np.int32)
    return v.astype(np.float64)


def band_stats(pixels: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-band mean and standard deviation (floored at 1e-6) of the valid, finite pixels.

    The statistics a per-image model standardises an image by (``(pixel - mean) / std``).

    Parameters
    ----------
    pixels : ndarray, shape (C, H, W)
    valid : ndarray of bool, shape (H, W), optional
        Default: every pixel; non-finite values of a float image never count.

    Returns
    -------
    mean, std : ndarray of float64, shape (C,)
        Mean 0 and std 1 when no pixel is valid.
    """
    c = pixels.shape[0]
    keep = np.ones(pixels.shape[1:], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if pixels.dtype.kind == "f":
        keep = keep & np.isfinite(pixels).all(axis=0)
    mean, std = np.zeros(c), np.ones(c)
    if keep.any():
        for b in range(c):
            v = pixels[b][keep].astype(np.float64)
            mean[b], std[b] = v.mean(), max(float(v.std()), 1e-6)
    return mean, std


def merge_ranges(ranges) -> np.ndarray:
    """Per band the widest of several ``(C, 2)`` ranges (NaN rows ignored)."""
    arr = np.asarray(list(ranges), dtype=np.float64)
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.stack([np.nanmin(arr[:, :, 0], axis=0), np.nanmax(arr[:, :, 1], axis=0)], axis=1)


def check_value_range(image_range: np.ndarray, model_range: np.ndarray, *, path: str,
                      model_dtype: str = "uint8", image_dtype: str = "") -> None:
    """Refuse an image whose values do not fit the model's training range (rule in the module docstring).

    Raises
    ------
    ValueRangeError
        Naming the band, both ranges and the fix (``rescale``).
    """
    img = np.asarray(image_range, dtype=np.float64)
    mod = np.asarray(model_range, dtype=np.float64)
    for b in range(min(len(img), len(mod))):
        lo, hi = mod[b]
        li, hi_i = img[b]
        if not (np.isfinite(li) and np.isfinite(hi_i) and np.isfinite(lo) and np.isfinite(hi)):
            continue
        span = max(hi - lo, 1e-6)
        wide = hi_i > hi + span or li < lo - span
        low = hi_i < lo + span / 10
        if wide or low:
            what = "far wider than" if wide else "far below"
            raise ValueRangeError(
                f"{path}: band {b + 1} holds values {li:g}..{hi_i:g}{f' ({image_dtype})' if image_dtype else ''}, "
                f"{what} the {lo:g}..{hi:g} ({model_dtype}) the model was trained on; rescale the image linearly "
                f"with `rescale` auto (match its range to the model's), `rescale` FACTOR (e.g. {_factor(li, hi_i, lo, hi)}) "
                f"or `rescale` LO,HI (the image values that map to {'0 and 255' if model_dtype == 'uint8' else f'{lo:g} and {hi:g}'}), or use a model trained "
                f"on images like this one")


def _factor(li: float, hi_i: float, lo: float, hi: float) -> str:
    f = hi / hi_i if hi_i > 0 else 1.0
    return f"{f:.4g}"


def nominal_range(model_dtype: str, model_range: np.ndarray) -> np.ndarray:
    """What ``rescale="LO,HI"`` maps onto: 0..255 for uint8 models, else the training range."""
    mod = np.asarray(model_range, dtype=np.float64)
    return np.tile([0.0, 255.0], (len(mod), 1)) if model_dtype == "uint8" else mod


def parse_rescale(spec: str | float | None, image_range: np.ndarray, model_range: np.ndarray,
                  model_dtype: str = "uint8") -> tuple[np.ndarray, np.ndarray] | None:
    """Per-band linear map ``pixel * scale + offset`` into the model's units, or None.

    Parameters
    ----------
    spec : None, "none", "auto", a number or "LO,HI"
        ``auto``: per band, the image's ``[lo, hi]`` percentiles onto the model's. A number: a factor
        (e.g. ``0.0625`` for 12-bit stored as x16). ``"LO,HI"``: these image values onto the model's
        nominal range (all bands alike): 0..255 for a uint8 model, else its training ``[lo, hi]``.
    image_range, model_range : ndarray, shape (C, 2)

    Raises
    ------
    InputError
        An unreadable spec, a zero or negative factor, or a degenerate range.
    """
    if spec is None or (isinstance(spec, str) and spec.strip().lower() in ("", "none")):
        return None
    img = np.asarray(image_range, dtype=np.float64)
    mod = np.asarray(model_range, dtype=np.float64)
    c = len(mod)
    if isinstance(spec, str) and spec.strip().lower() == "auto":
        span_i = img[:, 1] - img[:, 0]
        if not np.all(np.isfinite(span_i)) or np.any(span_i <= 0):
            raise InputError(f"`rescale` auto needs an image with a spread of valid values in every band, got "
                             f"ranges {img.tolist()}; give `rescale` FACTOR or `rescale` LO,HI instead")
        scale = (mod[:, 1] - mod[:, 0]) / span_i
        return scale, mod[:, 0] - img[:, 0] * scale
    text = str(spec).strip()
    try:
        if "," in text:
            a, b = (float(v) for v in text.split(","))
            if not b > a:
                raise ValueError
            nom = nominal_range(model_dtype, mod)
            scale = (nom[:, 1] - nom[:, 0]) / (b - a)
            return scale, nom[:, 0] - a * scale
        f = float(text)
        if not (f > 0 and np.isfinite(f)):
            raise ValueError
        return np.full(c, f), np.zeros(c)
    except ValueError:
        raise InputError(f"`rescale` {spec!r} is not understood; use auto, a positive factor such as 0.0625, "
                         f"or LO,HI with LO < HI (the image values that map to the model's range)") from None


def fold_rescale(mean: np.ndarray, std: np.ndarray, scale: np.ndarray, offset: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``mean'``, ``std'`` with ``((x * scale + offset) - mean) / std == (x - mean') / std'``.

    Raises
    ------
    InputError
        If a scale is not positive.
    """
    scale = np.asarray(scale, dtype=np.float64)
    if np.any(~(scale > 0)):
        raise InputError(f"`rescale` factors must be positive, got {scale.tolist()}")
    mean = np.asarray(mean, dtype=np.float64)
    std = np.asarray(std, dtype=np.float64)
    return (mean - np.asarray(offset, dtype=np.float64)) / scale, std / scale


def standardise_patches(patches: np.ndarray, image_id: np.ndarray, means, stds) -> np.ndarray:
    """Per-image normalisation: ``(patch - mean[image]) / std[image]`` per band, as float32.

    Parameters
    ----------
    patches : ndarray, shape (N, C, P, P)
    image_id : ndarray of int, shape (N,)
    means, stds : sequence (per image) of sequence (per band) of float

    Returns
    -------
    ndarray of float32, shape (N, C, P, P)
    """
    m = np.asarray(means, dtype=np.float32)[np.asarray(image_id)][:, :, None, None]
    s = np.asarray(stds, dtype=np.float32)[np.asarray(image_id)][:, :, None, None]
    return ((patches.astype(np.float32) - m) / s).astype(np.float32, copy=False)
