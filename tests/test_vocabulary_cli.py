"""One name, one meaning (docs/vocabulary.md) through the CLI: each renamed option works under its new name,
its old spelling works for one release and says so once, the two disagreeing are refused, and
``route --model`` can give a CRS to an image that has none (``--image-crs``)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from pyproj import Transformer
from rasterio.windows import Window as RioWindow

from conftest import MA_IMAGE, MA_LABELS, SAMPLES

PROFILE = SAMPLES / "demo" / "mission.toml"
UTM = "EPSG:32633"
ORIGIN = (500000.0, 6000000.0)


def _note(err: str, old: str, new: str) -> int:
    return err.count(f"note: {old} is now {new}")


def _one_line(code, err):
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def cost_tif(make_geotiff):
    rng = np.random.default_rng(0)
    c = np.kron(rng.uniform(1, 40, (21, 21)), np.ones((6, 6)))[:120, :120].astype(np.float32)
    return make_geotiff(c, name="cost.tif")


def _xy(r, c):
    return ORIGIN[0] + c + 0.5, ORIGIN[1] - r - 0.5


def _route(path):
    feats = json.loads(path.read_text())["features"]
    whole = next(f for f in feats if f["properties"]["leg"] == 0)
    return whole["geometry"]["coordinates"], whole["properties"]["cost"]


def test_route_waypoints_crs_and_its_old_spelling(cost_tif, run_cli, tmp_path):
    (sx, sy), (gx, gy) = _xy(5, 5), _xy(110, 100)
    pts = ["--start", f"{sx},{sy}", "--goal", f"{gx},{gy}"]
    code, out, err = run_cli("route", cost_tif, "--waypoints-crs", UTM, *pts, "-o", tmp_path / "new.geojson")
    assert code == 0, err
    assert "note:" not in err
    code, out, err = run_cli("route", cost_tif, "--crs", UTM, *pts, "-o", tmp_path / "old.geojson")
    assert code == 0, err
    assert _note(err, "--crs", "--waypoints-crs") == 1
    assert _route(tmp_path / "old.geojson") == _route(tmp_path / "new.geojson")
    # lon/lat by default: the same points converted by pyproj give the same route
    to_ll = Transformer.from_crs(UTM, "EPSG:4326", always_xy=True)
    (slon, slat), (glon, glat) = to_ll.transform(sx, sy), to_ll.transform(gx, gy)
    code, out, err = run_cli("route", cost_tif, "--start", f"{slon:.10f},{slat:.10f}", "--goal",
                             f"{glon:.10f},{glat:.10f}", "-o", tmp_path / "ll.geojson")
    assert code == 0, err
    assert _route(tmp_path / "ll.geojson")[1] == pytest.approx(_route(tmp_path / "new.geojson")[1], rel=1e-6)
    # both spellings with different values: refused, nothing written
    code, out, err = run_cli("route", cost_tif, "--crs", UTM, "--waypoints-crs", "EPSG:4326", *pts,
                             "-o", tmp_path / "x.geojson")
    line = _one_line(code, err)
    assert "--crs EPSG:32633 and --waypoints-crs EPSG:4326 disagree" in line and not (tmp_path / "x.geojson").exists()
    # raster coordinates typed without a CRS: the message names the new option
    code, out, err = run_cli("route", cost_tif, *pts, "-o", tmp_path / "y.geojson")
    line = _one_line(code, err)
    assert "--waypoints-crs" in line and "--crs" not in line.replace("--waypoints-crs", "")


def test_image_crs_only_with_model(cost_tif, run_cli, tmp_path):
    code, out, err = run_cli("route", cost_tif, "--image-crs", UTM, "--start", "1,1", "--goal", "2,2",
                             "-o", tmp_path / "r.geojson")
    assert "--image-crs" in _one_line(code, err) and "--model" in err


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    """A 256 x 256 crop of the Massachusetts tile with its CRS, the same pixels without one, and a model."""
    from classify_helpers import make_bundle
    from geonav.core.calibration import Calibration
    from geonav.ml.bundle import save_model

    d = tmp_path_factory.mktemp("nocrs")
    win = RioWindow(300, 200, 256, 256)
    with rasterio.open(MA_IMAGE) as ds:
        prof, data, tr, crs = ds.profile, ds.read(window=win), ds.window_transform(win), ds.crs
    prof.update(width=256, height=256, transform=tr)
    paths = {}
    for name, c in (("with", crs), ("without", None)):
        p = d / f"{name}.tif"
        with rasterio.open(p, "w", **{**prof, "crs": c}) as dst:
            dst.write(data)
        paths[name] = p
    with rasterio.open(paths["without"]) as ds:
        assert ds.crs is None and ds.transform == tr
    b = make_bundle(3, classes=("building", "other"))
    g = np.linspace(-1.7159, 1.7159, 9)
    b.calibration = Calibration(grid=g, table=np.stack([np.linspace(0.02, 0.97, 9), np.linspace(0.04, 0.95, 9)]),
                                prior=np.full(2, 0.5), exclusive=True)
    save_model(d / "m.lrnav", b)
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    ll = lambda r, c: to_ll.transform(tr.c + (c + 0.5) * tr.a, tr.f + (r + 0.5) * tr.e)  # noqa: E731
    return dict(model=d / "m.lrnav", crs=f"EPSG:{crs.to_epsg()}", ll=ll, **paths)


def test_route_model_gives_the_image_a_crs(crops, run_cli, tmp_path):
    s, g = crops["ll"](20, 20), crops["ll"](230, 235)
    args = ["--model", crops["model"], "--profile", PROFILE, "--precision", "fp32", "--start", f"{s[0]},{s[1]}",
            "--goal", f"{g[0]},{g[1]}"]
    code, out, err = run_cli("route", *args, "--image", crops["without"], "-o", tmp_path / "none.geojson")
    line = _one_line(code, err)
    assert "without.tif has no CRS" in line and "--image-crs EPSG:xxxx" in line, line
    assert not (tmp_path / "none.geojson").exists()
    code, out, err = run_cli("route", *args, "--image", crops["without"], "--image-crs", "nonsense",
                             "-o", tmp_path / "bad.geojson")
    assert "--image-crs 'nonsense'" in _one_line(code, err)
    code, out, err = run_cli("route", *args, "--image", crops["without"], "--image-crs", crops["crs"],
                             "-o", tmp_path / "given.geojson")
    assert code == 0, err
    code, out, err = run_cli("route", *args, "--image", crops["with"], "-o", tmp_path / "own.geojson")
    assert code == 0, err
    assert _route(tmp_path / "given.geojson") == _route(tmp_path / "own.geojson")


DATASET = ["--class-field", "class", "--classes", "1=building", "--background", "other", "--method", "B",
           "--count", "400", "--split", "blocks:64", "--seed", "0", "--no-quicklook"]


def test_dataset_extra_image_and_its_old_spelling(make_geotiff, run_cli, tmp_path):
    with rasterio.open(MA_IMAGE) as ds:
        prof = ds.profile
        for name, win in (("a", RioWindow(0, 0, 300, 300)), ("b", RioWindow(600, 450, 300, 300))):
            with rasterio.open(tmp_path / f"{name}.tif", "w", **{**prof, "width": 300, "height": 300,
                                                                  "transform": ds.window_transform(win)}) as dst:
                dst.write(ds.read(window=win))
    a, b = tmp_path / "a.tif", tmp_path / "b.tif"
    code, out, err = run_cli("dataset", a, MA_LABELS, "--extra-image", b, *DATASET, "-o", tmp_path / "new.npz")
    assert code == 0, err
    assert "2 image(s)" in out and "note:" not in err
    code, out, err = run_cli("dataset", a, MA_LABELS, "--image", b, *DATASET, "-o", tmp_path / "old.npz")
    assert code == 0, err
    assert _note(err, "--image", "--extra-image") == 1
    assert (tmp_path / "old.npz").read_bytes() == (tmp_path / "new.npz").read_bytes()  # same seed, same bytes
    code, out, err = run_cli("dataset", a, MA_LABELS, "--image", b, "--extra-image", a, *DATASET,
                             "-o", tmp_path / "x.npz")
    assert "disagree; give --extra-image only" in _one_line(code, err) and not (tmp_path / "x.npz").exists()


SIM = ["--class-field", "class", "--classes", "1=building", "--background", "other", "--profile", PROFILE,
       "--start", "229118.8,894540.3", "--goal", "229318.8,894470.3"]


@pytest.mark.parametrize("spelling", ["--window-margin-m", "--margin-m"])
def test_simulate_window_margin_and_its_old_spelling(spelling, run_cli, tmp_path):
    # a negative margin is refused before anything runs: the message names the new option either way
    code, out, err = run_cli("simulate", "m.lrnav", MA_IMAGE, MA_LABELS, *SIM, "--waypoints-crs", "EPSG:26986",
                             spelling, "-5", "-o", tmp_path / "sim")
    lines = err.strip().splitlines()
    notes = [x for x in lines if x.startswith("note:")]
    assert code == 1 and lines[-1].startswith("error: --window-margin-m -5") and "Traceback" not in err, err
    assert len(notes) == (1 if spelling == "--margin-m" else 0)
    assert not (tmp_path / "sim").exists()


def test_simulate_waypoints_crs_old_spelling_said_once(run_cli, tmp_path):
    code, out, err = run_cli("simulate", "m.lrnav", MA_IMAGE, MA_LABELS, *SIM, "--crs", "EPSG:26986",
                             "--waypoints-crs", "EPSG:4326", "-o", tmp_path / "sim")
    assert code == 1 and _note(err, "--crs", "--waypoints-crs") == 0  # refused before the note: they disagree
    assert "--crs EPSG:26986 and --waypoints-crs EPSG:4326 disagree" in err
    code, out, err = run_cli("simulate", "m.lrnav", MA_IMAGE, MA_LABELS, *SIM, "--crs", "EPSG:26986",
                             "--window-margin-m", "-1", "-o", tmp_path / "sim")
    assert code == 1 and _note(err, "--crs", "--waypoints-crs") == 1 and "--window-margin-m -1" in err


def test_export_nav2_map_crs_and_its_old_spelling(cost_tif, run_cli, tmp_path):
    code, out, err = run_cli("export", "nav2", cost_tif, "--map-crs", "EPSG:4326", "-o", tmp_path / "a")
    line = _one_line(code, err)
    assert line.startswith("error: --map-crs 'EPSG:4326' is geographic") and "metres" in line
    code, out, err = run_cli("export", "nav2", cost_tif, "--crs", "EPSG:4326", "-o", tmp_path / "b")
    assert _note(err, "--crs", "--map-crs") == 1 and "error: --map-crs 'EPSG:4326' is geographic" in err
    code, out, err = run_cli("export", "nav2", cost_tif, "--crs", "utm", "-o", tmp_path / "c")
    assert code == 0, err
    code, out, err = run_cli("export", "nav2", cost_tif, "--map-crs", "utm", "-o", tmp_path / "d")
    assert code == 0, err
    assert json.loads((tmp_path / "c" / "frame.json").read_text()) == json.loads((tmp_path / "d" / "frame.json").read_text())


def test_rasterize_writes_its_quicklook_by_default_as_every_command(run_cli, tmp_path):
    from PIL import Image

    code, out, err = run_cli("rasterize", MA_IMAGE, "--label", f"building={MA_LABELS}", "-o", tmp_path / "m.tif")
    assert code == 0, err
    with Image.open(tmp_path / "m.png") as im:
        assert im.format == "PNG"
    assert f"quicklook: {tmp_path / 'm.png'}" in out
    code, out, err = run_cli("rasterize", MA_IMAGE, "--label", f"building={MA_LABELS}", "-o", tmp_path / "n.tif",
                             "--no-quicklook")
    assert code == 0, err
    assert not (tmp_path / "n.png").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["m.png", "m.tif", "n.tif"]


def test_simulate_names_image_crs_for_an_image_without_one(crops, run_cli, tmp_path):
    code, out, err = run_cli("simulate", crops["model"], crops["without"], MA_LABELS, *SIM, "--waypoints-crs",
                             "EPSG:26986", "-o", tmp_path / "sim")
    line = _one_line(code, err)
    assert "without.tif has no CRS; pass --image-crs EPSG:xxxx" in line, line
    assert not (tmp_path / "sim").exists()
