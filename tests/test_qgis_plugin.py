"""The QGIS plugin's algorithm definitions, without QGIS: every algorithm defines its parameters, every
option it passes exists in the command it runs, and the export algorithms, run with a stand-in for
``qgis.core`` (tests/qgis_stub.py), write the same bytes as the command line. (tests/test_qgis.py runs the
real plugin inside QGIS where QGIS is installed.)"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import shapely

import qgis_stub
from conftest import ROOT

PLUGIN = ROOT / "qgis_plugin"


def _command_options(alg_name: str) -> set[str]:
    """Every option string of the click command an algorithm runs (export_X: the export group's X)."""
    import importlib

    from geonav_cli.main import COMMANDS
    if alg_name.startswith("export_"):
        from geonav_cli.export import command as group
        cmd = group.commands[alg_name[len("export_"):]]
    else:
        cmd = importlib.import_module(f"geonav_cli.{COMMANDS[alg_name][0]}").command
    return {o for p in cmd.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])}


def test_every_algorithm_defines_its_parameters_and_names_real_options():
    with qgis_stub.installed(PLUGIN) as algorithms:
        names = []
        for cls in algorithms.ALGORITHMS:
            alg = cls()
            alg.initAlgorithm()
            names.append(alg.name())
            assert alg.displayName() and alg.shortHelpString() and alg.group()
            defined = {p.name() for p in alg.parameterDefinitions()}
            assert set(cls.FLAGS.values()) <= defined, (cls.NAME, set(cls.FLAGS.values()) - defined)
            options = _command_options(cls.NAME)
            assert set(cls.FLAGS) <= options, (cls.NAME, set(cls.FLAGS) - options)
        assert len(names) == len(set(names))
        assert {"export_nav2", "export_gpx", "export_kml"} <= set(names)


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture
def plan(tmp_path, make_geotiff):
    """A small cost raster, a route on it and an exclusion zone."""
    from affine import Affine
    from pyproj import CRS

    from geonav import RasterGrid, route_on_array, write_route
    cost = np.full((60, 80), 5.0, np.float32)
    cost[10:25, 30:50] = 60.0
    path = make_geotiff(cost, crs="EPSG:32619", res=1.0, origin=(500000.0, 4000060.0), name="cost.tif")
    grid = RasterGrid(60, 80, Affine(1, 0, 500000.0, 0, -1, 4000060.0), CRS.from_epsg(32619))
    route = route_on_array(cost, grid, [grid.xy(50, 5), grid.xy(40, 40), grid.xy(50, 75)])
    write_route(tmp_path / "route.geojson", route, grid)
    zone = tmp_path / "zone.geojson"
    from pyproj import Transformer
    tr = Transformer.from_crs(32619, 4326, always_xy=True)
    poly = shapely.transform(shapely.box(500010, 4000002, 500020, 4000008),
                             lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
    zone.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": shapely.geometry.mapping(poly)}]}))
    return {"cost": path, "route": tmp_path / "route.geojson", "zone": zone, "dir": tmp_path}


def test_export_algorithms_write_the_bytes_the_command_line_writes(plan, run_cli, monkeypatch):
    from geonav_cli.main import cli

    calls = []

    def run_lrnav(command, args, feedback):  # the real command, in-process, as runner.run_lrnav starts it
        argv = [command] + [str(a) for a in args]
        calls.append(argv)
        try:
            cli(argv)
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise qgis_stub.QgsProcessingException(f"exit {exc.code}") from None
        return []

    d = plan["dir"]
    with qgis_stub.installed(PLUGIN) as algorithms:
        monkeypatch.setattr(algorithms, "run_lrnav", run_lrnav)
        runs = [
            (algorithms.ExportNav2, {"INPUT": plan["cost"], "ROUTE": plan["route"], "EXCLUDE": [plan["zone"]],
                                     "SPACING_M": 3.0, "OCCUPIED_COST": 50.0, "OUTPUT": d / "qgis_nav2"}),
            (algorithms.ExportGpx, {"ROUTE": plan["route"], "OUTPUT": d / "qgis.gpx"}),
            (algorithms.ExportKml, {"ROUTE": plan["route"], "ZONES": [plan["zone"]], "COST": plan["cost"],
                                    "OUTPUT": d / "qgis.kmz"}),
        ]
        for cls, params in runs:
            alg = cls()
            alg.initAlgorithm()
            res = alg.processAlgorithm(params, None, None)
            assert Path(res["OUTPUT"]).exists()
    assert [c[:2] for c in calls] == [["export", "nav2"], ["export", "gpx"], ["export", "kml"]]
    for argv in (["export", "nav2", plan["cost"], "--route", plan["route"], "--exclude", plan["zone"],
                  "--spacing-m", "3", "--occupied-cost", "50", "-o", d / "cli_nav2"],
                 ["export", "gpx", plan["route"], "-o", d / "cli.gpx"],
                 ["export", "kml", plan["route"], "--zones", plan["zone"], "--cost", plan["cost"], "-o", d / "cli.kmz"]):
        code, _, err = run_cli(*argv)
        assert code == 0, err
    for name in ("map.pgm", "map.yaml", "keepout.pgm", "keepout.yaml", "waypoints.yaml"):
        assert _sha(d / "qgis_nav2" / name) == _sha(d / "cli_nav2" / name), name
    assert _sha(d / "qgis.gpx") == _sha(d / "cli.gpx")
    assert _sha(d / "qgis.kmz") != "" and (d / "qgis.kmz").stat().st_size > 0
    import zipfile
    with zipfile.ZipFile(d / "qgis.kmz") as a, zipfile.ZipFile(d / "cli.kmz") as b:
        assert {n: a.read(n) for n in a.namelist()} == {n: b.read(n) for n in b.namelist()}


from test_risk import ma_risk  # noqa: E402,F401 - the fixture: probabilities and a hazard-limited cost raster


def _run_in_process(calls):
    from geonav_cli.main import cli

    def run_lrnav(command, args, feedback):  # the real command, in-process, as runner.run_lrnav starts it
        argv = [command] + [str(a) for a in args]
        calls.append(argv)
        try:
            cli(argv)
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise qgis_stub.QgsProcessingException(f"exit {exc.code}") from None
        return []
    return run_lrnav


def test_route_and_costmap_algorithms_pass_risk_probs_and_risk_points_as_the_command_line(ma_risk, tmp_path, run_cli,
                                                                                          monkeypatch):
    """The Toolbox's risk λ, probabilities and riskiest-spots count reach the commands: the same files as the
    command line with the same options, the risk points returned and their style beside them."""
    import rasterio
    d, ll = ma_risk["dir"], ma_risk["ll"]
    s, g = ll(10, 5), ll(140, 195)
    pts = tmp_path / "points.geojson"
    pts.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"order": i}, "geometry": {"type": "Point", "coordinates": list(p)}}
        for i, p in enumerate((s, g))]}))
    calls, ctx = [], qgis_stub._Context()  # a context without a project: nothing to load
    with qgis_stub.installed(PLUGIN) as algorithms:
        monkeypatch.setattr(algorithms, "run_lrnav", _run_in_process(calls))
        route = algorithms.Route()
        route.initAlgorithm()
        res = route.processAlgorithm({"INPUT": d / "cost.tif", "POINTS": pts, "ORDER_FIELD": "order",
                                      "PROBS": d / "probs.tif", "RISK": 2.0, "RISK_POINTS": 3,
                                      "OUTPUT": tmp_path / "qgis.geojson"}, ctx, None)
        costmap = algorithms.Costmap()
        costmap.initAlgorithm()
        costmap.processAlgorithm({"INPUT": d / "probs.tif", "RISK": 1.5, "OUTPUT": tmp_path / "qgis_cost.tif"},
                                 ctx, None)
        plain = algorithms.Route()
        plain.initAlgorithm()
        res_plain = plain.processAlgorithm({"INPUT": d / "cost.tif", "POINTS": pts, "ORDER_FIELD": "order",
                                            "OUTPUT": tmp_path / "plain.geojson"}, ctx, None)
    route_argv, costmap_argv, plain_argv = calls
    assert route_argv[route_argv.index("--risk") + 1] == "2.0" and route_argv[route_argv.index("--risk-points") + 1] == "3"
    assert route_argv[route_argv.index("--probs") + 1] == str(d / "probs.tif")
    assert costmap_argv[costmap_argv.index("--risk") + 1] == "1.5"
    assert not {"--risk", "--risk-points", "--probs"} & set(plain_argv)  # empty parameters pass nothing
    assert res["RISK_POINTS_OUTPUT"] == str(tmp_path / "qgis_risk.geojson") and res_plain["RISK_POINTS_OUTPUT"] is None
    assert (tmp_path / "qgis_risk.qml").exists()
    code, _, err = run_cli("route", d / "cost.tif", "--points", pts, "--order-field", "order", "--probs", d / "probs.tif", "--risk", "2", "--risk-points", "3",
                           "-o", tmp_path / "cli.geojson")
    assert code == 0, err
    code, _, err = run_cli("costmap", d / "probs.tif", "--risk", "1.5", "-o", tmp_path / "cli_cost.tif")
    assert code == 0, err
    a, b = json.loads((tmp_path / "qgis.geojson").read_text()), json.loads((tmp_path / "cli.geojson").read_text())
    assert a["features"] == b["features"] and a["lrnav"]["risk"] == 2.0 == b["lrnav"]["risk"]
    pa = json.loads((tmp_path / "qgis_risk.geojson").read_text())["features"]
    assert pa == json.loads((tmp_path / "cli_risk.geojson").read_text())["features"] and len(pa) == 3
    # the re-priced route is not the plain one's cost (λ = 2 against the raster's λ = 1)
    assert a["features"][-1]["properties"]["cost"] != json.loads((tmp_path / "plain.geojson").read_text())[
        "features"][-1]["properties"]["cost"]
    with rasterio.open(tmp_path / "qgis_cost.tif") as x, rasterio.open(tmp_path / "cli_cost.tif") as y:
        assert np.array_equal(x.read(), y.read(), equal_nan=True) and x.tags()["lrnav_risk"] == y.tags()["lrnav_risk"]
