"""``lrnav-geo simulate`` on the Massachusetts sample tile; its summary recomputed independently."""
from __future__ import annotations

import contextlib
import csv
import io
import json

import geopandas as gpd
import numpy as np
import pytest
import rasterio
from pyproj import Transformer
from rasterio.features import rasterize
from skimage.graph import MCP_Geometric

from cycle_helpers import write_ma_model
from conftest import MA_IMAGE, MA_LABELS

PROFILE = """[cost]
c_unknown = 30.0
c_min = 1.0
[cost.weights]
building = 30.0
other = -20.0
"""
START, GOAL = (229118.8, 894540.3), (229318.8, 894470.3)  # EPSG:26986, across a street of houses
TRUTH = ("--class-field", "class", "--classes", "1=building", "--background", "other")
FAST = ("--epochs", "1", "--patterns-per-class", "60", "--per-class", "40", "--cycle-m", "90", "--device", "cpu")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from geonav_cli.main import cli
    d = tmp_path_factory.mktemp("sim")
    model = write_ma_model(d / "ma.lrnav")
    (d / "mission.toml").write_text(PROFILE)
    out = d / "out"
    args = ["simulate", model, MA_IMAGE, MA_LABELS, *TRUTH, "--profile", d / "mission.toml", "--waypoints-crs", "EPSG:26986",
            "--start", "{},{}".format(*START), "--goal", "{},{}".format(*GOAL), *FAST, "-o", out]
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            cli([str(a) for a in args])
    except SystemExit as exc:
        assert not exc.code, exc
    (d / "stdout.txt").write_text(printed.getvalue())
    return d, out


def test_simulate_tables_follow_the_one_number_format(sim):
    from table_format import NUM, PCT, table
    text = (sim[0] / "stdout.txt").read_text()
    drives = table(text, ["drive", "true cost", "regret", "hazard px", "length m", "reached"])
    assert [r[0] for r in drives] == ["update", "perceive_only", "static", "oracle"]
    for r in drives:
        assert NUM[1].match(r[1]) and PCT.match(r[2]) and NUM[0].match(r[3]) and NUM[1].match(r[4]), r
    cycles = table(text, ["cycle", "distance m", "true cost", "replan s", "blocks", "rate before", "rate after"])
    assert cycles
    for r in cycles:
        assert NUM[1].match(r[1]) and NUM[1].match(r[2]) and NUM[1].match(r[3]) and NUM[0].match(r[4]), r
        assert all(c == "-" or PCT.match(c) for c in r[5:]), r


def _truth_cost():
    with rasterio.open(MA_IMAGE) as ds:
        tr, shape, crs = ds.transform, ds.shape, ds.crs
    g = gpd.read_file(MA_LABELS).to_crs(crs)
    building = rasterize([(geom, 1) for geom in g.geometry[g["class"] == 1]], out_shape=shape, transform=tr) == 1
    return np.where(building, 60.0, 10.0), building, tr, crs  # weights on the truth: 30 + 30, 30 - 20


def _cells(feature, tr, crs):
    lon, lat = np.array(feature["geometry"]["coordinates"]).T
    x, y = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon, lat)
    rows, cols = rasterio.transform.rowcol(tr, x, y)
    return np.array(rows), np.array(cols)


def _path_cost(cost, rows, cols):
    d = np.hypot(np.diff(rows), np.diff(cols))
    return float(np.sum(d * (cost[rows[:-1], cols[:-1]] + cost[rows[1:], cols[1:]]) / 2))


def test_simulate_reaches_goal_and_summary_recomputes(sim):
    d, out = sim
    s = json.loads((out / "summary.json").read_text())
    assert s["reached_goal"] is True and s["cycles"] >= 2
    cost, building, tr, crs = _truth_cost()
    start = rasterio.transform.rowcol(tr, *START)
    goal = rasterio.transform.rowcol(tr, *GOAL)
    mcp = MCP_Geometric(cost, fully_connected=True)
    cum, _ = mcp.find_costs([start], [goal])
    opt = float(cum[goal])
    assert s["optimal_true_cost"] == pytest.approx(opt, rel=1e-3)  # 1 m pixels; ground metres may differ by 1e-4
    fc = json.loads((out / "track.geojson").read_text())
    tracks = {f["properties"]["mode"]: _cells(f, tr, crs) for f in fc["features"]}
    assert set(tracks) == {"update", "perceive_only", "static", "oracle"}
    for mode, (rows, cols) in tracks.items():
        assert (rows[0], cols[0]) == start and (rows[-1], cols[-1]) == goal, mode
        assert np.all(np.maximum(abs(np.diff(rows)), abs(np.diff(cols))) <= 1)  # a drivable 8-connected track
        tc = _path_cost(cost, rows, cols)
        assert s["true_cost"][mode] == pytest.approx(tc, rel=1e-3), mode
        assert s["regret"][mode] == pytest.approx((tc - opt) / opt, abs=2e-3), mode
        cells = np.unique(np.stack([rows, cols], 1), axis=0)
        assert s["hazard_pixels"][mode] == int(building[cells[:, 0], cells[:, 1]].sum()), mode
    assert s["regret"]["oracle"] == pytest.approx(0.0, abs=1e-9)
    assert s["hazard_steps_on_perceived_ground"]["update"] == 0  # never drives into a hazard it has seen
    with open(out / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == s["cycles"] and float(rows[-1]["distance_m"]) == pytest.approx(s["length_m"]["update"], rel=1e-6)
    assert float(rows[-1]["true_cost_so_far"]) == pytest.approx(s["true_cost"]["update"], rel=1e-9)
    assert all(float(r["replan_s"]) >= 0 for r in rows) and int(rows[0]["blocks_reclassified"]) >= 1
    assert (out / "mission.png").stat().st_size > 10_000
    from geonav.io.memoryfile import load_memory
    from geonav.ml.bundle import load_model
    from geonav.pipeline.update import bundle_fingerprint_for_memory
    m = load_memory(out / "memory.npz", fingerprint=bundle_fingerprint_for_memory(load_model(out / "model_final.lrnav")))
    assert m.counts()["building"]["short"] > 0 and m.counts()["other"]["short"] > 0


def test_simulate_refuses_truth_classes_the_model_lacks_and_bad_points(run_cli, sim, tmp_path):
    d, _ = sim
    base = ["simulate", d / "ma.lrnav", MA_IMAGE, MA_LABELS, "--class-field", "class", "--profile", d / "mission.toml",
            "--waypoints-crs", "EPSG:26986", *FAST, "-o", tmp_path / "o"]
    code, _, err = run_cli(*base, "--classes", "1=roof", "--background", "other",
                           "--start", "{},{}".format(*START), "--goal", "{},{}".format(*GOAL))
    assert code == 1 and "'roof'" in err and "Traceback" not in err
    code, _, err = run_cli(*base, "--classes", "1=building", "--background", "other",
                           "--start", "1,2", "--goal", "{},{}".format(*GOAL))
    assert code == 1 and "start" in err and "outside" in err
