"""``lrnav-geo export nav2 | gpx | kml`` end to end on the demo's outputs, read back by independent readers:
the map_server rules from their documentation (tests/nav2_reader.py), GDAL's GPX and KML drivers, GDAL's
rasterize (all_touched) for the zones, pyproj for the frame; and every refusal through the CLI."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import zipfile
from pathlib import Path

import numpy as np
import pyogrio
import pytest
import rasterio
import rasterio.features
import shapely
import yaml
from pyproj import CRS, Transformer
from shapely.geometry import shape

from nav2_reader import load_map

#: the demo's occupied cost: the default profile's high_cost_per_m
HIGH_COST = 45.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> dict:
    """The demo pipeline's cost.tif and route.geojson (small settings), and its exclusion zone."""
    from geonav.pipeline.demo import DemoPlan, default_samples_dir, run_demo
    plan = dataclasses.replace(DemoPlan(), epochs=1, minutes=0.2)
    out = tmp_path_factory.mktemp("export_demo")
    res = run_demo(out, plan=plan, device="cpu")
    # The context network classifies every pixel (no nodata border as the 29-px network left): a nodata strip
    # along the north edge, away from the route, stands for one so that "nodata is unknown" is exercised.
    import rasterio
    with rasterio.open(res.files["cost"], "r+", IGNORE_COG_LAYOUT_BREAK="YES") as ds:
        assert np.isnan(ds.nodata)
        strip = ds.read(1, window=((0, 6), (0, ds.width)))
        strip[:] = np.nan
        ds.write(strip, 1, window=((0, 6), (0, ds.width)))
    return {"dir": out, "cost": Path(res.files["cost"]), "route": Path(res.files["route"]),
            "zone": default_samples_dir() / plan.exclusion, "profile": default_samples_dir() / plan.profile}


def _one_line_error(run_cli, *args) -> str:
    code, out, err = run_cli(*args)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("error: "), (code, out, err)
    return lines[0]


def _route_lonlat(path) -> np.ndarray:
    fc = json.loads(Path(path).read_text())
    return np.array(fc["features"][-1]["geometry"]["coordinates"], dtype=float)


def _zone_pixels(zone_path, cost_path) -> np.ndarray:
    """Pixels of the cost raster an exclusion zone touches, by GDAL (rasterize, all_touched)."""
    fc = json.loads(Path(zone_path).read_text())
    with rasterio.open(cost_path) as ds:
        tr = Transformer.from_crs(4326, ds.crs.to_wkt(), always_xy=True)
        geoms = [shapely.transform(shape(f["geometry"]), lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
                 for f in fc["features"]]
        return rasterio.features.rasterize(geoms, out_shape=(ds.height, ds.width), transform=ds.transform,
                                           all_touched=True, dtype="uint8").astype(bool)


def _frame_points(frame: dict, lon, lat):
    """lon/lat -> map frame (x, y) through frame.json: the CRS, then minus the origin."""
    X, Y = Transformer.from_crs(4326, CRS.from_user_input(frame["crs_wkt"]), always_xy=True).transform(lon, lat)
    return np.asarray(X) - frame["origin_x"], np.asarray(Y) - frame["origin_y"]


def _to_lonlat(frame: dict, x, y):
    X, Y = np.asarray(x) + frame["origin_x"], np.asarray(y) + frame["origin_y"]
    return Transformer.from_crs(CRS.from_user_input(frame["crs_wkt"]), 4326, always_xy=True).transform(X, Y)


def test_nav2_map_of_the_demo_reads_back_by_the_map_server_rules(demo, run_cli, tmp_path):
    out = tmp_path / "nav2"
    code, stdout, err = run_cli("export", "nav2", demo["cost"], "--route", demo["route"], "--exclude", demo["zone"],
                                "--spacing-m", "4", "-o", out)
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["frame.json", "keepout.pgm", "keepout.yaml", "map.pgm", "map.yaml",
                                       "waypoints.yaml"]
    assert "no resampling" in stdout and "EPSG:26986" in stdout
    m = load_map(out / "map.yaml")
    frame = json.loads((out / "frame.json").read_text())
    with rasterio.open(demo["cost"]) as ds:
        cost = ds.read(1).astype(np.float64)
        bounds, res = ds.bounds, ds.res
    # the map is the cost raster pixel for pixel: same size, cell size, origin at its lower-left corner
    assert (m.height, m.width) == cost.shape and m.resolution == res[0] and m.origin == (0.0, 0.0, 0.0)
    assert frame["crs"] == "EPSG:26986" and (frame["origin_x"], frame["origin_y"]) == (bounds.left, bounds.bottom)
    assert m.yaml["mode"] == "trinary" and m.yaml["negate"] == 0
    # image row 0 is the north row: map row j (from the bottom) is cost row H - 1 - j
    grid_cost = cost[::-1]
    zone = _zone_pixels(demo["zone"], demo["cost"])[::-1]
    from scipy import ndimage
    near_zone = ndimage.binary_dilation(zone, iterations=1)
    want = np.where(np.isnan(grid_cost), -1, np.where(grid_cost >= HIGH_COST, 100, 0))
    assert np.isnan(cost).any() and zone.any()
    np.testing.assert_array_equal(m.data[~near_zone], want[~near_zone])
    assert (m.data[zone] == 100).all()  # every pixel the zone touches is occupied
    # a threshold the demo's costs cross (its 90th percentile): cost >= it occupied, below free
    q = float(np.nanpercentile(cost, 90))
    code, _, err = run_cli("export", "nav2", demo["cost"], "--occupied-cost", repr(q), "-o", tmp_path / "q")
    assert code == 0, err
    mq = load_map(tmp_path / "q" / "map.yaml")
    want_q = np.where(np.isnan(grid_cost), -1, np.where(grid_cost >= q, 100, 0))
    np.testing.assert_array_equal(mq.data, want_q)
    assert {-1, 0, 100} == set(np.unique(mq.data))
    # the keepout mask: the zone occupied, everything else "no information"
    k = load_map(out / "keepout.yaml")
    assert (k.height, k.width, k.resolution, k.origin) == (m.height, m.width, m.resolution, m.origin)
    assert (k.data[zone] == 100).all() and set(np.unique(k.data[~near_zone])) == {-1}
    assert set(np.unique(k.data)) == {-1, 100}

    # every route vertex lies on a free cell
    lonlat = _route_lonlat(demo["route"])
    x, y = _frame_points(frame, lonlat[:, 0], lonlat[:, 1])
    assert (m.value_at(x, y) == 0).all()
    n_vertices = sum(len(f["geometry"]["coordinates"]) for f in json.loads(demo["route"].read_text())["features"][:-1])
    assert f"route vertices on free cells: {n_vertices} of {n_vertices}" in stdout

    # the poses, turned back into lon/lat through frame.json, lie within half a pixel of the route
    wp = yaml.safe_load((out / "waypoints.yaml").read_text())
    assert wp["frame_id"] == "map" and wp["path"]["spacing_m"] == 4.0
    poses = np.array(wp["path"]["poses"], dtype=float)
    lon, lat = _to_lonlat(frame, poses[:, 0], poses[:, 1])
    to_crs = Transformer.from_crs(4326, 26986, always_xy=True)
    line = shapely.linestrings(np.column_stack(to_crs.transform(lonlat[:, 0], lonlat[:, 1])))
    d = shapely.distance(line, shapely.points(np.column_stack(to_crs.transform(lon, lat))))
    assert d.max() <= res[0] / 2, d.max()
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert steps.max() <= 4.0 + 2e-4 and len(poses) >= line.length / 4.0  # positions are rounded to 0.1 mm
    # waypoints: the RViz panel's keys, quaternion w first, on the route's start, via and goal vertices
    legs = [np.array(f["geometry"]["coordinates"]) for f in json.loads(demo["route"].read_text())["features"][:-1]]
    ends = [legs[0][0]] + [lg[-1] for lg in legs]
    names = [v["name"] for v in wp["waypoints"].values()]
    assert list(wp["waypoints"]) == ["waypoint0", "waypoint1", "waypoint2"] and names == ["start", "via 1", "goal"]
    for (k, v), end in zip(wp["waypoints"].items(), ends):
        ex, ey = _frame_points(frame, end[0], end[1])
        assert v["pose"][0] == pytest.approx(float(ex), abs=1e-3) and v["pose"][1] == pytest.approx(float(ey), abs=1e-3)
        w, qx, qy, qz = v["orientation"]
        assert qx == qy == 0 and w == pytest.approx(math.cos(v["yaw"] / 2), abs=1e-8)
        assert qz == pytest.approx(math.sin(v["yaw"] / 2), abs=1e-8)
    # a pose faces the next one (yaw counter-clockwise from east)
    d = np.diff(poses[:, :2], axis=0)
    np.testing.assert_allclose(poses[:-1, 2], np.arctan2(d[:, 1], d[:, 0]), atol=1e-4)  # from 0.1 mm positions


def test_nav2_scale_mode_grades_costs_and_marks_nodata_transparent(demo, run_cli, tmp_path):
    out = tmp_path / "scale"
    code, stdout, err = run_cli("export", "nav2", demo["cost"], "--mode", "scale", "--profile", demo["profile"],
                                "-o", out)
    assert code == 0, err
    assert (out / "map.png").exists() and not (out / "map.pgm").exists()
    m = load_map(out / "map.yaml")
    with rasterio.open(demo["cost"]) as ds:
        c = ds.read(1).astype(np.float64)[::-1]
    # the demo profile: the cheapest ground costs c_unknown + min(w) = 30 - 25 = 5 per metre
    lo, hi = 5.0, HIGH_COST
    want = np.where(np.isnan(c), -1, np.where(c >= hi, 100, np.where(c < lo, 0,
                    np.clip(np.rint(100 * (c - lo) / (hi - lo)), 0, 98))))
    np.testing.assert_array_equal(m.data, want)
    assert 99 not in m.data and (m.data == -1).any() and ((m.data > 0) & (m.data < 100)).any()


def test_nav2_of_a_lonlat_cost_map_is_reprojected_to_utm_and_said_once(run_cli, tmp_path, make_geotiff):
    """A cost map in lon/lat: the map is in the UTM zone of its centre, conservative (any occupied pixel under a
    cell makes it occupied); the route and the zone land where they should."""
    from rasterio.warp import Resampling, reproject, transform_bounds
    h, w = 240, 320
    cost = np.full((h, w), 5.0, np.float32)
    cost[20:60, 200:300] = 80.0                     # a building, far from the route
    cost[:, :4] = np.nan                            # a nodata strip on the west edge
    utm = rasterio.transform.Affine(0.5, 0, 327000.0, 0, -0.5, 4685000.0)
    west, south, east, north = transform_bounds("EPSG:32619", "EPSG:4326", 327000.0, 4685000.0 - h * 0.5,
                                                327000.0 + w * 0.5, 4685000.0)
    ll_t = rasterio.transform.Affine(6e-6, 0, west, 0, -4.5e-6, north)
    ll = np.full((int((north - south) / 4.5e-6) + 1, int((east - west) / 6e-6) + 1), np.nan, np.float32)
    reproject(cost, ll, src_transform=utm, src_crs="EPSG:32619", dst_transform=ll_t, dst_crs="EPSG:4326",
              src_nodata=np.nan, dst_nodata=np.nan, resampling=Resampling.nearest)
    path = make_geotiff(ll, crs="EPSG:4326", transform=ll_t, nodata=float("nan"), name="cost_ll.tif")
    with rasterio.open(path) as ds:
        valid = np.isfinite(ds.read(1))
        rows, cols = np.nonzero(valid)
        r_mid = int(np.median(rows))
        lon0, lat0 = (float(v) for v in ds.xy(r_mid + 60, int(cols.min()) + 20))
        lon1, lat1 = (float(v) for v in ds.xy(r_mid + 60, int(cols.max()) - 20))
    zone = tmp_path / "zone.geojson"
    zlon, zlat = ds.xy(r_mid - 10, int(np.median(cols)) - 60)
    poly = shapely.box(zlon - 1e-4, zlat - 6e-5, zlon + 1e-4, zlat + 6e-5)
    zone.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": shapely.geometry.mapping(poly)}]}))
    route = tmp_path / "route.geojson"
    code, _, err = run_cli("route", path, "--start", f"{lon0!r},{lat0!r}", "--goal", f"{lon1!r},{lat1!r}",
                           "--exclude", zone, "-o", route)
    assert code == 0, err
    out = tmp_path / "nav2"
    code, stdout, err = run_cli("export", "nav2", path, "--route", route, "--exclude", zone, "-o", out)
    assert code == 0, err
    notes = [ln for ln in stdout.splitlines() if ln.startswith("note:")]
    assert len(notes) == 1 and "lon/lat" in notes[0] and "EPSG:32619" in notes[0], stdout
    frame = json.loads((out / "frame.json").read_text())
    m = load_map(out / "map.yaml")
    assert frame["crs"] == "EPSG:32619" and frame["source"]["resampled"] is True
    assert m.resolution == pytest.approx(6e-6 * 111320 * math.cos(math.radians(42.3)), rel=0.01)
    with rasterio.open(path) as ds:
        data = ds.read(1)
        r, c = np.nonzero(np.isfinite(data))
        lon, lat = ds.xy(r, c)
        touched = _zone_pixels(zone, path)
        zr, zc = np.nonzero(touched)
        zlon, zlat = ds.xy(zr, zc)
    # every valid pixel of the lon/lat raster lies inside the map; zone pixels and high cost are occupied
    x, y = _frame_points(frame, np.asarray(lon), np.asarray(lat))
    v = m.value_at(x, y)
    expensive = data[r, c] >= HIGH_COST
    assert expensive.any() and (v[expensive] == 100).all()
    zx, zy = _frame_points(frame, np.asarray(zlon), np.asarray(zlat))
    assert (m.value_at(zx, zy) == 100).all()
    k = load_map(out / "keepout.yaml")
    assert (k.value_at(zx, zy) == 100).all()
    # the route lies on free cells; its poses come back within half a cell of it
    lonlat = _route_lonlat(route)
    rx, ry = _frame_points(frame, lonlat[:, 0], lonlat[:, 1])
    assert (m.value_at(rx, ry) == 0).all()
    poses = np.array(yaml.safe_load((out / "waypoints.yaml").read_text())["path"]["poses"])
    plon, plat = _to_lonlat(frame, poses[:, 0], poses[:, 1])
    px, py = _frame_points(frame, plon, plat)
    d = shapely.distance(shapely.linestrings(np.column_stack([rx, ry])), shapely.points(np.column_stack([px, py])))
    assert d.max() <= m.resolution / 2


def test_route_in_another_crs_than_the_cost_map_is_reprojected_and_said_once(demo, run_cli, tmp_path):
    """A route saved by QGIS in EPSG:2249 (Massachusetts state plane, US feet, old-style crs member)."""
    fc = json.loads(demo["route"].read_text())
    tr = Transformer.from_crs(4326, 2249, always_xy=True)
    for f in fc["features"]:
        xy = np.array(f["geometry"]["coordinates"])
        f["geometry"]["coordinates"] = np.column_stack(tr.transform(xy[:, 0], xy[:, 1])).tolist()
    fc["crs"] = {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::2249"}}
    fc.pop("lrnav", None)
    feet = tmp_path / "route_ft.geojson"
    feet.write_text(json.dumps(fc))
    code, stdout, err = run_cli("export", "nav2", demo["cost"], "--route", feet, "-o", tmp_path / "a")
    assert code == 0, err
    notes = [ln for ln in stdout.splitlines() if ln.startswith("note:")]
    assert len(notes) == 1 and "EPSG:2249" in notes[0] and "reprojected" in notes[0], stdout
    code, stdout2, err = run_cli("export", "nav2", demo["cost"], "--route", demo["route"], "-o", tmp_path / "b")
    assert code == 0 and "note:" not in stdout2
    a = yaml.safe_load((tmp_path / "a" / "waypoints.yaml").read_text())
    b = yaml.safe_load((tmp_path / "b" / "waypoints.yaml").read_text())
    np.testing.assert_allclose(np.array(a["path"]["poses"])[:, :2], np.array(b["path"]["poses"])[:, :2], atol=1e-3)


def test_gpx_reads_back_through_gdal_with_waypoints_route_and_lengths(demo, run_cli, tmp_path):
    out = tmp_path / "route.gpx"
    code, stdout, err = run_cli("export", "gpx", demo["route"], "-o", out)
    assert code == 0, err
    fc = json.loads(demo["route"].read_text())
    legs = [f for f in fc["features"] if f["properties"]["leg"] != 0]
    whole = np.array(fc["features"][-1]["geometry"]["coordinates"])
    layers = {name for name, _ in pyogrio.list_layers(out)}
    assert {"waypoints", "routes", "route_points"} <= layers
    wpt = pyogrio.read_dataframe(out, layer="waypoints")
    assert wpt["name"].tolist() == ["start", "via 1", "goal"]
    ends = [legs[0]["geometry"]["coordinates"][0]] + [lg["geometry"]["coordinates"][-1] for lg in legs]
    np.testing.assert_allclose(np.c_[wpt.geometry.x, wpt.geometry.y], ends, atol=1e-9)
    assert wpt["ele"].isna().all()  # no elevation
    rte = pyogrio.read_dataframe(out, layer="routes")
    assert len(rte) == 1
    total = fc["features"][-1]["properties"]["length_m"]
    assert f"{total:.1f} m" in rte["desc"].iloc[0]
    for lg in legs:
        assert f"{lg['properties']['length_m']:.1f} m" in rte["desc"].iloc[0]
    assert f"{legs[0]['properties']['length_m']:.1f} m" in wpt["desc"].iloc[0]
    # the GPX route is the same line: every GeoJSON vertex within 1 mm of it, and fewer points
    pts = pyogrio.read_dataframe(out, layer="route_points")
    assert 2 <= len(pts) < len(whole)
    to_m = Transformer.from_crs(4326, 26986, always_xy=True)
    gpx_line = shapely.linestrings(np.column_stack(to_m.transform(pts.geometry.x, pts.geometry.y)))
    d = shapely.distance(gpx_line, shapely.points(np.column_stack(to_m.transform(whole[:, 0], whole[:, 1]))))
    assert d.max() < 1e-3
    assert "<ele>" not in out.read_text()


@pytest.mark.parametrize("ext", [".kml", ".kmz"])
def test_kml_reads_back_through_gdal_with_route_zones_and_the_cost_overlay(demo, run_cli, tmp_path, ext):
    out = tmp_path / f"plan{ext}"
    code, stdout, err = run_cli("export", "kml", demo["route"], "--zones", demo["zone"], "--cost", demo["cost"],
                                "-o", out)
    assert code == 0, err
    if ext == ".kml":
        kml_text, png = out.read_bytes(), (tmp_path / "plan.cost.png").read_bytes()
        assert sorted(os.listdir(tmp_path)) == ["plan.cost.png", "plan.kml"]
        readable = out
    else:
        with zipfile.ZipFile(out) as zf:
            assert zf.namelist()[0] == "doc.kml" and set(zf.namelist()) == {"doc.kml", "cost.png"}
            kml_text, png = zf.read("doc.kml"), zf.read("cost.png")
        readable = tmp_path / "doc.kml"
        readable.write_bytes(kml_text)
    df = pyogrio.read_dataframe(readable, layer="plan")
    kinds = dict(zip(df["Name"], df.geometry.geom_type))
    assert kinds["route"] == "LineString" and kinds["start"] == kinds["goal"] == kinds["via 1"] == "Point"
    assert kinds["exclusion zone 1"] == "Polygon"
    zone = shape(json.loads(demo["zone"].read_text())["features"][0]["geometry"])
    got = df.geometry[df["Name"] == "exclusion zone 1"].iloc[0]
    assert got.symmetric_difference(zone).area < 1e-6 * zone.area
    assert "OGR_STYLE" not in kml_text.decode()
    route_line = df.geometry[df["Name"] == "route"].iloc[0]
    whole = _route_lonlat(demo["route"])
    assert shapely.distance(route_line, shapely.points(whole)).max() < 1e-8
    # the ground overlay: its box holds the cost raster, its image is the cost in grey, nodata transparent
    import xml.etree.ElementTree as ET
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    go = ET.fromstring(kml_text).find(".//k:GroundOverlay", ns)
    assert go is not None and go.find("k:Icon/k:href", ns).text == ("plan.cost.png" if ext == ".kml" else "cost.png")
    box = {t: float(go.find(f"k:LatLonBox/k:{t}", ns).text) for t in ("north", "south", "east", "west")}
    with rasterio.open(demo["cost"]) as ds:
        b = rasterio.warp.transform_bounds(ds.crs, "EPSG:4326", *ds.bounds)
        cost = ds.read(1)
    assert box["west"] == pytest.approx(b[0], abs=1e-6) and box["east"] == pytest.approx(b[2], abs=1e-5)
    assert box["south"] == pytest.approx(b[1], abs=1e-5) and box["north"] == pytest.approx(b[3], abs=1e-6)
    from io import BytesIO

    from PIL import Image
    img = np.asarray(Image.open(BytesIO(png)).convert("RGBA"))
    assert (img[..., 3] == 0).any() and (img[..., 3] == 255).any()
    # grey level follows the cost: sample the overlay at the cost raster's cheapest and dearest pixels
    h, w = img.shape[:2]
    def grey_at(r, c):
        lon, lat = Transformer.from_crs(ds.crs.to_wkt(), 4326, always_xy=True).transform(*ds.xy(r, c))
        col = int((lon - box["west"]) / (box["east"] - box["west"]) * w)
        row = int((box["north"] - lat) / (box["north"] - box["south"]) * h)
        return int(img[row, col, 0])
    finite = np.where(np.isfinite(cost), cost, np.nan)
    lo = np.unravel_index(np.nanargmin(finite), cost.shape)
    hi = np.unravel_index(np.nanargmax(finite), cost.shape)
    assert grey_at(*lo) + 100 < grey_at(*hi)


def test_every_refusal_is_one_line_exit_1(demo, run_cli, tmp_path):
    err = _one_line_error(run_cli, "export", "gpx", demo["route"], "-o", demo["route"])
    assert "-o" in err and "overwrite" in err
    err = _one_line_error(run_cli, "export", "kml", demo["route"], "--cost", demo["cost"], "-o", demo["cost"])
    assert "overwrite" in err
    # a Nav2 folder that holds an input under one of the export's names
    folder = tmp_path / "shared"
    folder.mkdir()
    (folder / "waypoints.yaml").write_text(demo["route"].read_text())
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--route", folder / "waypoints.yaml", "-o", folder)
    assert "would overwrite" in err and "-o" in err
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--max-cells", "1000", "-o", tmp_path / "big")
    assert "--max-cells" in err and "--resolution-m" in err and "million" in err
    assert not (tmp_path / "big").exists()  # nothing written, not even the folder
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--map-crs", "EPSG:4326", "-o", tmp_path / "x")
    assert "--map-crs" in err and "metres" in err
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--mode", "scale", "--free-cost", "50",
                          "-o", tmp_path / "x")
    assert "--free-cost" in err and "--occupied-cost" in err
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--spacing-m", "0", "-o", tmp_path / "x")
    assert "--spacing-m" in err
    file_out = tmp_path / "a_file"
    file_out.write_text("x")
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "-o", file_out)
    assert "-o" in err
    # a route that leaves the map: a cost raster cropped to its north-west quarter
    with rasterio.open(demo["cost"]) as ds:
        prof = ds.profile
        win = rasterio.windows.Window(0, 0, ds.width // 4, ds.height // 4)
        prof.update(width=win.width, height=win.height, transform=ds.window_transform(win))
        part = ds.read(window=win)
    small = tmp_path / "small.tif"
    with rasterio.open(small, "w", **prof) as dst:
        dst.write(part)
    err = _one_line_error(run_cli, "export", "nav2", small, "--route", demo["route"], "-o", tmp_path / "y")
    assert "outside the map" in err
    err = _one_line_error(run_cli, "export", "kml", demo["route"], "-o", tmp_path / "plan.txt")
    assert ".kml or .kmz" in err
    err = _one_line_error(run_cli, "export", "nav2", demo["cost"], "--mode", "binary", "-o", tmp_path / "z")
    assert "--mode" in err
    assert not any((tmp_path / d).exists() for d in ("x", "y", "z"))
