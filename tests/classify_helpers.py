"""Helpers for the classification-engine tests: a small random-weight model and synthetic images."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import rasterio
import torch
from affine import Affine

from geonav.ml.bundle import ModelBundle
from geonav.ml.model import Architecture, ReferenceCNN

CLASSES = ("building", "road", "grass", "debris")
A = 1.7159


class LinearCalibration:
    """A test-only calibration: raw output in [-1.7159, 1.7159] mapped linearly to [0, 1] and clipped."""

    def apply(self, raw, axis=0):
        return np.clip((np.asarray(raw, dtype=np.float32) + A) / (2 * A), 0, 1).astype(np.float32)

    def to_dict(self):
        return {"kind": "linear-test"}


def make_bundle(seed: int = 0, *, classes=CLASSES, channels: int = 3, **arch) -> ModelBundle:
    torch.manual_seed(seed)
    net = ReferenceCNN(Architecture(in_channels=channels, n_classes=len(classes), **arch)).eval()
    with torch.no_grad():  # larger weights than the default init, so outputs spread over the tanh range
        for p in net.parameters():
            p.mul_(2.0)
    return ModelBundle(net=net, class_names=tuple(classes), method="B", bands=tuple(range(1, channels + 1)),
                       mean=np.full(channels, 110.0), std=np.full(channels, 45.0),
                       calibration=LinearCalibration())


def smooth_image(height: int, width: int, *, channels: int = 3, seed: int = 0) -> np.ndarray:
    """A uint8 (C, H, W) image with structure at several scales (not pure noise)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (channels, height // 8 + 2, width // 8 + 2)).astype(np.float32)
    big = np.repeat(np.repeat(small, 8, axis=1), 8, axis=2)[:, :height, :width]
    noise = rng.normal(0, 25, (channels, height, width))
    return np.clip(big * 0.7 + noise + 30, 0, 254).astype(np.uint8)


def write_image(path, data, *, res=0.8, nodata=None, crs="EPSG:32633") -> str:
    c, h, w = data.shape
    prof = dict(driver="GTiff", height=h, width=w, count=c, dtype=data.dtype.name,
                transform=Affine(res, 0, 500000.0, 0, -res, 6000000.0))
    if crs is not None:
        prof["crs"] = crs
    if nodata is not None:
        prof["nodata"] = nodata
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(data)
    return str(path)


def patch_probs(bundle: ModelBundle, data: np.ndarray, rows, cols) -> np.ndarray:
    """Reference: cut the 29x29 windows centred on (rows, cols) out and run the patch network; (N, K)."""
    p = bundle.patch_px // 2
    x = (data.astype(np.float32) - bundle.mean.astype(np.float32)[:, None, None]) / bundle.std.astype(np.float32)[:, None, None]
    pats = np.stack([x[:, r - p:r + p + 1, c - p:c + p + 1] for r, c in zip(rows, cols)])
    with torch.no_grad():
        raw = bundle.net(torch.from_numpy(np.ascontiguousarray(pats, dtype=np.float32))).numpy()
    return bundle.calibration.apply(raw, axis=1)


def read_all(path):
    with rasterio.open(path) as ds:
        return ds.read(), ds.profile, ds.descriptions, ds.transform, ds.crs


def write_calibrated_model(path, seed: int = 0):
    """A random-weight 4-class model with a simple monotone calibration, saved as a model file."""
    from geonav.core.calibration import Calibration
    from geonav.ml.bundle import save_model

    bundle = make_bundle(seed)
    grid = np.linspace(-1.7159, 1.7159, 9)
    bundle.calibration = Calibration(grid=grid, table=np.tile(np.linspace(0.02, 0.98, 9), (4, 1)),
                                     prior=np.full(4, 0.25), method="bayes", n_samples=100)
    save_model(path, bundle)
    return path


def write_x16_copy(src, dst) -> str:
    """A uint16 copy of a uint8 GeoTIFF with every value x16 (12-bit data stored in the high bits)."""
    with rasterio.open(src) as ds:
        prof = dict(ds.profile, dtype="uint16", nodata=None if ds.nodata is None else ds.nodata * 16)
        data = ds.read().astype(np.uint16) * 16
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(dst, "w", **prof) as out:
        out.write(data)
    return str(dst)
