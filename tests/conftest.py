"""Shared fixtures: paths to the bundled real data and a factory for small synthetic GeoTIFFs."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_tiles"
NB1 = SAMPLES / "nb-aerial" / "23322E759967N_clipped_1m_1of2.tif"
NB2 = SAMPLES / "nb-aerial" / "23322E759967N_clipped_1m_2of2.tif"
NB_LABELS = SAMPLES / "nb-aerial" / "BakerLake_2017_clipped.gpkg"
MA_IMAGE = SAMPLES / "massachusetts-buildings" / "22978945_15.tif"
MA_LABELS = SAMPLES / "massachusetts-buildings" / "buildings_22978945_15.gpkg"
NB_CLASSES = "1=forest,2=water,3=road,4=building"


@pytest.fixture
def make_geotiff(tmp_path):
    """Factory: ``make_geotiff(array (C,H,W) or (H,W), crs=..., res=..., origin=..., nodata=..., name=...)``."""

    def _make(data, *, crs="EPSG:32633", res=1.0, origin=(500000.0, 6000000.0), nodata=None,
              name="img.tif", transform=None, descriptions=None, **profile):
        data = np.asarray(data)
        if data.ndim == 2:
            data = data[None]
        c, h, w = data.shape
        if transform is None:
            transform = Affine(res, 0, origin[0], 0, -res, origin[1])
        path = tmp_path / name
        prof = dict(driver="GTiff", height=h, width=w, count=c, dtype=data.dtype.name, crs=crs,
                    transform=transform)
        if nodata is not None:
            prof["nodata"] = nodata
        prof.update(profile)
        with rasterio.open(path, "w", **prof) as dst:
            dst.write(data)
            if descriptions:
                for i, d in enumerate(descriptions, 1):
                    dst.set_band_description(i, d)
        return path

    return _make


@pytest.fixture
def run_cli(capsys):
    """Run ``lrnav-geo ARGS`` in-process through the real console entry; returns (exit_code, stdout, stderr)."""
    from geonav_cli.main import cli

    def _run(*args):
        capsys.readouterr()
        try:
            cli([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        out = capsys.readouterr()
        return code, out.out, out.err

    return _run


@pytest.fixture
def model(tmp_path):
    """A random-weight 4-class model with a monotone calibration, saved as ``model.lrnav`` (classify CLI tests)."""
    from classify_helpers import write_calibrated_model
    return write_calibrated_model(tmp_path / "model.lrnav")


@pytest.fixture
def small_image(tmp_path):
    """Factory: ``small_image(h, w, seed=3)`` -> path of a structured uint8 RGB GeoTIFF (0.8 m, EPSG:32633)."""
    from classify_helpers import smooth_image, write_image

    def _make(height: int = 100, width: int = 120, *, seed: int = 3, name: str = "img.tif") -> str:
        return write_image(tmp_path / name, smooth_image(height, width, seed=seed))

    return _make
