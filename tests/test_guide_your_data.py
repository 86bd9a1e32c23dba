"""docs/guide-your-data.md runs as pasted, and what it shows is what the commands print and write.

The page's ``<!-- runnable -->`` blocks run in order in one temporary folder (as tests/test_docs.py runs other
pages' examples; that test leaves this page to this one), then the outputs are checked against the figures
the page pastes and against independent readers: the dataset's counts exactly (seeded sampling), the
classifier's balanced accuracy and the route's length within a stated tolerance (floats of another CPU,
bf16 or fp32), the mosaic through rasterio, the route's geometry through pyproj and its cost re-sampled
from cost.vrt along it, against a straight line's. About a minute on two quiet cores.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_docs import runnable_blocks

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "guide-your-data.md"
BUILDINGS = ROOT / "sample_tiles" / "massachusetts-buildings" / "buildings_22978945_15.gpkg"

#: tolerances for figures that depend on the CPU's float arithmetic (bf16 where the CPU has it, else fp32)
ACCURACY_POINTS = 5.0      # balanced accuracy, percentage points
LENGTH_SHARE = 0.10        # route length, share of the pasted length


def _pasted_after(text: str, command: str) -> str:
    """The output block pasted right after the runnable block that runs ``lrnav-geo COMMAND``."""
    m = re.search(rf"lrnav-geo {command} .*?```\n\n```\n(.*?)```", text, flags=re.S)
    assert m, f"{PAGE.name}: no output pasted after the {command} example"
    return m.group(1)


def _waypoints(block: str) -> tuple[tuple[float, float], tuple[float, float]]:
    def xy(flag):
        x, y = re.search(rf"--{flag} ([-\d.]+),([-\d.]+)", block).groups()
        return float(x), float(y)
    return xy("start"), xy("goal")


SRCWIN = re.compile(r"^gdal_translate -q -srcwin +(\d+) +(\d+) +(\d+) +(\d+) +\$T +(\S+)$", flags=re.M)


def _cut_with_rasterio(block: str, work: Path) -> str:
    """Where GDAL's command-line tools are missing: the block without its gdal_translate lines, whose
    cuts (``-srcwin`` of ``$T``) are made here with rasterio instead (the same window, its transform)."""
    import rasterio
    from rasterio.windows import Window

    src_path = work / re.search(r"^T=(\S+)$", block, flags=re.M).group(1)
    cuts = SRCWIN.findall(block)
    assert len(cuts) == 4, block
    rest = SRCWIN.sub("", block)
    subprocess.run(["bash", "-e", "-c", rest], cwd=work, check=True)
    with rasterio.open(src_path) as src:
        for x, y, w, h, out in cuts:
            win = Window(int(x), int(y), int(w), int(h))
            prof = {**src.profile, "width": win.width, "height": win.height, "transform": src.window_transform(win)}
            with rasterio.open(work / out, "w", **prof) as dst:
                dst.write(src.read(window=win))
    return rest


@pytest.fixture(scope="module")
def guide(tmp_path_factory):
    work = tmp_path_factory.mktemp("guide")
    (work / "sample_tiles").symlink_to(ROOT / "sample_tiles")
    (work / ".venv").symlink_to(Path(sys.prefix))
    env = {**os.environ, "LRNAV_PROGRESS": "none"}
    text = PAGE.read_text(encoding="utf-8")
    blocks = runnable_blocks(text)
    outs = {}
    for k, block in enumerate(blocks):
        if k == 0 and shutil.which("gdal_translate") is None:
            _cut_with_rasterio(block, work)
            continue
        out = subprocess.run(["bash", "-e", "-c", block], cwd=work, capture_output=True, text=True, env=env)
        assert out.returncode == 0, f"{PAGE.name} runnable block {k + 1} failed:\n{block}\n{out.stderr[-3000:]}"
        m = re.search(r"lrnav-geo (\w+) ", block)
        if m:
            outs[m.group(1)] = out.stdout
    return work, text, blocks, outs


def test_the_page_runs_every_step(guide):
    _, _, blocks, outs = guide
    assert len(blocks) == 6 and set(outs) == {"dataset", "train", "batch", "route"}


def test_the_training_set_is_the_pasted_one(guide):
    _, text, _, outs = guide
    pasted = _pasted_after(text, "dataset").splitlines()
    printed = outs["dataset"].splitlines()
    # seeded sampling: the counts are the same on any machine (the warning goes to stderr)
    assert printed == [line for line in pasted if not line.startswith("warning:")]


def test_the_model_scores_what_the_page_says(guide):
    work, text, _, outs = guide
    rate = lambda s: float(re.search(r"balanced accuracy: ([\d.]+)%", s).group(1))  # noqa: E731
    assert abs(rate(outs["train"]) - rate(_pasted_after(text, "train"))) <= ACCURACY_POINTS
    assert (work / "out" / "model.lrnav").is_file()


def test_the_folder_is_one_seamless_mosaic(guide):
    import rasterio

    work, text, _, outs = guide
    group = re.compile(r"group g1: 4 tile\(s\), EPSG:26986, .* 1182x901 px mosaic")
    assert group.search(outs["batch"]) and group.search(_pasted_after(text, "batch"))
    batch = work / "out" / "batch"
    with rasterio.open(batch / "cost.vrt") as cost, rasterio.open(batch / "probs.vrt") as probs, \
            rasterio.open(ROOT / "sample_tiles" / "massachusetts-buildings" / "22978945_15.tif") as image:
        assert (cost.width, cost.height) == (image.width, image.height) == (1182, 901)
        assert cost.transform.almost_equals(image.transform) and cost.crs == image.crs
        assert cost.tags()["lrnav_probs"] == "probs.vrt"  # the route's risk report reads the mosaic's probabilities
        assert [d for d in probs.descriptions] == ["building", "other"]
        c = cost.read(1)
    # the reference network needs 14 px (half its 29 px patch) around a pixel: only the mosaic's outer 14 px
    # are NaN; along the seams between the tiles (column 591, row 451) every pixel is classified, from the
    # neighbouring tiles' pixels
    half = 14
    ok = np.isfinite(c)
    assert ok[half:-half, half:-half].all() and not ok[:half].any() and not ok[:, -half:].any()
    assert ok[half:-half, 589:593].all() and ok[449:453, half:-half].all()
    assert np.nanmin(c) >= 1.0  # the profile's c_min
    assert (batch / "cost.png").is_file() and (ROOT / "docs" / "img" / "guide-your-data-cost.png").is_file()


def test_the_route_crosses_the_tiles_at_less_cost_than_a_straight_line(guide):
    import rasterio
    from pyproj import Transformer
    from shapely.geometry import LineString, Point

    work, text, blocks, outs = guide
    length = lambda s: float(re.search(r"^all\s+([\d.,]+)", s, flags=re.M).group(1).replace(",", ""))  # noqa: E731
    pasted = _pasted_after(text, "route")
    assert abs(length(outs["route"]) - length(pasted)) <= LENGTH_SHARE * length(pasted)
    assert "risk: expected metres on each class" in outs["route"] and "risk:" in pasted
    start, goal = _waypoints(next(b for b in blocks if "lrnav-geo route" in b))
    feats = json.loads((work / "out" / "route.geojson").read_text())["features"]
    whole = next(f for f in feats if f["properties"]["leg"] == 0)
    to_tiles = Transformer.from_crs("EPSG:4326", "EPSG:26986", always_xy=True)  # the route file is lon/lat
    line = LineString([to_tiles.transform(*c) for c in whole["geometry"]["coordinates"]])
    assert math.isclose(line.length, whole["properties"]["length_m"], rel_tol=0.01)
    assert Point(line.coords[0]).distance(Point(start)) < 2.0 and Point(line.coords[-1]).distance(Point(goal)) < 2.0

    def cost_along(path: LineString) -> float:  # cost per metre sampled every 0.5 m along the path, times metres
        n = int(path.length / 0.5)
        pts = [path.interpolate((i + 0.5) * path.length / n) for i in range(n)]
        with rasterio.open(work / "out" / "batch" / "cost.vrt") as src:
            v = np.array([s[0] for s in src.sample([(p.x, p.y) for p in pts])], dtype=float)
        return float(v.mean() * path.length)

    route_cost = whole["properties"]["cost"]
    assert math.isclose(cost_along(line), route_cost, rel_tol=0.10)
    assert route_cost < 0.8 * cost_along(LineString([start, goal]))
