"""Inputs shared by the bad-input corpus and the fault tests, built in code in one folder.

``build_inputs(folder)`` returns ``{name: path}``: a small UTM image (GeoTIFF, and PNG + world file),
polygon labels, a random-weight calibrated model, a mission profile, a synthetic training set, a cost
raster, a probability GeoTIFF and a route made by the real commands, and a set of odd files (not a
raster, truncated, no CRS, all nodata, NaN float, shapefile without .dbf, garbage model/dataset,
binary/ill-shaped/NaN profiles).
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os

import geopandas as gpd
import numpy as np
import rasterio
import shapely
from affine import Affine

from classify_helpers import smooth_image, write_calibrated_model, write_image
from synthetic_training import write_synthetic

ORIGIN = (500000.0, 6000000.0)
RES = 0.8
N = 96


def lonlat(r, c):
    """lon,lat text of pixel (r, c)'s centre."""
    from pyproj import Transformer
    x, y = ORIGIN[0] + (c + 0.5) * RES, ORIGIN[1] - (r + 0.5) * RES
    lon, lat = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True).transform(x, y)
    return f"{lon:.9f},{lat:.9f}"


def polys(n=N):
    x0, y0 = ORIGIN
    s = n * RES
    return [shapely.box(x0 + 0.1 * s, y0 - 0.45 * s, x0 + 0.45 * s, y0 - 0.1 * s),
            shapely.box(x0 + 0.55 * s, y0 - 0.9 * s, x0 + 0.9 * s, y0 - 0.55 * s),
            shapely.box(x0 + 0.1 * s, y0 - 0.9 * s, x0 + 0.45 * s, y0 - 0.55 * s),
            shapely.box(x0 + 0.55 * s, y0 - 0.45 * s, x0 + 0.9 * s, y0 - 0.1 * s)]


def tif(path, data, **kw):
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[None]
    prof = dict(driver="GTiff", height=data.shape[1], width=data.shape[2], count=data.shape[0],
                dtype=data.dtype.name, crs="EPSG:32633", transform=Affine(RES, 0, ORIGIN[0], 0, -RES, ORIGIN[1]))
    prof.update(kw)
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(data)
    return path


def build_inputs(d) -> dict[str, str]:
    """Every input the corpus uses, in folder ``d``; ``{name}`` in a case names one of these."""
    from geonav_cli.main import cli

    img = smooth_image(N, N, seed=1)
    f = {}
    f["img"] = write_image(d / "img.tif", img, res=RES)
    gpd.GeoDataFrame({"cls": [1, 2, 1, 2]}, geometry=polys(), crs="EPSG:32633").to_file(d / "labels.gpkg")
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
    f["cost"] = tif(d / "cost.tif", cost, nodata=-9999.0)
    f["probs01"] = tif(d / "probs01.tif", (cost / 41.0).astype(np.float32))  # looks like probabilities, no tags
    f["route"] = d / "route.geojson"
    args = ["route", str(f["cost"]), "--start", lonlat(3, 3), "--goal", lonlat(90, 90), "-o", str(f["route"])]
    assert run(cli, args)[0] == 0
    args = ["classify", str(f["model"]), str(f["img"]), "-o", str(d / "probs.tif"), "--no-quicklook"]
    assert run(cli, args)[0] == 0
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
    f["nocrs"] = tif(d / "nocrs.tif", img, crs=None)
    f["allnodata"] = tif(d / "allnodata.tif", np.zeros((3, N, N), np.uint8), nodata=0)
    f["nanimg"] = tif(d / "nan.tif", np.full((3, N, N), np.nan, np.float32))
    gpd.GeoDataFrame({"cls": [1, 2, 1, 2]}, geometry=polys(), crs="EPSG:32633").to_file(d / "lines.shp")
    os.remove(d / "lines.dbf")
    f["nodbf"] = d / "lines.shp"
    from classify_helpers import make_bundle
    from geonav.ml.bundle import save_model
    import torch
    nan_bundle = make_bundle(3)
    with torch.no_grad():
        next(nan_bundle.net.parameters()).fill_(float("nan"))  # a diverged training run
    from geonav.core.calibration import Calibration
    grid = np.linspace(-1.7159, 1.7159, 9)
    nan_bundle.calibration = Calibration(grid=grid, table=np.tile(np.linspace(0.02, 0.98, 9), (4, 1)),
                                         prior=np.full(4, 0.25), method="bayes", n_samples=100)
    save_model(d / "diverged.lrnav", nan_bundle)
    f["nan_model"] = d / "diverged.lrnav"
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
    # 12-bit data stored x16 as uint16 (a 0..255 model refuses it without --rescale), a model trained at 2 m
    f["img16"] = tif(d / "img16.tif", img.astype(np.uint16) * 16)
    from geonav.ml.bundle import load_model
    gsd_bundle = load_model(f["model"])
    gsd_bundle.gsd_m = 2.0
    save_model(d / "gsd2m.lrnav", gsd_bundle)
    f["gsd_model"] = d / "gsd2m.lrnav"
    os.symlink(f["img"], d / "img_link.tif")
    f["img_link"] = d / "img_link.tif"
    f = {k: str(v) for k, v in f.items()}
    f["inputs"] = str(d)
    f["inputs_name"] = d.name
    return f


def run(cli, args):
    """Run the CLI in-process; returns ``(exit code, stdout, stderr)``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            cli([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return code, out.getvalue(), err.getvalue()


def hashes(folder):
    """sha256 of every file under ``folder`` (links by target)."""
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


