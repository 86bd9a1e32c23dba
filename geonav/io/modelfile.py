"""The ``.lrnav`` model file: safetensors weights + JSON metadata, no pickle.

Layout: a standard safetensors file (``safetensors.safe_open`` and any safetensors viewer can read
it). The tensors are the network's ``state_dict`` (float32, names ``conv1.weight`` ... ``fc2.bias``).
The safetensors header metadata (string -> string) holds

* ``format`` = ``"lrnav-model"`` and ``format_version`` (currently ``"1"``);
* ``lrnav`` = one JSON document: class names, method, patch size, bands, per-band mean/std,
  architecture, calibration tables, training report, dataset provenance, library version.

Files are written atomically (temporary name + rename). Reading checks, in order: the file exists, it
is a safetensors file with our format tag (else "not a model"), its size matches the header (else
"truncated"), its format version is one we read, and the JSON document parses.

This module holds numpy arrays and JSON only: it never imports torch. The network (and the check that
the weights fit the stored architecture) is built in :mod:`geonav.ml.bundle` (``load_model``,
``save_model``).
"""
from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass

import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from geonav import __version__
from geonav.errors import ModelFileError
from geonav.io.atomic import write_bytes_atomic
from geonav.io.reports import json_safe

__all__ = ["ModelRecord", "write_model_file", "read_model_file", "FORMAT", "FORMAT_VERSION"]

FORMAT = "lrnav-model"
FORMAT_VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024


@dataclass(frozen=True)
class ModelRecord:
    """The content of a model file, in numpy and JSON (no torch).

    Attributes
    ----------
    arrays : dict of str to ndarray
        The network's ``state_dict`` as float32 arrays (``conv1.weight`` ... ``fc2.bias``).
    doc : dict
        ``class_names``, ``method``, ``patch_px``, ``bands``, ``mean``, ``std``, ``architecture``
        (dict), ``calibration`` (dict or None), ``meta`` (dict).
    """

    arrays: dict
    doc: dict


def write_model_file(path: str | os.PathLike, record: ModelRecord) -> None:
    """Write ``record`` to ``path`` atomically (``meta.library_version`` is set to this version).

    Raises
    ------
    InputError
        If the output folder does not exist.
    """
    doc = dict(record.doc)
    doc["meta"] = {**(doc.get("meta") or {}), "library_version": __version__}
    doc = json_safe(doc)
    blob = st_save({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in record.arrays.items()},
                   metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION),
                             "lrnav": json.dumps(doc, allow_nan=False)})
    write_bytes_atomic(path, blob)


def _read_header(path: str, data: bytes) -> dict:
    size = len(data)
    if size < 8:
        raise ModelFileError(f"{path} is not an lrnav-geo model file ({size} bytes); pass a .lrnav file "
                             f"written by 'lrnav-geo train'")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER or data[8:9] != b"{":
        raise ModelFileError(f"{path} is not an lrnav-geo model file (not a safetensors file); pass a "
                             f".lrnav file written by 'lrnav-geo train'")
    if 8 + n > size:
        raise ModelFileError(f"{path} is truncated ({size} bytes, the header alone needs {8 + n}); copy the "
                             f"file again or retrain the model")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ModelFileError(f"{path} is not an lrnav-geo model file (unreadable header); pass a .lrnav "
                             f"file written by 'lrnav-geo train'") from None
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{path} is a safetensors file but not an lrnav-geo model (no '{FORMAT}' "
                             f"format tag); pass a .lrnav file written by 'lrnav-geo train'")
    try:
        ends = [int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"]
    except (KeyError, TypeError, ValueError, IndexError):
        raise ModelFileError(f"{path} has a corrupt header (tensor offsets); retrain the model") from None
    need = 8 + n + max(ends, default=0)
    if size < need:
        raise ModelFileError(f"{path} is truncated ({size} of {need} bytes); copy the file again or "
                             f"retrain the model")
    return meta


def read_model_file(path: str | os.PathLike) -> ModelRecord:
    """Read a model file's weights and document.

    Raises
    ------
    ModelFileError
        If the file is missing, not a model, truncated, of an unsupported format version, or corrupt.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ModelFileError(f"{path} does not exist; pass a model written by 'lrnav-geo train'")
    with open(path, "rb") as f:
        data = f.read()
    meta = _read_header(path, data)
    try:
        version = int(meta.get("format_version", "0"))
    except ValueError:
        version = -1
    if version != FORMAT_VERSION:
        newer = version > FORMAT_VERSION
        raise ModelFileError(f"{path} has model format version {meta.get('format_version')!r}; this "
                             f"lrnav-geo {__version__} reads version {FORMAT_VERSION}"
                             + ("; upgrade lrnav-geo" if newer else "; retrain the model"))
    try:
        doc = json.loads(meta["lrnav"])
        arrays = st_load(data)
        if not isinstance(doc, dict):
            raise TypeError("the document is not an object")
    except Exception as exc:  # noqa: BLE001 - any failure to parse the content means a corrupt file
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise ModelFileError(f"{path} is corrupt ({type(exc).__name__}: {detail}); retrain the model") from None
    broken = [k for k, a in arrays.items() if a.dtype.kind == "f" and not np.all(np.isfinite(a))]
    try:
        norm = np.asarray([*doc.get("mean", []), *doc.get("std", [])], dtype=np.float64)
    except (TypeError, ValueError):
        norm = np.zeros(0)
    if broken or not np.all(np.isfinite(norm)):
        what = f"NaN or infinite weights ({', '.join(sorted(broken)[:3])})" if broken else "a NaN normalisation"
        raise ModelFileError(f"{path} has {what}: its training diverged; retrain it (e.g. with a smaller learning rate)")
    return ModelRecord(arrays=arrays, doc=doc)
