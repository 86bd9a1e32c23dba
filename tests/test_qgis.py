"""lrnav-geo's outputs as QGIS sees them, and the QGIS Processing plugin, run headless.

QGIS's Python bindings belong to the SYSTEM Python (``/usr/bin/python3``, Debian's ``python3-qgis``),
not to this venv, so each check runs a script of ``tests/qgis_scripts/`` in a subprocess with that
interpreter; the script writes a JSON report of what QGIS sees, and the tests here assert on it.
Without QGIS every test here is skipped with the reason (``make qgis-test`` installs QGIS and runs
them; with ``LRNAV_REQUIRE_QGIS=1`` a missing QGIS fails instead of skipping).

The outputs are made once per module on a 320x320 crop of the Massachusetts sample tile with a
small random-weight model: masks (rasterize), probabilities and cost (classify), a route through a
via point (route, GeoJSON and GeoPackage).
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from classify_helpers import write_calibrated_model
from conftest import MA_IMAGE, MA_LABELS, ROOT, SAMPLES

QGIS_PYTHON = os.environ.get("LRNAV_QGIS_PYTHON", "/usr/bin/python3")
SCRIPTS = Path(__file__).resolve().parent / "qgis_scripts"
PROFILE = SAMPLES / "demo" / "mission.toml"
#: the crop: (col_off, row_off, width, height) in the Massachusetts tile's pixels
CROP = (400, 300, 320, 320)
#: waypoints in the crop's CRS (EPSG:26986): start, via, goal, all inside the valid cost area
START, VIA, GOAL = (229457.9, 894531.1), (229677.9, 894511.1), (229697.9, 894291.1)


@functools.lru_cache(maxsize=1)
def qgis_missing() -> str | None:
    """Why QGIS cannot be used here, or ``None`` when it can."""
    if not os.path.exists(QGIS_PYTHON):
        return f"{QGIS_PYTHON} (the Python with QGIS's bindings) not found; install QGIS: make qgis-test"
    try:
        r = subprocess.run([QGIS_PYTHON, "-c", "from qgis.core import Qgis; print(Qgis.version())"],
                           capture_output=True, text=True, timeout=120, env=_qgis_env())
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"QGIS's Python {QGIS_PYTHON} did not start: {exc}"
    if r.returncode != 0:
        return (f"QGIS's Python bindings are not importable by {QGIS_PYTHON} "
                f"(apt-get install qgis python3-qgis, or make qgis-test): {r.stderr.strip().splitlines()[-1:]}")
    return None


@pytest.fixture(scope="module", autouse=True)
def _need_qgis():
    reason = qgis_missing()
    if reason:
        if os.environ.get("LRNAV_REQUIRE_QGIS") == "1":
            pytest.fail(f"LRNAV_REQUIRE_QGIS=1 but {reason}")
        pytest.skip(reason)


def lrnav_executable() -> str:
    exe = Path(sys.executable).with_name("lrnav-geo")
    if exe.exists():
        return str(exe)
    found = shutil.which("lrnav-geo")
    if not found:
        pytest.fail("the lrnav-geo console script is not installed next to this Python nor on the PATH")
    return found


def _qgis_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(QT_QPA_PLATFORM="offscreen", PYTHONDONTWRITEBYTECODE="1", **extra)
    env.setdefault("XDG_RUNTIME_DIR", "/tmp")
    return env


def run_qgis_script(name: str, args: dict, work: Path, **env) -> dict:
    """Run ``tests/qgis_scripts/<name>`` with QGIS's Python; return its JSON report."""
    args_file, report_file = work / f"{name}.args.json", work / f"{name}.report.json"
    args_file.write_text(json.dumps(args, default=str))
    r = subprocess.run([QGIS_PYTHON, str(SCRIPTS / name), str(args_file), str(report_file)],
                       capture_output=True, text=True, timeout=900, cwd=str(SCRIPTS), env=_qgis_env(**env))
    if not report_file.exists():
        pytest.fail(f"{name} wrote no report (exit {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    report = json.loads(report_file.read_text())
    if "script_error" in report:
        pytest.fail(f"{name} failed:\n{report['script_error']}\n{r.stderr[-3000:]}")
    return report


def cli(*args) -> None:
    """Run ``lrnav-geo ARGS`` in-process (the real console entry) and insist on success."""
    from geonav_cli.main import cli as entry
    try:
        entry([str(a) for a in args])
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise AssertionError(f"lrnav-geo {' '.join(map(str, args))} exited {exc.code}") from None


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict:
    """Every output type, made once by the CLI on the crop."""
    work = tmp_path_factory.mktemp("qgis_outputs")
    crop = work / "crop.tif"
    with rasterio.open(MA_IMAGE) as src:
        win = Window(*CROP)
        prof = src.profile
        prof.update(width=CROP[2], height=CROP[3], transform=src.window_transform(win))
        data = src.read(window=win)
    with rasterio.open(crop, "w", **prof) as dst:
        dst.write(data)
    model = write_calibrated_model(work / "model.lrnav")
    f = {k: work / v for k, v in dict(masks="masks.tif", probs="probs.tif", cost="cost.tif",
                                      route="route.geojson", gpkg="route.gpkg").items()}
    cli("rasterize", crop, MA_LABELS, "--class-field", "class", "--classes", "1=building", "-o", f["masks"])
    cli("classify", model, crop, "-o", f["probs"], "--cost", f["cost"])
    cli("route", f["cost"], "--start", "%r,%r" % START, "--via", "%r,%r" % VIA, "--goal", "%r,%r" % GOAL,
        "--waypoints-crs", "EPSG:26986", "--profile", PROFILE, "-o", f["route"], "--gpkg", f["gpkg"])
    if has_batch():  # the crop cut into two tiles, classified by the batch runner into VRT mosaics
        tiles = []
        for i, col in enumerate((0, CROP[2] // 2)):
            win = Window(col, 0, CROP[2] // 2, CROP[3])
            with rasterio.open(crop) as src:
                prof = src.profile
                prof.update(width=win.width, height=win.height, transform=src.window_transform(win))
                part = src.read(window=win)
            tiles.append(work / f"tile{i}.tif")
            with rasterio.open(tiles[-1], "w", **prof) as dst:
                dst.write(part)
        cli("batch", model, *tiles, "-o", work / "batch", "--workers", "1", "--no-quicklook")
        f.update(batch_probs=work / "batch" / "probs.vrt", batch_cost=work / "batch" / "cost.vrt",
                 batch_index=work / "batch" / "tiles.gpkg")
    return {"work": work, "crop": crop, "model": model, **f}


def has_batch() -> bool:
    from geonav_cli.main import COMMANDS
    return "batch" in COMMANDS


@pytest.fixture(scope="module")
def seen(outputs) -> dict:
    """What QGIS reports about every output, and a render of cost + route."""
    o = outputs
    rasters = {"probs": o["probs"], "cost": o["cost"], "masks": o["masks"]}
    if "batch_cost" in o:
        rasters.update(batch_probs=o["batch_probs"], batch_cost=o["batch_cost"])
    vectors = {"route": o["route"], "gpkg": o["gpkg"]}
    if o.get("batch_index") is not None and Path(o["batch_index"]).exists():
        vectors["batch_index"] = o["batch_index"]
    args = {"profile": str(o["work"] / "profile"), "rasters": rasters, "vectors": vectors,
            "render": {"cost": o["cost"], "route": o["route"], "png": o["work"] / "render.png", "width_px": 600}}
    return run_qgis_script("inspect_outputs.py", args, o["work"])


def test_probability_and_cost_cogs_open_with_crs_bands_nodata_and_overviews(seen, outputs):
    for key, names in (("probs", ["building", "road", "grass", "debris"]), ("cost", ["cost_per_m"])):
        r = seen["rasters"][key]
        assert r["valid"], r
        assert r["crs"] == "EPSG:26986"
        assert (r["width"], r["height"]) == (320, 320)
        # QGIS shows each band's description: "Band 1: building"
        assert r["band_descriptions"] == [f"Band {i}: {n}" for i, n in enumerate(names, 1)]
        assert all(r["has_nodata"]) and all(np.isnan(v) for v in r["nodata"]), r["nodata"]  # NaN nodata
        assert r["has_pyramids"], r["pyramids"]  # internal overviews found by QGIS
        assert any(p["exists"] for p in r["pyramids"])
    with rasterio.open(outputs["cost"]) as ds:
        cost = ds.read(1, masked=True)
    stats = seen["rasters"]["cost"]["stats_band1"]
    assert stats["min"] == pytest.approx(float(cost.min()), rel=1e-5)
    assert stats["max"] == pytest.approx(float(cost.max()), rel=1e-5)


def test_cost_style_is_applied_as_a_black_to_white_pseudocolour_ramp(seen, outputs):
    r = seen["rasters"]["cost"]
    assert r["renderer"] == "singlebandpseudocolor"  # cost.qml beside cost.tif was loaded
    assert r["source_ramp"] == {"type": "gradient", "color1": "#000000", "color2": "#ffffff"}
    items = r["ramp_items"]
    assert items[0]["color"] == "#000000" and items[-1]["color"] == "#ffffff"
    assert r["ramp_type"] == 0  # QgsColorRampShader.Interpolated
    with rasterio.open(outputs["cost"]) as ds:
        cost = ds.read(1, masked=True)
    assert items[0]["value"] == pytest.approx(float(cost.min()), rel=1e-4)
    assert items[-1]["value"] == pytest.approx(float(cost.max()), rel=1e-4)
    assert "cheap" in items[0]["label"] and "expensive" in items[-1]["label"]
    # the other rasters have no .qml: QGIS picks its own renderer
    assert seen["rasters"]["probs"]["renderer"] != "singlebandpseudocolor"


def test_masks_open_with_class_band_names_and_nodata(seen):
    r = seen["rasters"]["masks"]
    assert r["valid"] and r["crs"] == "EPSG:26986" and (r["width"], r["height"]) == (320, 320)
    assert r["band_descriptions"] == ["Band 1: building", "Band 2: labelled"]
    assert r["nodata"] == [255.0, 255.0]
    assert r["has_pyramids"]
    assert r["stats_band1"]["min"] == 0 and r["stats_band1"]["max"] == 1


def test_batch_vrt_mosaics_open_seamless_and_styled(seen, outputs):
    if "batch_cost" not in outputs:
        pytest.skip("this build has no 'lrnav-geo batch' command (issue 10)")
    probs, cost = seen["rasters"]["batch_probs"], seen["rasters"]["batch_cost"]
    for r in (probs, cost):
        assert r["valid"] and r["crs"] == "EPSG:26986" and (r["width"], r["height"]) == (320, 320)
    assert cost["renderer"] == "singlebandpseudocolor"  # cost.qml beside cost.vrt
    assert cost["source_ramp"]["color1"] == "#000000" and cost["source_ramp"]["color2"] == "#ffffff"
    assert probs["band_descriptions"] == seen["rasters"]["probs"]["band_descriptions"]
    # the mosaic of two tiles holds what one classify of the whole crop holds
    with rasterio.open(outputs["batch_cost"]) as a, rasterio.open(outputs["cost"]) as b:
        np.testing.assert_array_equal(a.read(1), b.read(1))


def test_batch_tile_index_opens_with_footprints_status_and_crs(seen, outputs):
    if "batch_index" not in seen["vectors"]:
        pytest.skip("this build writes no tiles.gpkg (issue 25)")
    v = seen["vectors"]["batch_index"]
    assert v["valid"] and v["crs"] == "EPSG:26986" and v["feature_count"] == 2
    assert v["geometry_type"].startswith("Polygon")
    for want in ("location", "name", "status", "seconds", "error", "probs", "cost"):
        assert want in v["fields"]
    assert [a["status"] for a in v["attributes"]] == ["ok", "ok"]
    assert sorted(a["name"] for a in v["attributes"]) == ["tile0", "tile1"]
    for a, verts in zip(v["attributes"], v["vertices"]):  # each footprint is its tile's bounds
        with rasterio.open(a["location"]) as ds:
            x0, y0, x1, y1 = ds.bounds
        xs, ys = [p[0] for p in verts], [p[1] for p in verts]
        assert (min(xs), min(ys), max(xs), max(ys)) == pytest.approx((x0, y0, x1, y1), abs=1e-6)


def test_route_geojson_and_geopackage_open_with_features_attributes_and_crs(seen, outputs):
    fc = json.loads(Path(outputs["route"]).read_text())
    props = [ft["properties"] for ft in fc["features"]]
    gj, gp = seen["vectors"]["route"], seen["vectors"]["gpkg"]
    assert gj["valid"] and gp["valid"]
    assert gj["crs"] == "EPSG:4326"  # RFC 7946
    assert gp["crs"] == "EPSG:26986"  # the raster's CRS
    for v in (gj, gp):
        assert v["feature_count"] == 3  # two legs and the whole route
        assert v["geometry_type"].startswith("LineString")
        for want in ("length_m", "cost", "time_s", "energy_kj", "share_low_confidence", "share_high_cost"):
            assert want in v["fields"]
        names = [a["name"] for a in v["attributes"]]
        assert names == [p["name"] for p in props]
        for a, p in zip(v["attributes"], props):
            assert a["length_m"] == pytest.approx(p["length_m"]) and a["cost"] == pytest.approx(p["cost"])
    # QGIS reads the GeoJSON vertices exactly as written
    whole = fc["features"][-1]["geometry"]["coordinates"]
    np.testing.assert_allclose(gj["vertices"][-1], whole, atol=1e-9)
    # the GeoPackage's vertices are the same line in EPSG:26986
    from pyproj import Transformer
    x, y = Transformer.from_crs("EPSG:4326", "EPSG:26986", always_xy=True).transform(*np.array(whole).T)
    np.testing.assert_allclose(gp["vertices"][-1], np.c_[x, y], atol=0.01)


def _route_pixels(render: dict, route_path) -> np.ndarray:
    """The whole route's vertices as (col, row) pixel positions in the rendered PNG, densified."""
    from pyproj import Transformer
    coords = np.array(json.loads(Path(route_path).read_text())["features"][-1]["geometry"]["coordinates"])
    x, y = Transformer.from_crs("EPSG:4326", render["crs"], always_xy=True).transform(coords[:, 0], coords[:, 1])
    x0, y0, x1, y1 = render["visible_extent"]
    col = (x - x0) / (x1 - x0) * render["width"]
    row = (y1 - y) / (y1 - y0) * render["height"]
    t = np.linspace(0, 1, 4)[:-1]  # densify between vertices
    col = np.concatenate([col[:-1, None] + t * np.diff(col)[:, None], col[-1:, None]], axis=None)
    row = np.concatenate([row[:-1, None] + t * np.diff(row)[:, None], row[-1:, None]], axis=None)
    return np.c_[col, row]


def test_qgis_render_shows_the_route_where_the_geojson_says_over_the_styled_cost(seen, outputs):
    from PIL import Image
    from scipy import ndimage

    rnd = seen["render"]
    assert rnd["saved"] and rnd["cost_renderer"] == "singlebandpseudocolor" and rnd["route_features"] == 1
    img = np.asarray(Image.open(outputs["work"] / "render.png").convert("RGB")).astype(int)
    assert img.shape[:2] == (rnd["height"], rnd["width"])
    red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
    pts = _route_pixels(rnd, outputs["route"])
    near = np.zeros(red.shape, bool)
    rr = np.clip(np.rint(pts[:, 1]).astype(int), 0, red.shape[0] - 1)
    cc = np.clip(np.rint(pts[:, 0]).astype(int), 0, red.shape[1] - 1)
    near[rr, cc] = True
    dist_to_route = ndimage.distance_transform_edt(~near)
    dist_to_red = ndimage.distance_transform_edt(~red)
    # every point of the route has red within 2 px; red pixels lie within 4 px of the route
    assert np.percentile(dist_to_red[rr, cc], 99) <= 2.0, np.percentile(dist_to_red[rr, cc], [50, 99])
    assert red.sum() > 100 and (dist_to_route[red] > 4).mean() < 0.01

    # away from the route, the grey of each pixel follows the cost raster (black cheap .. white expensive)
    with rasterio.open(outputs["cost"]) as ds:
        cost = ds.read(1)
    h, w = rnd["height"], rnd["width"]
    rows = (np.arange(h) + 0.5) * cost.shape[0] / h
    cols = (np.arange(w) + 0.5) * cost.shape[1] / w
    sample = cost[rows.astype(int)[:, None], cols.astype(int)[None, :]]
    grey = img.mean(axis=2)
    use = np.isfinite(sample) & (dist_to_route > 6)
    use[::1, :] &= (np.add.outer(np.arange(h), np.arange(w)) % 7 == 0)  # a thinned grid is plenty
    from scipy.stats import spearmanr
    rho = spearmanr(sample[use], grey[use]).statistic
    assert rho > 0.95, rho
    # nodata (the 14-px edge band) is transparent: the white background shows through
    edge = ~np.isfinite(sample) & (dist_to_route > 6)
    assert edge.any() and (grey[edge] > 250).mean() > 0.99


@pytest.fixture(scope="module")
def plugin_run(outputs, tmp_path_factory) -> dict:
    """The plugin ZIP (as ``make qgis-plugin`` builds it) installed into a fresh profile and run."""
    work = tmp_path_factory.mktemp("qgis_plugin")
    sys.path.insert(0, str(ROOT / "qgis_plugin"))
    try:
        from package import package
    finally:
        sys.path.pop(0)
    zip_path = package(str(work / "dist" / "lrnav_geo_qgis.zip"))
    nocrs = work / "nocrs.tif"
    with rasterio.open(outputs["crop"]) as src:
        prof = src.profile
        prof.pop("crs")
        data = src.read()
    with rasterio.open(nocrs, "w", **prof) as dst:
        dst.write(data)
    out = work / "out"
    for sub in ("", "bad", "cancel"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    args = {"zip": zip_path, "profile": str(work / "profile"), "out": str(out), "crop": outputs["crop"],
            "nocrs": str(nocrs), "model": outputs["model"], "profile_toml": PROFILE,
            "start": START, "via": VIA, "goal": GOAL}
    report = run_qgis_script("run_plugin.py", args, work, LRNAV_GEO=lrnav_executable())
    report["out"], report["work"], report["nocrs"] = out, work, nocrs
    return report


def test_plugin_zip_installs_into_a_fresh_profile_and_lists_its_algorithms(plugin_run):
    r = plugin_run
    assert r["settings_dir"].rstrip("/").startswith(str(r["work"] / "profile"))
    assert r["available"] and r["loaded"] and r["started"]
    assert r["module_file"].startswith(str(r["work"] / "profile" / "python" / "plugins" / "lrnav_geo"))
    assert r["metadata_version"] == "0.1.0"
    assert r["provider"] == "lrnav-geo"
    want = {f"lrnavgeo:{n}" for n in ("rasterize", "dataset", "train", "classify", "costmap", "route", "estimate",
                                      "export_nav2", "export_gpx", "export_kml")}
    assert want <= set(r["algorithms"])
    assert {"START", "VIA", "GOAL"} <= set(r["point_params"])  # points picked on the map


def test_plugin_classify_and_route_write_the_same_files_as_the_cli(plugin_run, outputs):
    out = plugin_run["out"]
    for name in ("probs.tif", "cost.tif", "cost.qml", "cost.png", "route.geojson"):
        assert sha256(out / name) == sha256(outputs["work"] / name), name
    # a GeoPackage records its write time, so compare what it holds
    import geopandas as gpd
    a, b = gpd.read_file(out / "route.gpkg"), gpd.read_file(outputs["gpkg"])
    assert a.crs == b.crs and list(a.columns) == list(b.columns)
    assert a.drop(columns="geometry").equals(b.drop(columns="geometry"))
    assert all(ga.equals_exact(gb, 0) for ga, gb in zip(a.geometry, b.geometry))
    # the route's totals come back as algorithm outputs
    whole = json.loads((out / "route.geojson").read_text())["features"][-1]["properties"]
    res = plugin_run["route"]["results"]
    assert res["LENGTH_M"] == pytest.approx(whole["length_m"]) and res["ENERGY_KJ"] == pytest.approx(whole["energy_kj"])
    assert res["BATTERY_OK"] is True


def test_plugin_reports_progress_and_loads_outputs_with_their_styles(plugin_run):
    c = plugin_run["classify"]
    assert c["progress"] and max(c["progress"]) == pytest.approx(100.0)
    assert any("classify" in t for t in c["texts"])
    assert any(kind == "command" and "--progress json classify" in text for kind, text in c["log"])
    layers = {lay["name"]: lay for lay in plugin_run["layers"]}
    cost = layers["cost per metre"]
    assert cost["valid"] and cost["renderer"] == "singlebandpseudocolor" and cost["ramp"] == ["#000000", "#ffffff"]
    assert layers["probabilities"]["valid"]
    route = layers["route"]
    assert route["valid"] and route["renderer"] == "singleSymbol" and route["color"] == "#e61e1e"


def test_plugin_route_risk_options_reach_the_command_and_load_the_riskiest_spots_styled(plugin_run):
    """Risk λ and riskiest spots from the Toolbox: the route is re-priced (its GeoJSON records λ), the
    spots file is returned, written with its style, and loaded with that style (graduated circles)."""
    out = plugin_run["out"]
    r = plugin_run["route_risk"]
    assert any(kind == "command" and "--risk 0.5" in text and "--risk-points 2" in text for kind, text in r["log"])
    fc = json.loads((out / "risky.geojson").read_text())
    assert fc["lrnav"]["risk"] == 0.5 and "hazard_p_max" in fc["features"][-1]["properties"]
    spots = out / "risky_risk.geojson"
    assert r["results"]["RISK_POINTS_OUTPUT"] == str(spots) and (out / "risky_risk.qml").exists()
    assert 1 <= len(json.loads(spots.read_text())["features"]) <= 2
    layer = {lay["name"]: lay for lay in plugin_run["layers"]}["riskiest spots"]
    assert layer["valid"] and layer["renderer"] != "singleSymbol"  # the .qml's renderer, not QGIS's default


def test_bad_input_from_the_toolbox_reaches_the_log_as_the_cli_one_line_message(plugin_run, outputs, run_cli):
    def cli_error(*args) -> str:
        code, _, err = run_cli(*args)
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1 and lines[0].startswith("error: "), (code, lines)
        return lines[0][len("error: "):]

    out = plugin_run["out"]
    nocrs_msg = cli_error("classify", outputs["model"], plugin_run["nocrs"], "-o", out / "bad" / "cli.tif")
    outside_msg = cli_error("route", out / "cost.tif", "--start", "0.0,0.0", "--goal", "%r,%r" % GOAL,
                            "--waypoints-crs", "EPSG:26986", "-o", out / "bad" / "cli.geojson")
    assert "CRS" in nocrs_msg and "outside" in outside_msg
    for key, msg in (("bad_nocrs", nocrs_msg), ("bad_outside", outside_msg)):
        r = plugin_run[key]
        assert r["params_ok"], r["params_msg"]
        assert r["ok"] is False
        assert msg in r["errors"], (r["errors"], msg)  # the CLI's line, as it is
        text = "\n".join(t for _, t in r["log"]) + "\n".join(r["errors"])
        assert "Traceback" not in text and "File \"" not in text
    assert plugin_run["raised"] == nocrs_msg
    # the option the message names is translated into the Toolbox parameter, on a line of its own
    assert ["info", "in the Toolbox, --crs is the parameter 'CRS to assume for an image without one'"] \
        in plugin_run["bad_nocrs"]["log"]
    assert sorted(os.listdir(out / "bad")) == []  # nothing written by the failed runs


def test_cancelling_in_the_toolbox_stops_the_command_and_leaves_no_output(plugin_run):
    r = plugin_run["cancelled"]
    assert r["ok"] is False and any("cancelled" in e for e in r["errors"])
    assert plugin_run["cancel_dir"] == []


def test_qgis_process_runs_the_route_algorithm_headless_with_the_same_result(plugin_run, outputs):
    """``qgis_process run lrnavgeo:route`` (Debian: ``qgis_process.bin``) with the plugin enabled in a profile."""
    import zipfile
    exe = shutil.which("qgis_process.bin") or shutil.which("qgis_process")
    if exe is None:
        pytest.skip("qgis_process is not installed (Debian: package qgis)")
    root = plugin_run["work"] / "qgis_process_root"
    profile = root / "profiles" / "default"
    with zipfile.ZipFile(plugin_run["work"] / "dist" / "lrnav_geo_qgis.zip") as zf:
        zf.extractall(profile / "python" / "plugins")
    (profile / "QGIS").mkdir(parents=True)
    (profile / "QGIS" / "QGIS3.ini").write_text("[PythonPlugins]\nlrnav_geo=true\n")
    out = plugin_run["work"] / "qgis_process_route.geojson"
    pt = lambda xy: "%r,%r [EPSG:26986]" % xy  # noqa: E731
    r = subprocess.run([exe, "run", "lrnavgeo:route", "--json", "--", f"INPUT={outputs['cost']}",
                        f"START={pt(START)}", f"VIA={pt(VIA)}", f"GOAL={pt(GOAL)}", f"PROFILE={PROFILE}",
                        f"OUTPUT={out}"], capture_output=True, text=True, timeout=600,
                       env=_qgis_env(QGIS_CUSTOM_CONFIG_PATH=str(root), LRNAV_GEO=lrnav_executable()))
    assert r.returncode == 0, r.stderr[-3000:]
    results = json.loads(r.stdout)["results"]
    assert results["OUTPUT"] == str(out) and results["BATTERY_OK"] is True
    assert sha256(out) == sha256(outputs["route"])
