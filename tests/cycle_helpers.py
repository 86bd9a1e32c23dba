"""A small two-class (building, other) Method B model for the update / simulate tests."""
from __future__ import annotations

import numpy as np


def write_ma_model(path, seed: int = 0, patch_px: int = 29, classes=("building", "other")):
    """A random-weight building/other model (Method B) with a monotone Bayes-style calibration,
    normalised with the Massachusetts tile's band statistics, saved as a model file."""
    import torch

    from geonav.core.calibration import Calibration
    from geonav.ml.bundle import save_model
    from geonav.ml.bundle import ModelBundle
    from geonav.ml.model import Architecture, ReferenceCNN

    torch.manual_seed(seed)
    K = len(classes)
    net = ReferenceCNN(Architecture(in_channels=3, n_classes=K, patch_px=patch_px)).eval()
    grid = np.linspace(-1.7159, 1.7159, 9)
    cal = Calibration(grid=grid, table=np.tile(np.linspace(0.02, 0.98, 9), (K, 1)), prior=np.full(K, 1.0 / K),
                      method="bayes", n_samples=100, exclusive=True)
    bundle = ModelBundle(net=net, class_names=tuple(classes), method="B", bands=(1, 2, 3),
                         mean=np.array([90.0, 95.0, 85.0]), std=np.array([45.0, 40.0, 40.0]), calibration=cal)
    save_model(path, bundle)
    return path
