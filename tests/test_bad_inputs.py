"""The bad-input corpus: every command, every kind of user mistake, through the real CLI (in-process).

Each case asserts the whole contract of a refusal (README, "Exit status"): exit code 1, exactly one line
on stderr starting with ``error:``, no traceback, no file left in the output folder (no temporaries
either), and every input file byte-for-byte unchanged (hashed before and after). Inputs are built once
per module in code (small rasters, a random-weight model, a synthetic training set, a real route).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from affine import Affine

from classify_helpers import smooth_image, write_calibrated_model, write_image
from synthetic_training import write_synthetic

ORIGIN = (500000.0, 6000000.0)
RES = 0.8
N = 96


def _lonlat(r, c):
    from pyproj import Transformer
    x, y = ORIGIN[0] + (c + 0.5) * RES, ORIGIN[1] - (r + 0.5) * RES
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(x, y)
    return f"{lon:.9f},{lat:.9f}"


def _polys(n=N):
    x0, y0 = ORIGIN
    s = n * RES
    return [shapely.box(x0 + 0.1 * s, y0 - 0.45 * s, x0 + 0.45 * s, y0 - 0.1 * s),
            shapely.box(x0 + 0.55 * s, y0 - 0.9 * s, x0 + 0.9 * s, y0 - 0.55 * s)]


def _tif(path, data, **kw):
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[None]
    prof = dict(driver="GTiff", height=data.shape[1], width=data.shape[2], count=data.shape[0],
                dtype=data.dtype.name, crs="EPSG:32633", transform=Affine(RES, 0, ORIGIN[0], 0, -RES, ORIGIN[1]))
    prof.update(kw)
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(data)
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Every input the cases use, in one folder ``inputs/``; ``{name}`` in a case names one of these."""
    from geonav_cli.main import cli

    d = tmp_path_factory.mktemp("inputs")
    img = smooth_image(N, N, seed=1)
    f = {}
    f["img"] = write_image(d / "img.tif", img, res=RES)
    gpd.GeoDataFrame({"cls": [1, 2]}, geometry=_polys(), crs="EPSG:32633").to_file(d / "labels.gpkg")
    f["labels"] = d / "labels.gpkg"
    # an image as PNG + world file (the case of the issue: classify --cost NAME.tif beside NAME.png)
    with rasterio.open(d / "scene.png", "w", driver="PNG", height=N, width=N, count=3, dtype="uint8") as dst:
        dst.write(img)
    (d / "scene.pgw").write_text(f"{RES}\n0\n0\n{-RES}\n{ORIGIN[0] + RES / 2}\n{ORIGIN[1] - RES / 2}\n")
    f["png"] = d / "scene.png"
    f["model"] = write_calibrated_model(d / "model.lrnav")
    (d / "mission.toml").write_text("[cost]\nc_unknown = 30.0\nc_min = 1.0\n[cost.weights]\n"
                                    "building = 30\nroad = -30\ngrass = -20\ndebris = 20\n")
    f["profile"] = d / "mission.toml"
    f["train"] = write_synthetic(d / "train.npz", 240, "B", seed=0)
    rng = np.random.default_rng(0)
    cost = np.kron(rng.uniform(1, 40, (N // 6, N // 6)), np.ones((6, 6))).astype(np.float32)
    f["cost"] = _tif(d / "cost.tif", cost, nodata=-9999.0)
    f["probs01"] = _tif(d / "probs01.tif", (cost / 41.0).astype(np.float32))  # looks like probabilities, no tags
    f["route"] = d / "route.geojson"
    args = ["route", str(f["cost"]), "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o", str(f["route"])]
    assert _run(cli, args)[0] == 0
    args = ["classify", str(f["model"]), str(f["img"]), "-o", str(d / "probs.tif"), "--no-quicklook"]
    assert _run(cli, args)[0] == 0
    f["probs"] = d / "probs.tif"
    gpd.GeoDataFrame({"order": [1, 2]}, geometry=[shapely.Point(ORIGIN[0] + 3, ORIGIN[1] - 3),
                                                 shapely.Point(ORIGIN[0] + 70, ORIGIN[1] - 70)],
                     crs="EPSG:32633").to_file(d / "points.gpkg")
    f["points"] = d / "points.gpkg"
    gpd.GeoDataFrame({"id": [1]}, geometry=[shapely.box(ORIGIN[0] + 30, ORIGIN[1] - 40, ORIGIN[0] + 40, ORIGIN[1] - 30)],
                     crs="EPSG:32633").to_file(d / "lake.gpkg")
    f["lake"] = d / "lake.gpkg"
    # odd files
    (d / "notes.tif").write_text("this is not a raster\n")
    f["text_tif"] = d / "notes.tif"
    raw = open(f["img"], "rb").read()
    (d / "truncated.tif").write_bytes(raw[: len(raw) // 3])
    f["truncated"] = d / "truncated.tif"
    f["nocrs"] = _tif(d / "nocrs.tif", img, crs=None)
    f["allnodata"] = _tif(d / "allnodata.tif", np.zeros((3, N, N), np.uint8), nodata=0)
    f["nanimg"] = _tif(d / "nan.tif", np.full((3, N, N), np.nan, np.float32))
    gpd.GeoDataFrame({"cls": [1, 2]}, geometry=_polys(), crs="EPSG:32633").to_file(d / "lines.shp")
    os.remove(d / "lines.dbf")
    f["nodbf"] = d / "lines.shp"
    (d / "garbage.lrnav").write_bytes(os.urandom(4096))
    f["garbage_model"] = d / "garbage.lrnav"
    (d / "garbage.npz").write_bytes(b"PK\x03\x04" + os.urandom(2000))
    f["garbage_npz"] = d / "garbage.npz"
    (d / "binary.toml").write_bytes(bytes(range(256)) * 4)
    f["binary_toml"] = d / "binary.toml"
    (d / "shape.toml").write_text("cost = 5\n")
    f["shape_toml"] = d / "shape.toml"
    (d / "nan.toml").write_text("[mobility]\nspeed_m_s = [nan, 1.0, 0.3]\n")
    f["nan_toml"] = d / "nan.toml"
    (d / "inf.toml").write_text("[mobility]\nenergy_kj_per_m = [0.2, inf]\n")
    f["inf_toml"] = d / "inf.toml"
    (d / "unknown.toml").write_text("[mobility]\nbattery = 2\n")
    f["unknown_toml"] = d / "unknown.toml"
    (d / "notroute.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    f["notroute"] = d / "notroute.geojson"
    os.symlink(f["img"], d / "img_link.tif")
    f["img_link"] = d / "img_link.tif"
    f = {k: str(v) for k, v in f.items()}
    f["inputs"] = str(d)
    f["inputs_name"] = d.name
    return f


def _run(cli, args):
    import contextlib
    import io
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            cli([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return code, out.getvalue(), err.getvalue()


def _hashes(folder):
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            p = os.path.join(root, name)
            if os.path.islink(p):
                out[p] = "link:" + os.readlink(p)
            else:
                with open(p, "rb") as fh:
                    out[p] = hashlib.sha256(fh.read()).hexdigest()
    return out


M, IMG, OUT = "{model}", "{img}", "{out}"
NB = ["--class-field", "cls", "--classes", "1=building,2=road"]

#: (id, argv with {input} / {out} placeholders, regex the one-line message must match)
CASES = [
    # --- usage errors (click): one line, exit 1, like every other mistake ---
    ("usage-unknown-command", ["no-such-command"], r"no-such-command"),
    ("usage-rasterize-missing-output", ["rasterize", IMG, "{labels}", *NB], r"-o|--output"),
    ("usage-route-unknown-option", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                    "--no-such"], r"--no-such"),
    ("usage-route-bad-connectivity", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                      "--connectivity", "4"], r"connectivity"),
    ("usage-route-margin-not-number", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson",
                                       "--margin-m", "ten"], r"margin"),
    ("usage-dataset-bad-method", ["dataset", IMG, "{labels}", *NB, "--method", "C", "-o", "{out}/t.npz"], r"method"),
    ("usage-train-epochs-not-int", ["train", "{train}", "-o", "{out}/m.lrnav", "--epochs", "x"], r"epochs"),
    ("usage-classify-missing-image", ["classify", M], r"IMAGE|image"),
    ("usage-estimate-missing-cost", ["estimate", "{route}"], r"COST|cost"),
    ("usage-costmap-bad-compress", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{out}/c.tif",
                                    "--compress", "jpeg"], r"compress"),
    # --- an output that would replace an input (by path, by samefile, by side file) ---
    ("overwrite-classify-o-image", ["classify", M, IMG, "-o", IMG], r"overwrite"),
    ("overwrite-classify-o-model", ["classify", M, IMG, "-o", M], r"overwrite"),
    ("overwrite-classify-cost-quicklook-over-png", ["classify", M, "{png}", "--crs", "EPSG:32633", "-o", "{out}/p.tif",
                                                    "--cost", "{inputs}/scene.tif", "--profile", "{profile}"],
     r"scene\.png"),
    ("overwrite-classify-cost-symlink", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{img_link}",
                                         "--profile", "{profile}"], r"overwrite"),
    ("overwrite-classify-two-outputs", ["classify", M, IMG, "-o", "{out}/a.tif", "--cost", "{out}/a.tif",
                                        "--profile", "{profile}"], r"both name"),
    ("overwrite-rasterize-o-labels", ["rasterize", IMG, "{labels}", *NB, "-o", "{labels}"], r"overwrite"),
    ("overwrite-rasterize-quicklook-image", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}/m.tif",
                                             "--quicklook", IMG], r"overwrite"),
    ("overwrite-rasterize-relative-dotdot", ["rasterize", IMG, "{labels}", *NB, "-o", "{inputs}/../{inputs_name}/img.tif"],
     r"overwrite"),
    ("overwrite-dataset-o-labels", ["dataset", IMG, "{labels}", *NB, "-o", "{labels}"], r"overwrite"),
    ("overwrite-dataset-quicklook-image", ["dataset", IMG, "{labels}", *NB, "-o", "{out}/t.npz",
                                           "--quicklook", IMG], r"overwrite"),
    ("overwrite-train-o-dataset", ["train", "{train}", "-o", "{train}"], r"overwrite"),
    ("overwrite-train-json-dataset", ["train", "{train}", "-o", "{out}/m.lrnav", "--json", "{train}"], r"overwrite"),
    ("overwrite-evaluate-json-model", ["evaluate", M, "{train}", "--json", M], r"overwrite"),
    ("overwrite-calibrate-o-dataset", ["calibrate", M, "{train}", "-o", "{train}"], r"overwrite"),
    ("overwrite-costmap-o-probs", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{probs}"], r"overwrite"),
    ("overwrite-costmap-o-profile", ["costmap", "{probs}", "--profile", "{profile}", "-o", "{profile}"],
     r"overwrite"),
    ("overwrite-route-o-cost", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                "-o", "{cost}"], r"overwrite"),
    ("overwrite-route-gpkg-zone", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--exclude", "{lake}", "-o", "{out}/r.geojson", "--gpkg", "{lake}"], r"overwrite"),
    ("overwrite-route-o-points", ["route", "{cost}", "--points", "{points}", "--order-field", "order",
                                  "-o", "{points}"], r"overwrite"),
    ("overwrite-estimate-o-cost", ["estimate", "{route}", "{cost}", "-o", "{cost}"], r"overwrite"),
    ("overwrite-estimate-o-route", ["estimate", "{route}", "{cost}", "-o", "{route}"], r"overwrite"),
    ("overwrite-estimate-o-profile", ["estimate", "{route}", "{cost}", "--profile", "{profile}", "-o", "{profile}"],
     r"overwrite"),
    # --- output folders ---
    ("folder-missing-rasterize", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}/no/such/m.tif"], r"does not exist"),
    ("folder-missing-classify-cost", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{out}/nope/c.tif",
                                      "--profile", "{profile}"], r"does not exist"),
    ("folder-missing-route-gpkg", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "-o", "{out}/r.geojson", "--gpkg", "{out}/nope/r.gpkg"], r"does not exist"),
    ("folder-missing-estimate", ["estimate", "{route}", "{cost}", "-o", "{out}/nope/r.geojson"], r"does not exist"),
    ("folder-missing-train-json", ["train", "{train}", "-o", "{out}/m.lrnav", "--json", "{out}/nope/r.json"],
     r"does not exist"),
    ("output-is-a-folder", ["rasterize", IMG, "{labels}", *NB, "-o", "{out}"], r"folder|directory"),
    # --- bad values ---
    ("route-margin-nan", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                          "{out}/r.geojson", "--margin-m", "nan"], r"margin"),
    ("route-margin-inf", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                          "{out}/r.geojson", "--margin-m", "inf"], r"margin"),
    ("route-margin-negative", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                               "{out}/r.geojson", "--margin-m", "-5"], r"margin"),
    ("route-start-nan", ["route", "{cost}", "--start", "nan,nan", "--goal", _lonlat(90, 90), "-o", "{out}/r.geojson"],
     r"start"),
    ("route-start-text", ["route", "{cost}", "--start", "abc", "--goal", _lonlat(90, 90), "-o", "{out}/r.geojson"],
     r"start"),
    ("route-start-outside", ["route", "{cost}", "--start", "-20,10", "--goal", _lonlat(90, 90), "-o",
                             "{out}/r.geojson"], r"outside"),
    ("route-raster-coords-without-crs", ["route", "{cost}", "--start", "500002,5999998", "--goal", "500070,5999930",
                                         "-o", "{out}/r.geojson"], r"--crs|crs"),
    ("route-bad-crs", ["route", "{cost}", "--start", "1,1", "--goal", "2,2", "--crs", "EPSG:nonsense", "-o",
                       "{out}/r.geojson"], r"crs"),
    ("route-cost-looks-like-probabilities", ["route", "{probs01}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                             "-o", "{out}/r.geojson"], r"probabilit"),
    ("route-on-probability-geotiff", ["route", "{probs}", "--start", _lonlat(20, 20), "--goal", _lonlat(70, 70), "-o",
                                      "{out}/r.geojson"], r"probability"),
    ("route-profile-nan", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                           "{nan_toml}", "-o", "{out}/r.geojson"], r"speed_m_s"),
    ("route-profile-inf", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                           "{inf_toml}", "-o", "{out}/r.geojson"], r"energy_kj_per_m"),
    ("route-profile-binary", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                              "{binary_toml}", "-o", "{out}/r.geojson"], r"binary|TOML"),
    ("route-profile-wrong-shape", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--profile", "{shape_toml}", "-o", "{out}/r.geojson"], r"table"),
    ("route-profile-unknown-key", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                   "--profile", "{unknown_toml}", "-o", "{out}/r.geojson"], r"battery"),
    ("route-profile-missing", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--profile",
                               "{inputs}/none.toml", "-o", "{out}/r.geojson"], r"no such profile"),
    ("route-points-without-order", ["route", "{cost}", "--points", "{points}", "-o", "{out}/r.geojson"],
     r"order-field|order_field"),
    ("estimate-not-a-route", ["estimate", "{notroute}", "{cost}"], r"route"),
    ("estimate-profile-nan", ["estimate", "{route}", "{cost}", "--profile", "{nan_toml}"], r"speed_m_s"),
    ("costmap-profile-binary", ["costmap", "{probs}", "--profile", "{binary_toml}", "-o", "{out}/c.tif"],
     r"binary|TOML"),
    ("costmap-not-probabilities", ["costmap", "{cost}", "--profile", "{profile}", "-o", "{out}/c.tif"],
     r"probabilit"),
    ("classify-block-zero", ["classify", M, IMG, "-o", "{out}/p.tif", "--block", "0"], r"block"),
    ("classify-threads-zero", ["classify", M, IMG, "-o", "{out}/p.tif", "--threads", "0"], r"threads"),
    ("classify-profile-nan", ["classify", M, IMG, "-o", "{out}/p.tif", "--cost", "{out}/c.tif", "--profile",
                              "{nan_toml}"], r"speed_m_s"),
    ("dataset-count-zero", ["dataset", IMG, "{labels}", *NB, "--count", "0", "-o", "{out}/t.npz"], r"count"),
    ("dataset-patch-even", ["dataset", IMG, "{labels}", *NB, "--patch-px", "4", "-o", "{out}/t.npz"], r"patch"),
    ("dataset-max-nodata-nan", ["dataset", IMG, "{labels}", *NB, "--max-nodata", "nan", "-o", "{out}/t.npz"],
     r"nodata"),
    ("dataset-test-share-nan", ["dataset", IMG, "{labels}", *NB, "--test-share", "nan", "-o", "{out}/t.npz"],
     r"test"),
    ("rasterize-buffer-nan", ["rasterize", IMG, "--label", "building={nodbf}", "--buffer-m", "nan", "-o",
                              "{out}/m.tif"], r"buffer"),
    ("train-epochs-zero", ["train", "{train}", "-o", "{out}/m.lrnav", "--epochs", "0"], r"epochs"),
    ("train-lr-nan", ["train", "{train}", "-o", "{out}/m.lrnav", "--lr", "nan"], r"learning rate|lr"),
    ("train-jitter-inf", ["train", "{train}", "-o", "{out}/m.lrnav", "--jitter", "inf"], r"jitter"),
    # --- bad files ---
    ("rasterize-image-not-raster", ["rasterize", "{text_tif}", "{labels}", *NB, "-o", "{out}/m.tif"], r"notes\.tif"),
    ("rasterize-image-truncated", ["rasterize", "{truncated}", "{labels}", *NB, "-o", "{out}/m.tif"],
     r"truncated\.tif"),
    ("rasterize-image-missing", ["rasterize", "{inputs}/none.tif", "{labels}", *NB, "-o", "{out}/m.tif"],
     r"no such file"),
    ("rasterize-image-no-crs", ["rasterize", "{nocrs}", "{labels}", *NB, "-o", "{out}/m.tif"], r"no CRS|--crs"),
    ("rasterize-labels-not-vector", ["rasterize", IMG, "{text_tif}", *NB, "-o", "{out}/m.tif"], r"notes\.tif"),
    ("rasterize-shapefile-without-dbf", ["rasterize", IMG, "{nodbf}", *NB, "-o", "{out}/m.tif"], r"\.dbf"),
    ("rasterize-all-nodata-image", ["rasterize", "{allnodata}", "{labels}", *NB, "-o", "{out}/m.tif"], r"nodata"),
    ("rasterize-nan-image", ["rasterize", "{nanimg}", "{labels}", *NB, "-o", "{out}/m.tif"], r"nodata|valid"),
    ("dataset-all-nodata-image", ["dataset", "{allnodata}", "{labels}", *NB, "-o", "{out}/t.npz"],
     r"every pixel.*nodata|nodata.*every pixel|all.*nodata"),
    ("dataset-float-image", ["dataset", "{nanimg}", "{labels}", *NB, "-o", "{out}/t.npz"], r"float32"),
    ("classify-model-garbage", ["classify", "{garbage_model}", IMG, "-o", "{out}/p.tif"], r"garbage\.lrnav"),
    ("classify-image-not-raster", ["classify", M, "{text_tif}", "-o", "{out}/p.tif"], r"notes\.tif"),
    ("classify-all-nodata-image", ["classify", M, "{allnodata}", "-o", "{out}/p.tif"], r"nodata|valid"),
    ("train-dataset-garbage", ["train", "{garbage_npz}", "-o", "{out}/m.lrnav"], r"garbage\.npz"),
    ("train-dataset-missing", ["train", "{inputs}/none.npz", "-o", "{out}/m.lrnav"], r"none\.npz"),
    ("evaluate-model-garbage", ["evaluate", "{garbage_model}", "{train}"], r"garbage\.lrnav"),
    ("evaluate-model-dataset-mismatch", ["evaluate", M, "{train}"], r"class|band"),
    ("costmap-probs-not-raster", ["costmap", "{text_tif}", "--profile", "{profile}", "-o", "{out}/c.tif"],
     r"notes\.tif"),
    ("route-cost-not-raster", ["route", "{text_tif}", "--start", "1,1", "--goal", "2,2", "-o", "{out}/r.geojson"],
     r"notes\.tif"),
    ("route-cost-multiband", ["route", IMG, "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "-o",
                              "{out}/r.geojson"], r"band"),
    ("route-zone-not-vector", ["route", "{cost}", "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90), "--exclude",
                               "{text_tif}", "-o", "{out}/r.geojson"], r"notes\.tif"),
    ("estimate-route-missing", ["estimate", "{inputs}/none.geojson", "{cost}"], r"none\.geojson"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_refusal(case, world, tmp_path):
    from geonav_cli.main import cli

    name, argv, pattern = case
    out = tmp_path / "out"
    out.mkdir()
    before = _hashes(world["inputs"])
    args = [a.format(out=out, **world) for a in argv]
    code, stdout, err = _run(cli, args)
    lines = err.strip().splitlines()
    assert code == 1, (name, code, err)
    assert "Traceback" not in err and "internal error" not in err, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    import re
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert sorted(os.listdir(out)) == [], os.listdir(out)   # nothing written, no temporary left
    assert _hashes(world["inputs"]) == before                # inputs untouched, nothing added beside them


# --- odd inputs that are accepted, sensibly ----------------------------------------------------------
def test_float_image_with_nan_and_no_nodata_tag_is_masked(world, tmp_path, caplog):
    from geonav_cli.main import cli

    img = smooth_image(N, N, seed=2).astype(np.float32)
    img[:, :20, :] = np.nan  # the top 20 rows are holes, with no nodata tag to say so
    src = _tif(tmp_path / "holes.tif", img)
    out = tmp_path / "m.tif"
    with caplog.at_level("WARNING"):
        code, _, err = _run(cli, ["rasterize", src, world["labels"], *NB, "-o", out])
    assert code == 0, err
    with rasterio.open(out) as ds:
        m = ds.read()
    assert np.all(m[:, :20, :] == 255) and np.all(m[:, 20:, :] != 255)  # NaN = nodata, the rest burned
    notes = [r for r in caplog.records if "NaN" in r.getMessage()]
    assert len(notes) == 1 and "treated as nodata" in notes[0].getMessage()  # said once


def test_margin_larger_than_the_raster_is_computed_in_bounded_memory(world, tmp_path):
    import tracemalloc

    from geonav_cli.main import cli

    out = tmp_path / "r.geojson"
    tracemalloc.start()
    try:
        code, _, err = _run(cli, ["route", world["cost"], "--start", _lonlat(3, 3), "--goal", _lonlat(90, 90),
                                  "--exclude", world["lake"], "--margin-m", "100000", "-o", out])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 0, err
    assert peak < 600 * 2 ** 20  # a square mask of the margin's size would be 250000² pixels (58 GiB)
    fc = json.loads(out.read_text())
    assert fc["lrnav"]["margin_m"] == 100000.0
