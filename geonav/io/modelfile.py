"""The ``.lrnav`` model file: safetensors weights + JSON metadata, no pickle.

Layout: a standard safetensors file (``safetensors.safe_open`` and any safetensors viewer can read
it). The tensors are the network's ``state_dict`` (float32, names ``conv1.weight`` ... ``fc2.bias``).
The safetensors header metadata (string -> string) holds

* ``format`` = ``"lrnav-model"`` and ``format_version`` (currently ``"1"``);
* ``lrnav`` = one JSON document: class names, method, patch size, bands, per-band mean/std,
  architecture, calibration tables, training report, dataset provenance, library version.

Files are written atomically (temporary name + rename). Loading checks, in order: the file exists, it
is a safetensors file with our format tag (else "not a model"), its size matches the header (else
"truncated"), its format version is one we read, and the weights fit the stored architecture.
"""
from __future__ import annotations

import json
import os
import struct
from typing import Sequence

import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from geonav import __version__
from geonav.core.calibration import Calibration
from geonav.errors import ModelFileError
from geonav.io.reports import json_safe
from geonav.io.writers import atomic_path
from geonav.ml.bundle import ModelBundle
from geonav.ml.model import Architecture
from geonav.ml.weights import net_from_numpy, weights_to_numpy

__all__ = ["save_model", "load_model", "check_bands", "check_dataset_fit", "FORMAT", "FORMAT_VERSION"]

FORMAT = "lrnav-model"
FORMAT_VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024


def save_model(path: str | os.PathLike, bundle: ModelBundle) -> None:
    """Write ``bundle`` to ``path`` atomically.

    Raises
    ------
    InputError
        If the output folder does not exist.
    """
    doc = {
        "class_names": list(bundle.class_names), "method": bundle.method, "patch_px": bundle.patch_px,
        "bands": [int(b) for b in bundle.bands],
        "mean": [float(v) for v in np.asarray(bundle.mean).ravel()],
        "std": [float(v) for v in np.asarray(bundle.std).ravel()],
        "architecture": bundle.net.arch.to_dict(),
        "calibration": bundle.calibration.to_dict() if bundle.calibration is not None else None,
        "meta": {**bundle.meta, "library_version": __version__},
    }
    doc = json_safe(doc)
    blob = st_save(weights_to_numpy(bundle.net),
                   metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION),
                             "lrnav": json.dumps(doc, allow_nan=False)})
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(blob)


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


def load_model(path: str | os.PathLike) -> ModelBundle:
    """Read a model file.

    Returns
    -------
    ModelBundle
        Network in eval mode on the CPU, calibration restored (or None).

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
        arch = Architecture.from_dict(doc["architecture"])
        calib = Calibration.from_dict(doc["calibration"]) if doc.get("calibration") else None
        arrays = st_load(data)
        class_names = tuple(str(c) for c in doc["class_names"])
        bands = tuple(int(b) for b in doc["bands"])
        mean = np.asarray(doc["mean"], dtype=np.float64)
        std = np.asarray(doc["std"], dtype=np.float64)
        method = str(doc["method"])
    except Exception as exc:  # noqa: BLE001 - any failure to parse the content means a corrupt file
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise ModelFileError(f"{path} is corrupt ({type(exc).__name__}: {detail}); retrain the model") from None
    broken = [k for k, a in arrays.items() if a.dtype.kind == "f" and not np.all(np.isfinite(a))]
    if broken or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        what = f"NaN or infinite weights ({', '.join(sorted(broken)[:3])})" if broken else "NaN or zero normalisation"
        raise ModelFileError(f"{path} has {what}: its training diverged; retrain it (e.g. with a smaller learning rate)")
    if len(class_names) != arch.n_classes or len(bands) != arch.in_channels or mean.shape != (arch.in_channels,) \
            or std.shape != (arch.in_channels,):
        raise ModelFileError(f"{path} is corrupt: {len(class_names)} class names, {len(bands)} bands and "
                             f"{mean.size} means for a network of {arch.n_classes} outputs and "
                             f"{arch.in_channels} channels; retrain the model")
    net = net_from_numpy(arch, arrays, path=path)
    return ModelBundle(net=net, class_names=class_names, method=method, bands=bands, mean=mean, std=std,
                       calibration=calib, meta=doc.get("meta") or {})


def check_bands(bundle: ModelBundle, n_bands: int, path: str | os.PathLike) -> None:
    """Refuse an image whose band count cannot feed the model.

    Parameters
    ----------
    bundle : ModelBundle
    n_bands : int
        Number of bands of the image at ``path``.
    path : path-like
        The image (for the message).

    Raises
    ------
    ModelFileError
        If the model reads a band the image does not have.
    """
    if max(bundle.bands) > n_bands:
        raise ModelFileError(f"the model was made for bands {_bands(bundle.bands)} ({len(bundle.bands)} "
                             f"channels) but {os.fspath(path)} has {n_bands} band(s); use a model trained "
                             f"on this kind of image, or retrain with 'lrnav-geo train'")


def check_dataset_fit(bundle: ModelBundle, *, class_names: Sequence[str], bands: Sequence[int], patch_px: int,
                      method: str, path: str | os.PathLike) -> None:
    """Refuse a training set whose classes, bands, patch size or method differ from the model's.

    Raises
    ------
    ModelFileError
        On any mismatch, naming both values.
    """
    path = os.fspath(path)
    if tuple(bands) != tuple(bundle.bands):
        raise ModelFileError(f"the model was made for bands {_bands(bundle.bands)} but {path} holds bands "
                             f"{_bands(bands)}; build the dataset with --bands {_bands(bundle.bands)} or "
                             f"use a matching model")
    if int(patch_px) != bundle.patch_px:
        raise ModelFileError(f"the model reads {bundle.patch_px} px patches but {path} holds {patch_px} px "
                             f"patches; rebuild the dataset with the model's patch size")
    if tuple(class_names) != tuple(bundle.class_names) or method != bundle.method:
        raise ModelFileError(f"the model has classes {','.join(bundle.class_names)} (method {bundle.method}) "
                             f"but {path} has {','.join(class_names)} (method {method}); use a dataset "
                             f"built with the same classes and method")


def _bands(bands: Sequence[int]) -> str:
    return ",".join(str(int(b)) for b in bands)
