"""True ground metres in every CRS: grid step lengths, route lengths and the route's optimality.

Oracles: pyproj's own point scale factors (``Proj.get_factors``), ``pyproj.Geod.line_length`` of the written
GeoJSON, and a brute-force Dijkstra (scipy.sparse.csgraph) whose edges are geodesics between pixel centres.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from affine import Affine
from pyproj import CRS, Geod, Proj, Transformer

from geonav.core.astar import search
from geonav.grid import RasterGrid, ground_steps

WGS84 = Geod(ellps="WGS84")


def _lonlat(grid: RasterGrid, rows, cols):
    x, y = grid.xy(rows, cols)
    if grid.crs.is_geographic:
        return np.asarray(x), np.asarray(y)
    lon, lat = Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True).transform(x, y)
    return np.asarray(lon), np.asarray(lat)


@pytest.mark.parametrize("origin, res", [((2_000_000.0, 11_500_000.0), 30.0),   # ~71 N: scale 3.1
                                         ((-8_000_000.0, 4_600_000.0), 10.0)])  # ~38 N: the issue's +27 %
def test_web_mercator_steps_match_the_closed_form(origin, res):
    # EPSG:3857 maps WGS84 lon/lat with the spherical formulas (radius a): a step of s projected metres is
    # s·cos φ·N/a along a parallel and s·cos φ·M/a along a meridian on the ellipsoid (N, M: radii of
    # curvature). pyproj's get_factors reports the spherical scale here (0.3 % off at 71 N), so the closed form
    # is the oracle.
    g = RasterGrid(40, 60, Affine(res, 0, origin[0], 0, -res, origin[1]), CRS("EPSG:3857"))
    dx, dy = g.step_lengths_m()
    _, lat = _lonlat(g, np.arange(40), np.full(40, 30))
    e2 = 0.00669437999014
    s2 = np.sin(np.radians(lat)) ** 2
    cos = np.cos(np.radians(lat))
    assert np.allclose(dx, res * cos / np.sqrt(1 - e2 * s2), rtol=1e-6)
    assert np.allclose(dy, res * cos * (1 - e2) / (1 - e2 * s2) ** 1.5, rtol=1e-6)


@pytest.mark.parametrize("crs, origin, res", [("EPSG:32633", (790_000.0, 6_000_000.0), 5.0),  # 290 km east of CM
                                              ("EPSG:2953", (2_500_000.0, 7_400_000.0), 1.0)])  # NB stereographic
def test_conformal_steps_match_the_projection_scale_factor(crs, origin, res):
    g = RasterGrid(40, 60, Affine(res, 0, origin[0], 0, -res, origin[1]), CRS(crs))
    dx, dy = g.step_lengths_m()
    lon, lat = _lonlat(g, np.arange(40), np.full(40, 30))
    f = Proj(crs).get_factors(lon, lat)
    # conformal on the ellipsoid: one scale in every direction; ground = projected / scale
    assert np.allclose(dx, res / np.asarray(f.parallel_scale), rtol=1e-5)
    assert np.allclose(dy, res / np.asarray(f.meridional_scale), rtol=1e-5)
    assert ground_steps(g, g.full_window()).spread < 1e-4


def test_web_mercator_steps_depend_on_latitude_only_and_utm_spread_is_reported():
    merc = RasterGrid(10, 5000, Affine(100, 0, -250_000, 0, -100, 8_000_000), CRS("EPSG:3857"))
    assert ground_steps(merc, merc.full_window()).spread < 1e-9
    # a 100 km wide UTM window 400 km from its central meridian: the scale varies along the row
    utm = RasterGrid(10, 1000, Affine(100, 0, 850_000, 0, -100, 6_000_000), CRS("EPSG:32633"))
    sp = ground_steps(utm, utm.full_window()).spread
    lon, lat = _lonlat(utm, np.array([5, 5]), np.array([0, 999]))
    k = np.asarray(Proj("EPSG:32633").get_factors(lon, lat).meridional_scale)
    assert sp == pytest.approx(abs(k[1] - k[0]) / k.mean(), rel=0.05)


def test_geographic_steps_are_geodesic():
    g = RasterGrid(30, 30, Affine(1e-3, 0, 10.0, 0, -1e-3, 60.0), CRS("EPSG:4326"))
    dx, dy = g.step_lengths_m()
    lon, lat = _lonlat(g, np.arange(30), np.zeros(30, int))
    _, _, ex = WGS84.inv(lon - 5e-4, lat, lon + 5e-4, lat)
    _, _, ey = WGS84.inv(lon, lat - 5e-4, lon, lat + 5e-4)
    assert np.allclose(dx, ex, rtol=1e-9) and np.allclose(dy, ey, rtol=1e-9)


def test_segment_lengths_are_geodesics_between_pixel_centres():
    g = RasterGrid(50, 50, Affine(20, 0, 1_000_000, 0, -20, 9_000_000), CRS("EPSG:3857"))
    rows = np.array([0, 1, 2, 4, 5, 5]); cols = np.array([0, 1, 1, 2, 2, 3])
    lon, lat = _lonlat(g, rows, cols)
    assert g.segment_lengths_m(rows, cols).sum() == pytest.approx(WGS84.line_length(lon, lat), rel=1e-12)


def _blocky(h, w, seed, cell=5):
    rng = np.random.default_rng(seed)
    b = rng.uniform(1, 20, (h // cell + 1, w // cell + 1))
    return np.kron(b, np.ones((cell, cell)))[:h, :w].astype(np.float32)


def _dijkstra_ground(cost, grid, start, goal):
    """Brute-force optimum, 8 neighbours, each edge the geodesic between pixel centres × mean cost."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    H, W = cost.shape
    idx = np.arange(H * W).reshape(H, W)
    r, c = np.divmod(np.arange(H * W), W)
    lon, lat = _lonlat(grid, r, c)
    src, dst, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = (r + dr < H) & (c + dc >= 0) & (c + dc < W)
        a = idx.ravel()[ok]; b = idx[r[ok] + dr, c[ok] + dc]
        _, _, d = WGS84.inv(lon[a], lat[a], lon[b], lat[b])
        w = d * (cost.ravel()[a] + cost.ravel()[b]) / 2
        src += [a, b]; dst += [b, a]; wts += [w, w]
    m = coo_matrix((np.concatenate(wts), (np.concatenate(src), np.concatenate(dst))), shape=(H * W, H * W)).tocsr()
    dist, pred = dijkstra(m, indices=idx[start], return_predecessors=True)
    return float(dist[idx[goal]]), m


def _path_cost(m, path, W):
    flat = path[:, 0] * W + path[:, 1]
    return float(sum(m[a, b] for a, b in zip(flat[:-1], flat[1:])))


@pytest.mark.parametrize("wall", [False, True])
def test_route_is_optimal_in_ground_metres_not_projected_metres(wall):
    # 60 x 60 Web Mercator pixels of 20 km from 64 N northwards: the ground step shrinks by ~30 % over the grid
    H = W = 60
    g = RasterGrid(H, W, Affine(20_000, 0, 0, 0, -20_000, 10_700_000), CRS("EPSG:3857"))
    cost = _blocky(H, W, seed=4)
    start, goal = (58, 2), (1, 57)
    if wall:  # a wall with a northern and a southern gap; the southern one is nearer in projected metres
        cost[8:53, 30] = np.inf
        start, goal = (31, 5), (31, 55)
    best, m = _dijkstra_ground(cost, g, start, goal)
    dx, dy = g.step_lengths_m()
    ours = search(cost, start, goal, dx_m=dx, dy_m=dy).path
    assert _path_cost(m, ours, W) == pytest.approx(best, rel=1e-4)
    if wall:  # the test can fail: the route optimal in projected metres is much worse on the ground
        naive = search(cost, start, goal, dx_m=20_000.0, dy_m=20_000.0).path
        assert _path_cost(m, naive, W) > best * 1.01
        assert ours[:, 0].min() < 8 and naive[:, 0].max() >= 53


def _pt(grid_crs, origin, res, r, c):
    x, y = origin[0] + (c + 0.5) * res, origin[1] - (r + 0.5) * res
    if CRS(grid_crs).is_geographic:
        return f"{x:.10f},{y:.10f}"
    lon, lat = Transformer.from_crs(grid_crs, "EPSG:4326", always_xy=True).transform(x, y)
    return f"{lon:.10f},{lat:.10f}"


@pytest.mark.parametrize("crs, origin, res", [
    ("EPSG:3857", (1_500_000.0, 11_000_000.0), 10.0),   # ~70 N
    ("EPSG:32633", (820_000.0, 6_500_000.0), 2.0),      # far east in its UTM zone
    ("EPSG:4326", (10.0, 55.0), 1e-4),
])
def test_route_length_time_energy_are_ground_metres(make_geotiff, run_cli, tmp_path, crs, origin, res):
    cost = _blocky(120, 120, seed=1)
    tif = make_geotiff(cost, crs=crs, res=res, origin=origin, name="cost.tif")
    out = tmp_path / "route.geojson"
    code, _, err = run_cli("route", tif, "--start", _pt(crs, origin, res, 3, 4), "--via", _pt(crs, origin, res, 100, 10),
                           "--goal", _pt(crs, origin, res, 110, 115), "-o", out)
    assert code == 0, err
    fc = json.loads(out.read_text())
    for f in fc["features"]:
        xy = np.array(f["geometry"]["coordinates"])
        geodesic = WGS84.line_length(xy[:, 0], xy[:, 1])
        assert f["properties"]["length_m"] == pytest.approx(geodesic, rel=1e-3)
    # estimate re-measures the same ground metres
    code, est, err = run_cli("estimate", out, tif, "-o", tmp_path / "again.geojson")
    assert code == 0, err
    again = json.loads((tmp_path / "again.geojson").read_text())["features"][-1]["properties"]
    whole = fc["features"][-1]["properties"]
    for key in ("length_m", "cost", "time_s", "energy_kj"):
        assert again[key] == pytest.approx(whole[key], rel=1e-6)


def test_uniform_cost_time_and_energy_follow_ground_length(make_geotiff, run_cli, tmp_path):
    crs, origin, res = "EPSG:3857", (0.0, 8_000_000.0), 10.0   # ~58 N, scale ~1.9
    tif = make_geotiff(np.full((50, 50), 5.0, np.float32), crs=crs, res=res, origin=origin, name="flat.tif")
    out = tmp_path / "r.geojson"
    code, _, err = run_cli("route", tif, "--start", _pt(crs, origin, res, 2, 2), "--goal", _pt(crs, origin, res, 2, 47),
                           "-o", out)
    assert code == 0, err
    p = json.loads(out.read_text())["features"][-1]["properties"]
    lon0, lat0 = _lonlat(RasterGrid(50, 50, Affine(res, 0, 0, 0, -res, origin[1]), CRS(crs)), np.array([2, 2]),
                         np.array([2, 47]))
    ground = WGS84.line_length(lon0, lat0)
    assert p["length_m"] == pytest.approx(ground, rel=1e-3)
    assert p["length_m"] < 0.6 * 45 * res  # projected metres would be 450 m
    assert p["cost"] == pytest.approx(5.0 * p["length_m"], rel=1e-6)
    from geonav.config import MobilityProfile
    mob = MobilityProfile()
    assert p["time_s"] == pytest.approx(p["length_m"] / float(mob.speed_at(np.array([5.0]))[0]), rel=1e-3)
    assert p["energy_kj"] == pytest.approx(p["length_m"] * float(mob.energy_per_m_at(np.array([5.0]))[0]), rel=1e-3)
