"""The training-set file written by ``lrnav-geo dataset`` and read by ``train`` / ``evaluate``.

File format (version 2; version 1 files, always uint8, are read as before)
---------------------------------------------------------------------------
One ``.npz`` file (a ZIP archive of ``.npy`` arrays, readable with ``numpy.load(path)`` and no pickle),
holding these members, written in this order, uncompressed (``ZIP_STORED``) with a fixed timestamp so
that the same inputs and seed give a byte-identical file:

=============  ============  ==================  =====================================================
member         dtype         shape               meaning
=============  ============  ==================  =====================================================
``patches``    see below     (N, C, P, P)        pixels, band-first; patch ``n`` is centred on
                                                 (``rows[n]``, ``cols[n]``) of image ``image_id[n]``
``targets``    float32       (N, K)              +1 / -1 per class, in ``meta["class_names"]`` order
``rows``       int32         (N,)                centre pixel row in its image (0-based)
``cols``       int32         (N,)                centre pixel column
``x``          float64       (N,)                centre pixel's centre, map units of that image's CRS
``y``          float64       (N,)
``image_id``   int32         (N,)                index into ``meta["images"]``
``split``      int8          (N,)                0 train, 1 test, 2 calibration
``meta``       unicode, ()   scalar              JSON text (below); ``json.loads(str(f["meta"]))``
=============  ============  ==================  =====================================================

Rows are ordered by split, then image, then row, then column. ``meta`` keys:

- ``format`` = ``"lrnav-geo-dataset"``, ``version`` = 1, ``geonav_version``.
- ``method``: ``"A"`` (presence: independent outputs, several +1 possible) or ``"B"`` (centre pixel:
  exactly one +1 per row).
- ``class_names`` (K names; for Method B with a background class it is last), ``background`` (its
  name or null), ``patch_px`` (P), ``min_pixels`` (Method A; null for B), ``unlabelled``
  (``"absent"`` or ``"discard:X"``, X in percent), ``max_nodata`` (share), ``balance`` (share or null).
- ``bands`` (1-based band numbers read, C of them), ``band_names``, ``mean`` / ``std`` (C floats:
  per-band mean and standard deviation of the raw pixel values of the *train* split; normalise as
  ``(patch - mean) / std``).
- ``dtype`` (version 2): the patches' type, that of the images: ``uint8``, ``uint16``, ``int16`` or
  ``float32`` (images of different types are promoted, else stored as float32). Pixels are stored
  as read, in input units; in float32 sets a nodata pixel inside a patch (``max_nodata`` > 0) holds 0,
  never NaN. Missing in version 1: ``uint8``.
- ``value_range`` (version 2): per band ``[lo, hi]``, the 0.5th/99.5th percentiles of the valid
  pixels of all images (what a model checks images against; missing in version 1: 0..255).
- ``gsd_m`` (version 2): ground sample distance of the patches in metres (the ``gsd`` the images
  were resampled to, or their common GSD; null when they differ and none was given).
- ``images``: one entry per ``image_id``: ``image`` (absolute path), ``labels`` (absolute path of
  the labels file or masks GeoTIFF, or the ``label NAME=FILE`` items as given), ``crs_wkt``,
  ``transform`` (6 GDAL-order affine coefficients a, b, c, d, e, f), ``pixel_size`` [x, y],
  ``height``, ``width``, ``split`` (images split: the image's split code; else null); version 2
  adds ``dtype``, ``gsd_m``, ``value_range`` and the valid pixels' ``mean``/``std`` per band (for
  per-image normalisation). The grid fields describe the image as sampled (after ``gsd``).
- ``split``: ``kind`` (halves, blocks, images), ``axis``, ``block_px``, ``test_share``,
  ``calibration_share``.
- ``seed``, ``count_requested``, ``counts``: ``candidates``, ``discarded`` {reason: n}, ``eligible``,
  ``possible`` {split: n, total}, ``sampled`` {split: n}, ``per_class`` {split: {class: n present}},
  ``per_image`` [{candidates, discarded, eligible}], ``notes`` [warnings].

Use :func:`read_dataset` (validated, clear :class:`~geonav.errors.DatasetError` messages) and
:func:`write_dataset` (atomic).
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from geonav.errors import DatasetError

__all__ = ["FORMAT", "VERSION", "ARRAYS", "PATCH_DTYPES", "TrainingSet", "read_dataset", "write_dataset"]

FORMAT = "lrnav-geo-dataset"
VERSION = 2
#: patch dtypes a training set may hold (the images' type; see :mod:`geonav.core.radiometry`)
PATCH_DTYPES = ("uint8", "uint16", "int16", "float32")
#: member name -> (dtype, ndim), in file order
ARRAYS: dict[str, tuple[str, int]] = {
    "patches": ("uint8", 4), "targets": ("float32", 2), "rows": ("int32", 1), "cols": ("int32", 1),
    "x": ("float64", 1), "y": ("float64", 1), "image_id": ("int32", 1), "split": ("int8", 1),
}
SPLIT_CODES = {"train": 0, "test": 1, "calibration": 2}
_REQUIRED_META = ("format", "version", "method", "class_names", "patch_px", "bands", "mean", "std", "images")
_DATE = (1980, 1, 1, 0, 0, 0)


@dataclass
class TrainingSet:
    """A training set in memory: the arrays of the file plus its metadata (see the module docstring)."""

    patches: np.ndarray
    targets: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    x: np.ndarray
    y: np.ndarray
    image_id: np.ndarray
    split: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.patches.shape[0])

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(self.meta["class_names"])

    @property
    def method(self) -> str:
        return str(self.meta["method"])

    @property
    def patch_px(self) -> int:
        return int(self.meta["patch_px"])

    @property
    def mean(self) -> np.ndarray:
        """Per-band mean of the train split, shape (C,)."""
        return np.asarray(self.meta["mean"], dtype=np.float64)

    @property
    def std(self) -> np.ndarray:
        """Per-band standard deviation of the train split, shape (C,)."""
        return np.asarray(self.meta["std"], dtype=np.float64)

    @property
    def dtype(self) -> str:
        """The patches' dtype (``uint8`` for version 1 files)."""
        return str(self.meta.get("dtype", "uint8"))

    @property
    def value_range(self) -> np.ndarray:
        """Per-band ``[lo, hi]`` of the images' valid pixels, shape (C, 2) (0..255 for version 1 files)."""
        vr = self.meta.get("value_range")
        c = len(self.meta["bands"])
        if vr is None:
            return np.tile([0.0, 255.0], (c, 1))
        return np.array([[np.nan if v is None else float(v) for v in row] for row in vr], dtype=np.float64)

    @property
    def gsd_m(self) -> float | None:
        """Ground sample distance of the patches (None: unknown or mixed)."""
        g = self.meta.get("gsd_m")
        return None if g is None else float(g)

    def select(self, split: str | int) -> "TrainingSet":
        """The rows of one split (``"train"``, ``"test"``, ``"calibration"`` or 0/1/2), same metadata."""
        code = SPLIT_CODES.get(split, split) if isinstance(split, str) else int(split)
        if code not in (0, 1, 2):
            raise DatasetError(f"split {split!r} is unknown; use train, test or calibration")
        keep = np.flatnonzero(self.split == code)
        return TrainingSet(**{k: getattr(self, k)[keep] for k in ARRAYS}, meta=self.meta)


def write_dataset(path: str | os.PathLike, ts: TrainingSet) -> None:
    """Write ``ts`` to ``path`` (atomic, deterministic: same content gives the same bytes).

    Raises
    ------
    DatasetError
        The arrays or metadata are inconsistent (checked as :func:`read_dataset` would).
    """
    from geonav.io.atomic import atomic_path
    path = os.fspath(path)
    arrays = {k: np.ascontiguousarray(np.asarray(getattr(ts, k)).astype(ARRAYS[k][0], copy=False)) for k in ARRAYS
              if k != "patches"}
    arrays = {"patches": np.ascontiguousarray(ts.patches), **arrays}
    _validate(path, arrays, ts.meta)
    meta_text = json.dumps(ts.meta, sort_keys=True, ensure_ascii=False, allow_nan=False)
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, arr in list(arrays.items()) + [("meta", np.array(meta_text))]:
                info = zipfile.ZipInfo(name + ".npy", date_time=_DATE)
                info.compress_type = zipfile.ZIP_STORED
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, arr, allow_pickle=False)


def read_dataset(path: str | os.PathLike) -> TrainingSet:
    """Read and validate a training-set file.

    Raises
    ------
    DatasetError
        Missing file, not an ``.npz`` from ``lrnav-geo dataset``, missing or mistyped member, arrays
        of inconsistent length, targets not in {-1, +1}, split codes outside 0..2, or metadata that
        does not match the arrays. The message names the file and the problem.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(f"{path}: no such file; build one with 'lrnav-geo dataset IMAGE LABELS -o {os.path.basename(path)}'")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":  # an .npz is a zip archive; anything else would reach numpy's pickle check
        raise DatasetError(f"{path} is not a readable .npz training set (not a zip archive); pass an .npz "
                           "written by 'lrnav-geo dataset'")
    try:
        with np.load(path, allow_pickle=False) as f:
            names = set(f.files)
            missing = [k for k in list(ARRAYS) + ["meta"] if k not in names]
            if missing:
                raise DatasetError(f"{path} is not a training set from 'lrnav-geo dataset': member(s) {missing} missing; rebuild it")
            arrays = {k: f[k] for k in ARRAYS}
            meta_text = str(f["meta"])
    except DatasetError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DatasetError(f"{path} is not a readable .npz training set ({type(exc).__name__}: {exc}); "
                           "it may be truncated: rebuild it with 'lrnav-geo dataset'") from None
    try:
        meta = json.loads(meta_text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: its 'meta' member is not valid JSON ({exc.msg}); rebuild the file") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: its 'meta' member is not a JSON object; rebuild the file")
    _validate(path, arrays, meta)
    return TrainingSet(**arrays, meta=meta)


def _validate(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    for name, (dtype, ndim) in ARRAYS.items():
        a = arrays[name]
        if name == "patches":
            dtype = str(meta.get("dtype", "uint8")) if isinstance(meta, dict) else "uint8"
            if dtype not in PATCH_DTYPES:
                raise DatasetError(f"{path}: metadata dtype {dtype!r} is not one of {', '.join(PATCH_DTYPES)}; rebuild the file")
        if a.dtype != np.dtype(dtype) or a.ndim != ndim:
            raise DatasetError(f"{path}: member '{name}' is {a.dtype} with {a.ndim} dimension(s), expected {dtype} "
                               f"with {ndim}; the file is not a lrnav-geo training set (version {VERSION})")
    n = arrays["patches"].shape[0]
    bad = [k for k in ARRAYS if arrays[k].shape[0] != n]
    if bad:
        raise DatasetError(f"{path}: member(s) {bad} do not have {n} rows like 'patches'; the file is inconsistent, rebuild it")
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{path}: metadata key(s) {missing} missing; rebuild the file with 'lrnav-geo dataset'")
    if meta["format"] != FORMAT:
        raise DatasetError(f"{path}: metadata format is {meta['format']!r}, not {FORMAT!r}")
    if int(meta["version"]) > VERSION:
        raise DatasetError(f"{path} is format version {meta['version']}, newer than this lrnav-geo reads ({VERSION}); upgrade lrnav-geo")
    if meta["method"] not in ("A", "B"):
        raise DatasetError(f"{path}: method {meta['method']!r} is neither 'A' nor 'B'")
    _, c, p, p2 = arrays["patches"].shape
    k = arrays["targets"].shape[1]
    if p != p2 or p != int(meta["patch_px"]):
        raise DatasetError(f"{path}: patches are {p}x{p2} but metadata says patch_px {meta['patch_px']}")
    if k != len(meta["class_names"]):
        raise DatasetError(f"{path}: targets have {k} columns but {len(meta['class_names'])} class names")
    if not (len(meta["bands"]) == len(meta["mean"]) == len(meta["std"]) == c):
        raise DatasetError(f"{path}: {c} channels but bands/mean/std list {len(meta['bands'])}/{len(meta['mean'])}/{len(meta['std'])}")
    t = arrays["targets"]
    if t.size and not np.all((t == 1.0) | (t == -1.0)):
        raise DatasetError(f"{path}: targets hold values other than -1 and +1")
    if meta["method"] == "B" and n and not np.all((t == 1.0).sum(axis=1) == 1):
        raise DatasetError(f"{path}: a Method B row must have exactly one +1 target")
    s = arrays["split"]
    if s.size and (s.min() < 0 or s.max() > 2):
        raise DatasetError(f"{path}: split codes outside 0 (train), 1 (test), 2 (calibration)")
    ids = arrays["image_id"]
    if ids.size and (ids.min() < 0 or ids.max() >= len(meta["images"])):
        raise DatasetError(f"{path}: image_id beyond the {len(meta['images'])} image(s) in the metadata")
