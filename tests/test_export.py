"""The maths of ``export``: cost -> occupancy -> pixels (read back by the documentation-based reader), the
map frame, poses along a route, collinear vertices, UTM zones, the map grid of a reprojected raster."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from affine import Affine
from pyproj import CRS, Transformer

from geonav.core.frames import (MapFrame, choose_frame_crs, covering_window, drop_collinear, metric_grid,
                                path_poses, utm_crs_for, yaw_quaternion)
from geonav.core.occupancy import (OccupancyRule, cheapest_cost, occupancy_from_cost, occupancy_from_severity,
                                   pixels_from_occupancy, severity_from_occupancy, YAML_THRESHOLDS)
from geonav.errors import InputError
from geonav.grid import RasterGrid
from nav2_reader import load_map


def _read_back(tmp_path, occ, mode):
    """Write ``occ`` as Nav2 would read it (our writer), then read it with the documentation-based reader."""
    from geonav.io.nav2 import write_map_yaml, write_pgm, write_png_grey_alpha
    grey, alpha = pixels_from_occupancy(occ, mode)
    image = "m.png" if mode == "scale" else "m.pgm"
    if mode == "scale":
        write_png_grey_alpha(tmp_path / image, grey, alpha)
    else:
        write_pgm(tmp_path / image, grey, comment="test")
    occ_t, free_t = YAML_THRESHOLDS[mode]
    write_map_yaml(tmp_path / "m.yaml", image=image, mode=mode, resolution_m=0.5, origin=(0.0, 0.0, 0.0),
                   occupied_thresh=occ_t, free_thresh=free_t, comments=["a test map"])
    return load_map(tmp_path / "m.yaml")


def test_every_scale_occupancy_value_reads_back_exactly_and_99_is_never_written(tmp_path):
    values = np.array([[-1] + list(range(0, 99)) + [100]], dtype=np.int8)
    values = np.vstack([values, values[:, ::-1]])  # two rows: the row order is checked too
    m = _read_back(tmp_path, values, "scale")
    np.testing.assert_array_equal(m.data[::-1], values)  # the reader flips: data[0] is the bottom row
    rule = OccupancyRule("scale", 5.0, 45.0)
    cost = np.linspace(0, 60, 10_001, dtype=np.float64)[None]
    occ = occupancy_from_cost(cost, rule)
    assert 99 not in occ and occ.max() == 100 and occ.min() == 0
    # graded: round(100 (c - F) / (O - F)) clipped to 0..98 below O
    c = cost[0]
    want = np.where(c >= 45, 100, np.where(c < 5, 0, np.clip(np.rint(100 * (c - 5) / 40), 0, 98)))
    np.testing.assert_array_equal(occ[0], want)


def test_trinary_pixels_read_back_as_free_occupied_unknown(tmp_path):
    occ = np.array([[0, 100, -1], [-1, 0, 100]], dtype=np.int8)
    m = _read_back(tmp_path, occ, "trinary")
    np.testing.assert_array_equal(m.data[::-1], occ)
    grey, _ = pixels_from_occupancy(occ, "trinary")
    assert grey.tolist() == [[254, 0, 205], [205, 254, 0]]  # the values Nav2's map_saver writes
    with pytest.raises(InputError, match="scale"):
        pixels_from_occupancy(np.array([[50]], np.int8), "trinary")


def test_trinary_rule_nodata_inf_zones_and_the_unknown_band():
    cost = np.array([[1.0, 44.999, 45.0, 300.0, np.nan, np.inf, 10.0]], np.float32)
    blocked = np.array([[False] * 6 + [True]])
    rule = OccupancyRule("trinary", 45.0, 45.0)
    assert occupancy_from_cost(cost, rule, blocked=blocked).tolist() == [[0, 0, 100, 100, -1, 100, 100]]
    band = OccupancyRule("trinary", 27.0, 45.0)
    assert occupancy_from_cost(np.array([[26.9, 27.0, 44.9, 45.0]]), band).tolist() == [[0, -1, -1, 100]]
    valid = np.array([[True, False, True, True]])
    assert occupancy_from_cost(np.array([[1.0, 1.0, 50.0, 1.0]]), rule, valid=valid).tolist() == [[0, -1, 100, 0]]


@pytest.mark.parametrize("kwargs, param", [
    (dict(mode="binary", free_cost=1, occupied_cost=2), "mode"),
    (dict(mode="trinary", free_cost=50, occupied_cost=45), "free_cost"),
    (dict(mode="trinary", free_cost=5, occupied_cost=float("nan")), "occupied_cost"),
    (dict(mode="trinary", free_cost=-1, occupied_cost=45), "free_cost"),
    (dict(mode="scale", free_cost=45, occupied_cost=45), "free_cost"),
])
def test_bad_rules_are_refused_naming_the_parameter(kwargs, param):
    with pytest.raises(InputError) as exc:
        OccupancyRule(**kwargs)
    assert exc.value.param == param


def test_severity_orders_occupied_over_unknown_over_graded():
    occ = np.array([-1, 0, 37, 98, 100], np.int8)
    sev = severity_from_occupancy(occ)
    assert sev.tolist() == [99, 0, 37, 98, 100]
    np.testing.assert_array_equal(occupancy_from_severity(sev), occ)
    assert occupancy_from_severity(np.maximum(sev[0], sev)).tolist() == [-1, -1, -1, -1, 100]


def test_cheapest_cost_is_the_profile_floor_or_its_cheapest_class():
    assert cheapest_cost([30.0, -25.0], 30.0, 1.0) == 5.0
    assert cheapest_cost([30.0, -30.0, -20.0, 20.0], 30.0, 1.0) == 1.0   # c_min floor
    assert cheapest_cost([10.0], 30.0, 1.0) == 30.0                        # no cheap class: unknown ground


@pytest.mark.parametrize("lon, lat, epsg", [(-71.14, 42.30, 32619), (-71.14, -42.3, 32719), (5.5, 60.0, 32632),
                                            (2.5, 60.0, 32631), (12.0, 78.0, 32633), (-177.0, 0.5, 32601)])
def test_utm_zone_of_a_point_includes_the_norway_and_svalbard_exceptions(lon, lat, epsg):
    # 5.5 E 60 N: by longitude zone 31, but Norway's south-west coast is zone 32 (32V)
    assert utm_crs_for(lon, lat).to_epsg() == epsg


def test_frame_crs_keeps_a_metric_raster_and_reprojects_lonlat_and_feet():
    t = Affine(1, 0, 229000, 0, -1, 895000)
    assert choose_frame_crs(RasterGrid(10, 10, t, CRS.from_epsg(26986)), "auto")[0].to_epsg() == 26986
    assert choose_frame_crs(RasterGrid(10, 10, t, CRS.from_epsg(26986)), "utm")[0].to_epsg() == 32619
    ll = RasterGrid(10, 10, Affine(1e-5, 0, -71.14, 0, -1e-5, 42.30), CRS.from_epsg(4326))
    assert choose_frame_crs(ll, "auto")[0].to_epsg() == 32619
    feet = RasterGrid(10, 10, Affine(1, 0, 700000, 0, -1, 2900000), CRS.from_epsg(2249))  # MA state plane, US ft
    assert choose_frame_crs(feet, "auto")[0].to_epsg() == 32619
    for bad in ("EPSG:4326", "EPSG:2249", "no such crs"):
        with pytest.raises(InputError) as exc:
            choose_frame_crs(ll, bad)
        assert exc.value.param == "crs"


def test_metric_grid_of_a_lonlat_raster_covers_every_pixel_with_square_cells():
    ll = RasterGrid(300, 400, Affine(1e-5, 0, -71.146, 0, -1e-5, 42.300), CRS.from_epsg(4326))
    target, resampled = metric_grid(ll, CRS.from_epsg(32619))
    assert resampled and target.res[0] == target.res[1]
    # the finer ground pixel size: 1e-5 deg of longitude at 42.3 N = 0.82 m
    assert target.res[0] == pytest.approx(0.824, abs=0.002)
    rows, cols = np.meshgrid([0, 150, 299], [0, 200, 399], indexing="ij")
    lon, lat = ll.xy(rows.ravel(), cols.ravel())
    X, Y = Transformer.from_crs(4326, 32619, always_xy=True).transform(lon, lat)
    r, c = target.rowcol(X, Y)
    assert target.contains_rowcol(r, c).all()
    left, bottom, right, top = target.bounds
    assert all(abs(v / target.res[0] - round(v / target.res[0])) < 1e-6 for v in (left, bottom, right, top))
    same = RasterGrid(30, 40, Affine(1, 0, 229000, 0, -1, 895000), CRS.from_epsg(26986))
    assert metric_grid(same, CRS.from_epsg(26986)) == (same, False)
    coarse, res2 = metric_grid(same, CRS.from_epsg(26986), 2.0)
    assert res2 and coarse.shape == (15, 20) and coarse.bounds == same.bounds


def test_covering_window_holds_every_source_pixel_a_strip_overlaps():
    src = RasterGrid(300, 400, Affine(1e-5, 0, -71.146, 0, -1e-5, 42.300), CRS.from_epsg(4326))
    target, _ = metric_grid(src, CRS.from_epsg(32619))
    from geonav.grid import Window
    strip = target.window_grid(Window(100, 0, 20, target.width))
    win = covering_window(strip, src)
    # every strip cell corner, in the source, lies inside the window
    rows, cols = np.meshgrid(np.arange(21), np.arange(0, target.width + 1, 7), indexing="ij")
    t = strip.transform
    X, Y = t.a * cols + t.c, t.e * rows + t.f
    lon, lat = Transformer.from_crs(32619, 4326, always_xy=True).transform(X.ravel(), Y.ravel())
    r, c = src.rowcol(lon, lat)
    inside = src.contains_rowcol(r, c)
    assert ((r[inside] >= win.row_off) & (r[inside] < win.row_off + win.height)).all()
    assert ((c[inside] >= win.col_off) & (c[inside] < win.col_off + win.width)).all()


def test_path_poses_lie_on_the_polyline_every_spacing_and_face_the_next_pose():
    rng = np.random.default_rng(4)
    xy = np.cumsum(rng.normal(size=(40, 2)) * 3.0, axis=0)
    poses, yaw = path_poses(xy, 2.5)
    line = shapely.linestrings(xy)
    assert np.allclose(poses[0], xy[0]) and np.allclose(poses[-1], xy[-1])
    assert max(shapely.distance(line, shapely.points(poses))) < 1e-9
    s = shapely.line_locate_point(line, shapely.points(poses))
    gaps = np.diff(s)
    np.testing.assert_allclose(gaps[:-1], 2.5, atol=1e-9)
    assert 0 < gaps[-1] <= 2.5 + 1e-9
    d = np.diff(poses, axis=0)
    np.testing.assert_allclose(yaw[:-1], np.arctan2(d[:, 1], d[:, 0]))
    assert yaw[-1] == yaw[-2]
    q = yaw_quaternion(yaw)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    np.testing.assert_allclose(2 * np.arctan2(q[:, 3], q[:, 0]), yaw)   # w first, rotation about z
    with pytest.raises(InputError):
        path_poses(xy, 0.0)


def test_yaw_convention_east_is_zero_north_is_half_pi():
    _, yaw = path_poses(np.array([[0.0, 0.0], [0.0, 10.0]]), 20.0)
    assert yaw[0] == pytest.approx(math.pi / 2)
    _, yaw = path_poses(np.array([[0.0, 0.0], [-10.0, 0.0]]), 20.0)
    assert abs(yaw[0]) == pytest.approx(math.pi)


def test_drop_collinear_keeps_the_same_line_with_fewer_vertices():
    # a grid route: straight runs of pixel centres and corners
    xy = np.array([[0, 0], [1, 0], [2, 0], [3, 1], [4, 2], [4, 3], [4, 4], [4, 4], [5, 4]], dtype=float)
    keep = drop_collinear(xy)
    assert xy[keep].tolist() == [[0, 0], [2, 0], [4, 2], [4, 4], [5, 4]]
    a, b = shapely.linestrings(xy), shapely.linestrings(xy[keep])
    assert shapely.hausdorff_distance(a, b) < 1e-12


def test_map_frame_round_trips_and_cells_count_from_the_lower_left():
    grid = RasterGrid(40, 60, Affine(0.5, 0, 229000.0, 0, -0.5, 895020.0), CRS.from_epsg(26986))
    f = MapFrame.of_grid(grid)
    assert (f.origin_x, f.origin_y, f.resolution_m) == (229000.0, 895000.0, 0.5)
    X, Y = grid.xy(39, 0)  # the centre of the lower-left pixel
    x, y = f.to_local(X, Y)
    assert (float(x), float(y)) == (0.25, 0.25)
    assert [int(v) for v in f.cell_of(x, y)] == [0, 0]
    X2, Y2 = f.to_crs(x, y)
    assert (float(X2), float(Y2)) == (float(X), float(Y))
    back = MapFrame.from_dict(f.as_dict())
    assert back == f


def test_grid_convergence_turns_a_true_heading_into_the_frames_yaw():
    """yaw = pi/2 - heading + convergence, checked against the projection itself."""
    from geonav.core.frames import grid_convergence_deg
    crs = CRS.from_epsg(32619)
    lon, lat = -66.0, 45.0  # 3 degrees east of the zone's central meridian
    conv = grid_convergence_deg(crs, lon, lat)
    assert conv == pytest.approx(2.12, abs=0.01)
    tr = Transformer.from_crs(4326, crs, always_xy=True)
    for heading_deg in (0.0, 45.0, 90.0, 200.0):
        from pyproj import Geod
        lon2, lat2, _ = Geod(ellps="WGS84").fwd(lon, lat, heading_deg, 10.0)
        (e0, e1), (n0, n1) = tr.transform([lon, lon2], [lat, lat2])
        yaw = math.atan2(n1 - n0, e1 - e0)
        want = math.pi / 2 - math.radians(heading_deg) + math.radians(conv)
        assert math.remainder(yaw - want, 2 * math.pi) == pytest.approx(0.0, abs=1e-4)
