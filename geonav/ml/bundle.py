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
    """

    net: ReferenceCNN
    class_names: tuple[str, ...]
    method: str
    bands: tuple[int, ...]
    mean: np.ndarray
    std: np.ndarray
    calibration: Any = None
    meta: dict = field(default_factory=dict)

    @property
    def patch_px(self) -> int:
        return self.net.arch.patch_px

    @property
    def n_classes(self) -> int:
        return len(self.class_names)
