"""A loaded model: network + everything needed to apply it to pixels.

Produced by :func:`geonav.io.modelfile.load_model` and by training; consumed by evaluation and the
classification engine.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geonav.ml.model import ReferenceCNN

__all__ = ["ModelBundle"]


@dataclass
class ModelBundle:
    """The reference CNN with its metadata.

    Attributes
    ----------
    net : ReferenceCNN
        The patch network (eval mode, CPU unless moved).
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
