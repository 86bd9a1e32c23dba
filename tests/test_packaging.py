"""The package installs as a wheel that carries what the demo needs, and tells the truth about itself."""
from __future__ import annotations

import importlib.resources
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_demo_finds_its_data_through_importlib_resources():
    from geonav.pipeline.demo import DemoPlan, default_samples_dir
    files = importlib.resources.files("geonav.sample_tiles")
    plan = DemoPlan()
    for rel in (plan.image, plan.labels, plan.profile, plan.exclusion):
        assert (files / rel).is_file(), rel
    assert default_samples_dir() == Path(str(files))


def test_pyproject_license_and_dependencies():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"] == "MIT"  # an SPDX expression (PEP 639), not the deprecated table
    names = {d.split(">")[0].split("<")[0].split("=")[0].split("[")[0].strip().lower() for d in meta["dependencies"]}
    assert {"scipy", "affine", "numpy", "rasterio", "pyproj", "shapely", "numba"} <= names
    assert "scikit-image" not in names and "pytest" not in names  # test-only: the test extra
    assert "scikit-image" in " ".join(meta["optional-dependencies"]["test"])


@pytest.mark.slow
def test_a_built_wheel_carries_the_sample_tiles_and_the_demo_finds_them(tmp_path):
    import shutil
    src = tmp_path / "src"  # build from a clean copy: no build/ or egg-info of the checkout leaks in or is left
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for part in ("geonav", "cli", "sample_tiles"):
        shutil.copytree(ROOT / part, src / part, ignore=skip)
    for part in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / part, src / part)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path / "dist"), str(src)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = (tmp_path / "dist").glob("lrnav_geo-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "geonav/sample_tiles/massachusetts-buildings/22978945_15.tif" in names
    assert "geonav/sample_tiles/demo/mission.toml" in names and "geonav/py.typed" in names
    assert "License-Expression: MIT" in meta
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-compile", "--target", str(target),
                    str(wheel)], check=True, capture_output=True)
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "import geonav; from geonav.pipeline.demo import DemoPlan, default_samples_dir; "
            "p = default_samples_dir(); plan = DemoPlan(); "
            "assert geonav.__file__.startswith(sys.argv[1]) and str(p).startswith(sys.argv[1]), (geonav.__file__, p); "
            "assert all((p / r).is_file() for r in (plan.image, plan.labels, plan.profile, plan.exclusion)); "
            "print(p)")
    res = subprocess.run([sys.executable, "-c", code, str(target)], cwd=tmp_path, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().endswith("geonav/sample_tiles")
