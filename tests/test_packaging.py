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


# `make venv` installs torch's CPU build from PyTorch's CPU index and falls back to the plain requirement where that
# index cannot be reached. The recipe runs here for real under make, with a stand-in Python that records each call and
# whose pip fails for the CPU index when told to (as it does on a machine that reaches only its configured registries).
_FAKE_PYTHON = r"""#!/bin/sh
echo "$*" >> "$FAKE_LOG"
if [ "$1" = "-m" ] && [ "$2" = "venv" ]; then mkdir -p "$3/bin" && cp "$0" "$3/bin/python"; exit 0; fi
case "$*" in *--index-url*) [ -n "$FAKE_INDEX_FAILS" ] && exit 1;; esac
exit 0
"""


def _make_venv(tmp_path, *make_args, index_fails=False):
    import os
    import shutil
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    fake = tmp_path / "fakepython"
    fake.write_text(_FAKE_PYTHON)
    fake.chmod(0o755)
    log = tmp_path / "calls.log"
    env = {**os.environ, "FAKE_LOG": str(log), "FAKE_INDEX_FAILS": "1" if index_fails else ""}
    out = subprocess.run(["make", "-s", "-C", str(ROOT), "venv", f"PYTHON={fake}", f"VENV={tmp_path / 'venv'}",
                          *make_args], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    pip = [line for line in log.read_text().splitlines() if "torch==" in line]
    return out.stdout, pip


def test_make_venv_installs_torch_from_the_cpu_index(tmp_path):
    stdout, pip = _make_venv(tmp_path)
    assert pip == ["-m pip install -q --retries 1 --timeout 30 --index-url https://download.pytorch.org/whl/cpu "
                   "torch==2.13.0"]
    assert "cannot be reached" not in stdout


def test_make_venv_falls_back_to_the_plain_requirement_when_the_cpu_index_fails(tmp_path):
    stdout, pip = _make_venv(tmp_path, "TORCH_INDEX=http://127.0.0.1:9/whl/cpu", index_fails=True)
    assert pip == ["-m pip install -q --retries 1 --timeout 30 --index-url http://127.0.0.1:9/whl/cpu torch==2.13.0",
                   "-m pip install -q torch==2.13.0"]
    assert "note: http://127.0.0.1:9/whl/cpu cannot be reached" in stdout
    assert (tmp_path / "venv" / ".installed").is_file()  # the rest of the set-up went on


def test_make_venv_with_an_empty_torch_index_installs_the_plain_requirement(tmp_path):
    stdout, pip = _make_venv(tmp_path, "TORCH_INDEX=")
    assert pip == ["-m pip install -q torch==2.13.0"]
    assert "note:" not in stdout
