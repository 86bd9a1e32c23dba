"""The chips training-set file (``dataset`` with ``method`` chips): a safetensors file, streamed both ways.

Layout: a standard safetensors file (``safetensors.numpy.load_file`` and any safetensors viewer read
it; no pickle). Tensors, in file order:

==============  ==========  ===============  ==================================================
name            dtype       shape            meaning
==============  ==========  ===============  ==================================================
``pixels``      the images' (N, C, S, S)     chip pixels in input units, band-first (0 where
                type                         the label is NODATA)
``labels``      uint8       (N, S, S)        class index; 254 valid but unlabelled; 255 nodata
``image_id``    int32       (N,)             index into ``images``
``area_id``     int32       (N,)             index into ``areas``
``split``       int8        (N,)             0 train, 1 test, 2 calibration, 3 validation
``rows``        int32       (N,)             chip's top-left pixel in its image (at the set's GSD)
``cols``        int32       (N,)
==============  ==========  ===============  ==================================================

The header's ``__metadata__`` holds ``format`` = ``"lrnav-geo-chips"``, ``format_version`` and
``lrnav``, a JSON document: ``class_names`` (background last), ``background``, ``chip_px``, ``gsd_m``,
``bands``, ``band_names``, ``dtype``, ``value_range`` (C x [lo, hi]), ``mean``/``std`` (the training
chips' valid pixels), ``images`` (path, labels, label kind, area, CRS WKT, transform, size, per-band
``mean``/``std`` of the image's valid pixels, pixels per class), ``areas`` (name, footprint as a
GeoJSON polygon in EPSG:4326, pixels per class), ``split`` (how), ``seed``, ``counts``.

**Writing** (:class:`ChipWriter`) streams chips to a temporary file as they are cut, so memory holds one
image at a time; the final file (header, then the tensors) is assembled beside the target and renamed
into place when complete. **Reading** (:func:`read_chips`) maps the tensors into memory
(``numpy.memmap``): a set larger than memory streams from disk as the training reads its chips.
"""
from __future__ import annotations

import json
import os
import shutil
import struct
from dataclasses import dataclass

import numpy as np

from geonav import __version__
from geonav.errors import DatasetError, InputError

__all__ = ["FORMAT", "FORMAT_VERSION", "ChipSet", "ChipWriter", "read_chips", "is_chips_file"]

FORMAT = "lrnav-geo-chips"
FORMAT_VERSION = 1
_DT = {"uint8": "U8", "uint16": "U16", "int16": "I16", "int32": "I32", "int8": "I8", "float32": "F32"}
_NP = {v: k for k, v in _DT.items()}
_SMALL = (("image_id", "int32"), ("area_id", "int32"), ("split", "int8"), ("rows", "int32"), ("cols", "int32"))
_MAX_HEADER = 64 * 1024 * 1024


@dataclass
class ChipSet:
    """A chips file as memory maps plus its document (see the module docstring)."""

    pixels: np.ndarray
    labels: np.ndarray
    image_id: np.ndarray
    area_id: np.ndarray
    split: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    meta: dict
    path: str = ""

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.meta["class_names"])

    @property
    def chip_px(self) -> int:
        return int(self.meta["chip_px"])

    def indices(self, split: str) -> np.ndarray:
        from geonav.core.chips import CHIP_SPLITS
        if split not in CHIP_SPLITS:
            raise InputError(f"split {split!r} is unknown; use one of {', '.join(CHIP_SPLITS)}")
        return np.flatnonzero(np.asarray(self.split) == CHIP_SPLITS.index(split))


def is_chips_file(path: str | os.PathLike) -> bool:
    """True when ``path`` is a safetensors file tagged as an lrnav-geo chips set."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                return False
            (n,) = struct.unpack("<Q", head)
            if n > _MAX_HEADER:
                return False
            doc = json.loads(f.read(n))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and (doc.get("__metadata__") or {}).get("format") == FORMAT


class ChipWriter:
    """Stream chips into a chips file: ``with ChipWriter(path, C, S, dtype) as w: w.add(...); w.meta = {...}``.

    The file appears at ``path`` only when the ``with`` block ends without error; the temporary data
    beside it is removed on every exit path.

    Raises
    ------
    InputError
        The output folder does not exist or has too little free space for ``expected_bytes``.
    """

    def __init__(self, path: str | os.PathLike, channels: int, chip_px: int, dtype: str, *,
                 expected_bytes: int | None = None) -> None:
        self.path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(folder):
            raise InputError(f"{self.path}: output folder {folder} does not exist; create it first")
        if expected_bytes is not None:
            free = shutil.disk_usage(folder).free
            if 2 * expected_bytes > free:  # the streamed data and the final file exist side by side
                raise InputError(f"{self.path}: the chips need {2 * expected_bytes / 1e9:.2f} GB while writing but "
                                 f"{folder} has {free / 1e9:.2f} GB free; lower `count` or `chip_px`, or write "
                                 f"to another disk", param="count")
        if dtype not in _DT:
            raise InputError(f"chip pixels of type {dtype} cannot be stored; use uint8, uint16, int16 or float32")
        self.channels, self.chip_px, self.dtype = int(channels), int(chip_px), dtype
        self.meta: dict = {}
        self._small: dict[str, list] = {k: [] for k, _ in _SMALL}
        self._n = 0
        from geonav.io.outputs import remove_stale_temporaries, temp_name
        remove_stale_temporaries(self.path)  # streamed data of a killed run (our temporary names)
        self._parts = {"pixels": temp_name(self.path), "labels": temp_name(self.path)}
        self._px = open(self._parts["pixels"], "wb")
        self._lab = open(self._parts["labels"], "wb")

    def __enter__(self) -> "ChipWriter":
        return self

    def add(self, pixels: np.ndarray, labels: np.ndarray, *, image_id: int, area_id: int, split: int, row: int,
            col: int) -> None:
        """Append one chip ``(C, S, S)`` with its labels ``(S, S)``."""
        s = self.chip_px
        if pixels.shape != (self.channels, s, s) or labels.shape != (s, s):
            raise InputError(f"chip of shape {pixels.shape}/{labels.shape} does not fit a set of "
                             f"{self.channels}-band {s} px chips")
        self._px.write(np.ascontiguousarray(pixels, dtype=self.dtype).tobytes())
        self._lab.write(np.ascontiguousarray(labels, dtype=np.uint8).tobytes())
        for k, v in (("image_id", image_id), ("area_id", area_id), ("split", split), ("rows", row), ("cols", col)):
            self._small[k].append(int(v))
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            self._px.close()
            self._lab.close()
            if exc_type is None:
                self._finish()
        finally:
            for part in self._parts.values():
                if os.path.exists(part):
                    os.remove(part)
        return False

    def _finish(self) -> None:
        from geonav.io.atomic import atomic_path
        from geonav.io.reports import json_safe
        n, c, s = self._n, self.channels, self.chip_px
        shapes = {"pixels": ((n, c, s, s), self.dtype), "labels": ((n, s, s), "uint8")}
        shapes.update({k: ((n,), dt) for k, dt in _SMALL})
        header: dict = {"__metadata__": {"format": FORMAT, "format_version": str(FORMAT_VERSION),
                                         "lrnav": json.dumps(json_safe({**self.meta, "geonav_version": __version__}),
                                                             allow_nan=False)}}
        off = 0
        for name, (shape, dt) in shapes.items():
            size = int(np.prod(shape)) * np.dtype(dt).itemsize
            header[name] = {"dtype": _DT[dt], "shape": list(shape), "data_offsets": [off, off + size]}
            off += size
        blob = json.dumps(header, separators=(",", ":")).encode()
        blob += b" " * (-len(blob) % 8)  # safetensors pads the header to 8 bytes
        with atomic_path(self.path) as tmp:
            with open(tmp, "wb") as out:
                out.write(struct.pack("<Q", len(blob)))
                out.write(blob)
                for name in ("pixels", "labels"):
                    with open(self._parts[name], "rb") as f:
                        shutil.copyfileobj(f, out, 16 * 1024 * 1024)
                for k, dt in _SMALL:
                    out.write(np.asarray(self._small[k], dtype=dt).tobytes())


def read_chips(path: str | os.PathLike) -> ChipSet:
    """Open a chips file (its tensors as read-only memory maps).

    Raises
    ------
    DatasetError
        Missing, not a chips file, truncated, of another format version, or inconsistent.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DatasetError(f"{path} does not exist; build a chips set with 'lrnav-geo dataset' with `method` chips")
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(8)
        n = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
        if not 0 < n <= _MAX_HEADER or 8 + n > size:
            raise DatasetError(f"{path} is not an lrnav-geo chips file (or is truncated); rebuild it with "
                               f"'lrnav-geo dataset' with `method` chips")
        try:
            header = json.loads(f.read(n))
        except (ValueError, UnicodeDecodeError):
            raise DatasetError(f"{path} has an unreadable header; rebuild it with 'lrnav-geo dataset'") from None
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{path} is not an lrnav-geo chips file (no '{FORMAT}' tag); build one with "
                           f"'lrnav-geo dataset' with `method` chips")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise DatasetError(f"{path} is a chips file of format version {meta.get('format_version')}; this "
                           f"lrnav-geo reads version {FORMAT_VERSION}: rebuild the set")
    arrays = {}
    base = 8 + n
    try:
        doc = json.loads(meta["lrnav"])
        for name in ("pixels", "labels") + tuple(k for k, _ in _SMALL):
            t = header[name]
            b0, b1 = (int(v) for v in t["data_offsets"])
            shape = tuple(int(v) for v in t["shape"])
            dt = np.dtype(_NP[t["dtype"]])
            if b1 - b0 != int(np.prod(shape)) * dt.itemsize or base + b1 > size:
                raise ValueError(f"tensor {name} does not fit the file")
            arrays[name] = (np.memmap(path, dtype=dt, mode="r", offset=base + b0, shape=shape) if np.prod(shape)
                            else np.zeros(shape, dt))
    except (KeyError, ValueError, TypeError) as exc:
        raise DatasetError(f"{path} is a corrupt or truncated chips file ({exc}); rebuild it with "
                           f"'lrnav-geo dataset' with `method` chips") from None
    nchips = arrays["labels"].shape[0]
    if any(arrays[k].shape[0] != nchips for k in arrays):
        raise DatasetError(f"{path}: its tensors hold different chip counts; rebuild the set")
    small = {k: np.asarray(arrays[k]) for k, _ in _SMALL}
    return ChipSet(pixels=arrays["pixels"], labels=arrays["labels"], meta=doc, path=path, **small)
