"""A loaded model: network + everything needed to apply it to pixels; reading and writing model files.

Produced by :func:`load_model` and by training; consumed by evaluation and the classification engine.
The file format itself (safetensors + JSON, numpy only) is :mod:`geonav.io.modelfile`; this module
turns its arrays into a torch network and back.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from geonav.core.calibration import Calibration
from geonav.errors import ModelFileError
from geonav.io.modelfile import ModelRecord, read_model_file, write_model_file
from geonav.ml.model import Architecture, ReferenceCNN
from geonav.ml.weights import net_from_numpy, weights_to_numpy

__all__ = ["ModelBundle", "load_model", "save_model", "check_bands", "check_dataset_fit"]


@dataclass
class ModelBundle:
    """The reference CNN with its metadata.

    Attributes
    ----------
    net : ReferenceCNN or ContextNet
        The network (eval mode, CPU unless moved): the thesis's patch network, or the context network
        (:mod:`geonav.ml.context`) that labels every pixel from ~100 m of context.
    class_names : tuple of str
        Output order of the network.
    method : str
        ``"A"`` (presence, independent outputs) or ``"B"`` (centre pixel, exclusive classes).
    bands : tuple of int
        1-based image bands the network reads, in channel order.
    mean, std : ndarray, shape (C,)
        Per-channel normalisation of raw pixel values: ``x = (pixel - mean) / std``.
    calibration : object or None
        A :class:`geonav.core.calibration.Calibration` turning raw outputs ``(K, ...)`` into
        probabilities (``calibration.apply(raw, axis=0)``), or None if uncalibrated.
    meta : dict
        Everything else stored in the model file (training report, provenance, version).
    dtype : str
        Pixel type of the training images (``uint8``, ``uint16``, ``int16``, ``float32``).
    value_range : ndarray, shape (C, 2), or None
        Per band the 0.5th/99.5th percentiles of the training pixels, in input units (None: 0..255,
        models from before image types were recorded).
    gsd_m : float or None
        Ground sample distance the model was trained at (metres per pixel; None: unknown, no resampling).
    band_names : tuple of str or None
        Description / colour interpretation of each input band of the training images.
    normalisation : {"dataset", "per-image"}
        ``dataset``: ``mean``/``std`` above; ``per-image``: every image is standardised by its own
        valid pixels' band mean and std (then ``mean`` = 0, ``std`` = 1).

    Examples
    --------
    >>> from geonav.ml.model import Architecture, ReferenceCNN
    >>> bundle = ModelBundle(net=ReferenceCNN(Architecture(n_classes=2)), class_names=("building", "other"), method="B",
    ...                      bands=(1, 2, 3), mean=np.zeros(3), std=np.ones(3))
    >>> bundle.patch_px, bundle.n_classes
    (29, 2)
    """

    net: ReferenceCNN
    class_names: tuple[str, ...]
    method: str
    bands: tuple[int, ...]
    mean: np.ndarray
    std: np.ndarray
    calibration: Any = None
    meta: dict = field(default_factory=dict)
    dtype: str = "uint8"
    value_range: np.ndarray | None = None
    gsd_m: float | None = None
    band_names: tuple[str, ...] | None = None
    normalisation: str = "dataset"

    @property
    def training_range(self) -> np.ndarray:
        """``value_range``, or 0..255 per band for models that did not record one."""
        if self.value_range is not None:
            return np.asarray(self.value_range, dtype=np.float64)
        return np.tile([0.0, 255.0], (len(self.bands), 1))

    @property
    def patch_px(self) -> int:
        return self.net.arch.patch_px

    @property
    def n_classes(self) -> int:
        return len(self.class_names)


def architecture_from_dict(d: dict):
    """The architecture stored in a model file: the reference CNN's, or the context network's (``kind``)."""
    if d.get("kind") == "context":
        from geonav.ml.context import ContextArchitecture
        return ContextArchitecture.from_dict(d)
    return Architecture.from_dict({k: v for k, v in d.items() if k != "kind"})


def save_model(path: str | os.PathLike, bundle: ModelBundle) -> None:
    """Write ``bundle`` to a ``.lrnav`` model file, atomically.

    Parameters
    ----------
    path : path-like
        The model file to write (safetensors weights + JSON metadata, no pickle).
    bundle : ModelBundle

    Raises
    ------
    InputError
        If the output folder does not exist.

    Examples
    --------
    >>> import os, tempfile
    >>> from geonav import ModelBundle, load_model, save_model
    >>> from geonav.ml.model import Architecture, ReferenceCNN
    >>> bundle = ModelBundle(net=ReferenceCNN(Architecture(n_classes=2)), class_names=("building", "other"), method="B",
    ...                      bands=(1, 2, 3), mean=np.zeros(3), std=np.ones(3))
    >>> path = os.path.join(tempfile.mkdtemp(), "m.lrnav")
    >>> save_model(path, bundle)
    >>> load_model(path).class_names
    ('building', 'other')
    """
    doc = {
        "class_names": list(bundle.class_names), "method": bundle.method, "patch_px": bundle.patch_px,
        "bands": [int(b) for b in bundle.bands],
        "mean": [float(v) for v in np.asarray(bundle.mean).ravel()],
        "std": [float(v) for v in np.asarray(bundle.std).ravel()],
        "architecture": bundle.net.arch.to_dict(),
        "calibration": bundle.calibration.to_dict() if bundle.calibration is not None else None,
        "input": {"dtype": bundle.dtype, "normalisation": bundle.normalisation,
                  "value_range": None if bundle.value_range is None else
                  [[float(v) for v in row] for row in np.asarray(bundle.value_range)],
                  "gsd_m": None if bundle.gsd_m is None else float(bundle.gsd_m),
                  "band_names": None if bundle.band_names is None else [str(b) for b in bundle.band_names]},
        "meta": dict(bundle.meta),
    }
    write_model_file(path, ModelRecord(arrays=weights_to_numpy(bundle.net), doc=doc))


def load_model(path: str | os.PathLike) -> ModelBundle:
    """Read a ``.lrnav`` model file (written by ``lrnav-geo train`` or :func:`save_model`).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    ModelBundle
        Network in eval mode on the CPU, calibration restored (or None).

    Raises
    ------
    ModelFileError
        If the file is missing, not a model, truncated, of an unsupported format version, or corrupt
        (weights that do not fit the stored architecture included).

    Examples
    --------
    >>> from geonav import load_model
    >>> load_model("no-such-model.lrnav")
    Traceback (most recent call last):
    ...
    geonav.errors.ModelFileError: no-such-model.lrnav does not exist; pass a model written by 'lrnav-geo train'
    """
    path = os.fspath(path)
    record = read_model_file(path)
    doc = record.doc
    try:
        arch = architecture_from_dict(doc["architecture"])
        calib = Calibration.from_dict(doc["calibration"]) if doc.get("calibration") else None
        class_names = tuple(str(c) for c in doc["class_names"])
        bands = tuple(int(b) for b in doc["bands"])
        mean = np.asarray(doc["mean"], dtype=np.float64)
        std = np.asarray(doc["std"], dtype=np.float64)
        method = str(doc["method"])
        inp = doc.get("input") or {}  # absent in files written before image types were recorded: uint8
        dtype = str(inp.get("dtype", "uint8"))
        vr = inp.get("value_range")
        value_range = None if vr is None else np.asarray(vr, dtype=np.float64).reshape(len(bands), 2)
        gsd_m = None if inp.get("gsd_m") is None else float(inp["gsd_m"])
        names = inp.get("band_names") or ((doc.get("meta") or {}).get("dataset") or {}).get("band_names")
        band_names = None if not names else tuple(str(n) for n in names)
        normalisation = str(inp.get("normalisation", "dataset"))
        if normalisation not in ("dataset", "per-image"):
            raise ValueError(f"normalisation {normalisation!r}")
    except Exception as exc:  # noqa: BLE001 - any failure to parse the content means a corrupt file
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise ModelFileError(f"{path} is corrupt ({type(exc).__name__}: {detail}); retrain the model") from None
    if len(class_names) != arch.n_classes or len(bands) != arch.in_channels or mean.shape != (arch.in_channels,) \
            or std.shape != (arch.in_channels,):
        raise ModelFileError(f"{path} is corrupt: {len(class_names)} class names, {len(bands)} bands and "
                             f"{mean.size} means for a network of {arch.n_classes} outputs and "
                             f"{arch.in_channels} channels; retrain the model")
    net = net_from_numpy(arch, record.arrays, path=path)
    return ModelBundle(net=net, class_names=class_names, method=method, bands=bands, mean=mean, std=std,
                       calibration=calib, meta=doc.get("meta") or {}, dtype=dtype, value_range=value_range,
                       gsd_m=gsd_m, band_names=band_names, normalisation=normalisation)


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
                             f"{_bands(bands)}; build the dataset with `bands` {_bands(bundle.bands)} or "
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
