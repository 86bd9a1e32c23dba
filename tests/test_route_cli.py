"""``lrnav-geo route`` / ``estimate`` end to end: GeoJSON validity, geodesic lengths, every refusal."""
from __future__ import annotations

import json

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely
from pyproj import Geod, Transformer

from conftest import MA_IMAGE
from table_format import assert_route_table

UTM = "EPSG:32633"
ORIGIN = (500000.0, 6000000.0)


def _blocky(n=120, seed=0, cell=6):
    rng = np.random.default_rng(seed)
    b = rng.uniform(1, 40, (n // cell + 1, n // cell + 1))
    return np.kron(b, np.ones((cell, cell)))[:n, :n].astype(np.float32)


def _lonlat(x, y, crs=UTM):
    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(x, y)


def _pt(r, c, res=1.0, crs=UTM, origin=ORIGIN):
    """lon,lat text of pixel (r, c)'s centre of a make_geotiff raster."""
    x, y = origin[0] + (c + 0.5) * res, origin[1] - (r + 0.5) * res
    lon, lat = _lonlat(x, y, crs) if crs != "EPSG:4326" else (x, y)
    return f"{lon:.9f},{lat:.9f}"


def _zone_file(tmp_path, name, geoms, crs=UTM):
    path = tmp_path / name
    gpd.GeoDataFrame({"id": list(range(len(geoms)))}, geometry=list(geoms), crs=crs).to_file(path)
    return path


@pytest.fixture
def cost_tif(make_geotiff):
    c = _blocky()
    c[60:64, 30:40] = -9999.0  # a nodata patch
    return make_geotiff(c, nodata=-9999.0, name="cost.tif")


def test_route_geojson_is_rfc7946_and_estimate_agrees(cost_tif, run_cli, tmp_path):
    out = tmp_path / "route.geojson"
    gpkg = tmp_path / "route.gpkg"
    code, stdout, err = run_cli("route", cost_tif, "--start", _pt(5, 5), "--via", _pt(100, 20), "--goal", _pt(110, 110),
                                "-o", out, "--gpkg", gpkg)
    assert code == 0, err
    fc = json.loads(out.read_text())
    assert fc["type"] == "FeatureCollection" and "crs" not in fc  # RFC 7946: no crs member, WGS84 implied
    assert [f["properties"]["leg"] for f in fc["features"]] == [1, 2, 0]
    assert fc["features"][-1]["properties"]["name"] == "route"
    lon0, lat0 = _lonlat(*ORIGIN)
    for f in fc["features"]:
        assert f["type"] == "Feature" and f["geometry"]["type"] == "LineString"
        xy = np.array(f["geometry"]["coordinates"])
        assert xy.shape[1] == 2
        assert np.all(np.abs(xy[:, 0] - lon0) < 0.01) and np.all(np.abs(xy[:, 1] - lat0) < 0.01)  # lon, lat order
        for key in ("length_m", "cost", "time_s", "energy_kj", "leg", "share_low_confidence", "share_high_cost"):
            assert key in f["properties"]
    legs, whole = fc["features"][:2], fc["features"][2]
    assert legs[0]["geometry"]["coordinates"][-1] == legs[1]["geometry"]["coordinates"][0]  # via point shared
    assert whole["properties"]["length_m"] == pytest.approx(sum(f["properties"]["length_m"] for f in legs), abs=0.01)
    # vertices are pixel centres
    x, y = Transformer.from_crs("EPSG:4326", UTM, always_xy=True).transform(*np.array(whole["geometry"]["coordinates"]).T)
    assert np.allclose((np.asarray(x) - ORIGIN[0]) % 1.0, 0.5, atol=1e-3)
    df = gpd.read_file(out)
    assert len(df) == 3 and df.crs.to_epsg() == 4326 and set(df.geom_type) == {"LineString"}
    g2 = gpd.read_file(gpkg)
    assert g2.crs.to_epsg() == 32633 and len(g2) == 3
    assert "battery" in stdout
    assert [r[0] for r in assert_route_table(stdout)] == ["1", "2", "all"]  # cli/units.py's one format
    # estimate: the same numbers as the route's properties, in the same table
    code, est, err = run_cli("estimate", out, cost_tif)
    assert code == 0, err
    table = {r[0]: r for r in assert_route_table(est)}
    half = 0.05 + 1e-9  # one decimal printed: within half a unit of the last digit
    for key, f in (("1", legs[0]), ("2", legs[1]), ("all", whole)):
        length, cost, time_min, energy = (float(v.replace(",", "")) for v in table[key][1:5])
        p = f["properties"]
        assert length == pytest.approx(p["length_m"], abs=half) and cost == pytest.approx(p["cost"], abs=half)
        assert time_min == pytest.approx(p["time_s"] / 60, abs=half) and energy == pytest.approx(p["energy_kj"], abs=half)
    p = whole["properties"]
    assert ("suffices" in est) and (("DOES NOT" in est) != p["battery_ok"])


def test_estimate_battery_verdict_follows_profile(cost_tif, run_cli, tmp_path):
    out = tmp_path / "r.geojson"
    assert run_cli("route", cost_tif, "--start", _pt(2, 2), "--goal", _pt(115, 115), "-o", out)[0] == 0
    small = tmp_path / "small.toml"
    small.write_text("[mobility]\nbattery_kwh = 0.001\nreserve = 0.5\n")
    code, est, _ = run_cli("estimate", out, cost_tif, "--profile", small, "-o", tmp_path / "r2.geojson")
    assert code == 0 and "DOES NOT suffice" in est
    props = json.loads((tmp_path / "r2.geojson").read_text())["features"][-1]["properties"]
    assert props["battery_ok"] is False and props["battery_usable_kj"] == pytest.approx(1.8)


def test_geographic_raster_length_matches_geodesic(make_geotiff, run_cli, tmp_path):
    c = _blocky(100, seed=3)
    res = 1e-4  # degrees, ~11 m x ~6.4 m at 55 N
    tif = make_geotiff(c, crs="EPSG:4326", res=res, origin=(10.0, 55.0), name="geo.tif")
    out = tmp_path / "geo.geojson"
    code, _, err = run_cli("route", tif, "--start", _pt(3, 4, res, "EPSG:4326", (10.0, 55.0)),
                           "--goal", _pt(95, 80, res, "EPSG:4326", (10.0, 55.0)), "-o", out, "--connectivity", "16")
    assert code == 0, err
    f = json.loads(out.read_text())["features"][-1]
    xy = np.array(f["geometry"]["coordinates"])
    geodesic = Geod(ellps="WGS84").line_length(xy[:, 0], xy[:, 1])
    assert f["properties"]["length_m"] == pytest.approx(geodesic, rel=0.005)


def test_points_file_and_zones_in_another_crs(cost_tif, run_cli, tmp_path):
    pts = [(5, 5), (110, 110), (100, 20)]
    geoms = [shapely.Point(ORIGIN[0] + c + 0.5, ORIGIN[1] - r - 0.5) for r, c in pts]
    pf = tmp_path / "pts.gpkg"
    gpd.GeoDataFrame({"order": [1, 3, 2]}, geometry=geoms, crs=UTM).to_crs(3857).to_file(pf)
    lake = shapely.box(ORIGIN[0] + 40, ORIGIN[1] - 90, ORIGIN[0] + 70, ORIGIN[1] - 50)
    lake_f = _zone_file(tmp_path, "lake.geojson", [gpd.GeoSeries([lake], crs=UTM).to_crs(4326)[0]], crs=4326)
    out = tmp_path / "p.geojson"
    code, _, err = run_cli("route", cost_tif, "--points", pf, "--order-field", "order", "--exclude", lake_f,
                           "--margin-m", "5", "-o", out)
    assert code == 0, err
    feats = json.loads(out.read_text())["features"]
    assert len(feats) == 3
    tr = Transformer.from_crs("EPSG:4326", UTM, always_xy=True)
    x, y = tr.transform(*np.array(feats[-1]["geometry"]["coordinates"]).T)
    cells = shapely.box(np.asarray(x) - 0.5, np.asarray(y) - 0.5, np.asarray(x) + 0.5, np.asarray(y) + 0.5)
    assert not shapely.intersects(lake.buffer(-1e-6), cells).any()
    first, last = feats[0]["geometry"]["coordinates"][-1], feats[1]["geometry"]["coordinates"][-1]
    ex, ey = tr.transform(*first)
    assert (round(ex - ORIGIN[0] - 0.5), round(ORIGIN[1] - ey - 0.5)) == (20, 100)  # order 2 is visited second
    assert last == feats[-1]["geometry"]["coordinates"][-1]


def test_real_looking_cost_from_sample_tile(make_geotiff, run_cli, tmp_path):
    with rasterio.open(MA_IMAGE) as ds:
        rgb = ds.read(window=rasterio.windows.Window(0, 0, 400, 300)).astype(np.float32)
        t, crs = ds.transform, ds.crs  # the window starts at the tile's corner
    cost = 1.0 + rgb.mean(axis=0) / 255.0 * 59.0
    cost[(rgb == 255).all(axis=0)] = -1.0
    tif = make_geotiff(cost.astype(np.float32), crs=crs, transform=t, nodata=-1.0, name="ma_cost.tif")
    x0, y0 = t @ (20.5, 20.5)
    x1, y1 = t @ (380.5, 280.5)
    out = tmp_path / "ma.geojson"
    code, _, err = run_cli("route", tif, "--waypoints-crs", "EPSG:26986", "--start", f"{x0},{y0}", "--goal", f"{x1},{y1}",
                           "-o", out)
    assert code == 0, err
    p = json.loads(out.read_text())["features"][-1]["properties"]
    assert p["length_m"] >= np.hypot(360, 260) and p["cost"] >= p["length_m"]


def _one_error_line(code, err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 1 and len(lines) == 1 and lines[0].startswith("error:"), err
    return lines[0]


def test_every_refusal_is_one_line(cost_tif, make_geotiff, run_cli, tmp_path):
    out = tmp_path / "x.geojson"
    ok_goal = _pt(110, 110)
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", "12.0,40.0", "--goal", ok_goal, "-o", out)[::2])
    assert "start" in msg and "outside the cost raster" in msg
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", _pt(61, 33), "--goal", ok_goal, "-o", out)[::2])
    assert "start" in msg and "nodata" in msg
    lake = _zone_file(tmp_path, "lake.gpkg", [shapely.box(ORIGIN[0] + 50, ORIGIN[1] - 60, ORIGIN[0] + 70, ORIGIN[1] - 40)])
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", _pt(50, 60), "--goal", ok_goal, "--exclude", lake,
                                   "-o", out)[::2])
    assert "start" in msg and "exclusion zone" in msg
    safe = _zone_file(tmp_path, "safe.gpkg", [shapely.box(ORIGIN[0], ORIGIN[1] - 100, ORIGIN[0] + 100, ORIGIN[1])])
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", _pt(5, 5), "--goal", ok_goal, "--safety", safe,
                                   "-o", out)[::2])
    assert "goal" in msg and "outside the safety zones" in msg
    # a ring-shaped exclusion zone around the goal: unreachable, blocked by exclusion zones
    ring = shapely.Point(ORIGIN[0] + 100, ORIGIN[1] - 100).buffer(12).difference(
        shapely.Point(ORIGIN[0] + 100, ORIGIN[1] - 100).buffer(8))
    ring_f = _zone_file(tmp_path, "ring.gpkg", [ring])
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", _pt(5, 5), "--goal", _pt(100, 100),
                                   "--exclude", ring_f, "-o", out)[::2])
    assert "goal unreachable: blocked by exclusion zones" in msg
    # a nodata wall
    c = _blocky(60)
    c[:, 30] = -9999.0
    wall = make_geotiff(c, nodata=-9999.0, name="wall.tif")
    msg = _one_error_line(*run_cli("route", wall, "--start", _pt(5, 5), "--goal", _pt(50, 50), "-o", out)[::2])
    assert "goal unreachable: blocked by impassable or nodata ground" in msg
    # a safety zone in two parts that do not connect
    two = _zone_file(tmp_path, "two.gpkg", [shapely.box(ORIGIN[0], ORIGIN[1] - 30, ORIGIN[0] + 30, ORIGIN[1]),
                                            shapely.box(ORIGIN[0] + 60, ORIGIN[1] - 120, ORIGIN[0] + 120, ORIGIN[1] - 60)])
    msg = _one_error_line(*run_cli("route", cost_tif, "--start", _pt(5, 5), "--goal", ok_goal, "--safety", two,
                                   "-o", out)[::2])
    assert "goal unreachable: blocked by the safety-zone limits" in msg
    # bad option values and files
    assert "--start" in _one_error_line(*run_cli("route", cost_tif, "--start", "1;2", "--goal", ok_goal, "-o", out)[::2])
    assert "no such" in _one_error_line(*run_cli("route", tmp_path / "nope.tif", "--start", "1,2", "--goal", "3,4",
                                                 "-o", out)[::2])
    assert "no such route file" in _one_error_line(*run_cli("estimate", tmp_path / "none.geojson", cost_tif)[::2])
    assert not out.exists()  # nothing half-written by the refusals


def test_large_raster_is_read_in_windows_only(make_geotiff, tmp_path):
    """A 2000 x 2000 tiled GeoTIFF: a short route reads a small part of it, with the whole-read optimum."""
    from geonav.pipeline.route import route_on_raster
    c = _blocky(2000, seed=9, cell=25)
    tif = make_geotiff(c, name="big.tif", tiled=True, blockxsize=256, blockysize=256, compress="deflate")
    kw = dict(start=_xy(900, 950), goal=_xy(1000, 1100), crs=UTM)
    part = route_on_raster(tif, max_full_px=1_000_000, **kw)
    whole = route_on_raster(tif, max_full_px=10**8, **kw)
    assert part.read_px < 0.1 * c.size and whole.read_px >= c.size
    assert part.route.total("cost") == pytest.approx(whole.route.total("cost"), rel=1e-9)


def _xy(r, c):
    return ORIGIN[0] + c + 0.5, ORIGIN[1] - r - 0.5


@pytest.mark.parametrize("whole", [True, False])
def test_probability_looking_raster_refused_and_low_costs_warned_read_whole_or_in_windows(make_geotiff, run_cli,
                                                                                          tmp_path, whole, caplog):
    """The cost-raster check judges the pixels read for a raster searched whole (no second decoded view)
    and the decimated view for one read in windows: the same refusal and the same warning either way."""
    import logging
    from geonav.errors import InputError
    from geonav.pipeline.route import route_on_raster
    rng = np.random.default_rng(4)
    probs_like = rng.uniform(0.05, 0.95, (300, 300)).astype(np.float32)
    tif = make_geotiff(probs_like, name="p.tif")
    kw = dict(start=_xy(10, 10), goal=_xy(250, 280), crs=UTM, max_full_px=10**8 if whole else 10_000)
    with pytest.raises(InputError, match=r"every cost lies in 0\.\.1 .*looks like a probability raster"):
        route_on_raster(tif, **kw)
    if whole:  # through the CLI: one line, exit 1, nothing written
        out = tmp_path / "r.geojson"
        code, _, err = run_cli("route", tif, "--start", ",".join(map(str, kw["start"])), "--goal",
                               ",".join(map(str, kw["goal"])), "--waypoints-crs", UTM, "-o", out)
        assert code == 1 and "looks like a probability raster" in err and "--allow-low-cost" in err
        assert len(err.strip().splitlines()) == 1 and not out.exists()
    low = _blocky(300, seed=2)
    low[100:140, 100:140] = 0.5  # below the default c_min = 1: routed, with a warning naming the lowest cost
    tif2 = make_geotiff(low, name="low.tif")
    with caplog.at_level(logging.WARNING, logger="geonav"):
        r = route_on_raster(tif2, **kw)
    assert r.route.total("cost") > 0
    assert sum("costs as low as 0.5 per metre, below the profile's cost floor c_min = 1" in m
               for m in caplog.messages) == 1
