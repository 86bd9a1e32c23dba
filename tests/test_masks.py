"""geonav.core.masks: burning polygons on a grid (centre rule and all-touched), label bookkeeping."""
import numpy as np
import pytest
import rasterio.features
import shapely
from affine import Affine
from pyproj import CRS

from geonav.core.masks import LabelMasks, LabelSet, burn_geometries, burn_labels
from geonav.errors import ClassNameError, InputError
from geonav.grid import RasterGrid


def _grid(h=6, w=8, res=1.0, x0=100.0, y0=200.0, crs="EPSG:32633"):
    return RasterGrid(h, w, Affine(res, 0, x0, 0, -res, y0), CRS.from_user_input(crs))


def _rio(geoms, grid, all_touched=False):
    return rasterio.features.rasterize(((g, 1) for g in geoms), out_shape=grid.shape,
                                       transform=grid.transform, all_touched=all_touched).astype(bool)


def test_centre_rule_on_a_small_square():
    g = _grid()
    # x 101.6..103.7 covers column centres 102.5, 103.5 -> cols 2, 3; y 196.4..198.4 covers row centres
    # 197.5, 196.5 -> rows 2, 3
    sq = shapely.box(101.6, 196.4, 103.7, 198.4)
    expected = np.zeros((6, 8), bool)
    expected[2:4, 2:4] = True
    np.testing.assert_array_equal(burn_geometries([sq], g), expected)


def test_all_touched_takes_every_pixel_the_square_touches():
    g = _grid()
    sq = shapely.box(101.6, 196.4, 103.7, 198.4)
    expected = np.zeros((6, 8), bool)
    expected[1:4, 1:4] = True  # rows 1..3 (y 199..196), cols 1..3 (x 101..104)
    # a pixel the square only touches along an edge is not burned (as in GDAL)
    np.testing.assert_array_equal(burn_geometries([shapely.box(101, 197, 103, 199)], g, all_touched=True),
                                  burn_geometries([shapely.box(101, 197, 103, 199)], g))
    np.testing.assert_array_equal(burn_geometries([sq], g, all_touched=True), expected)


def test_hole_is_left_out_and_outside_parts_are_clipped():
    g = _grid(10, 10)
    ring = shapely.box(100, 190, 110, 200).difference(shapely.box(103, 193, 107, 197))
    m = burn_geometries([ring, shapely.box(90, 150, 95, 160)], g)
    expected = np.ones((10, 10), bool)
    expected[3:7, 3:7] = False
    np.testing.assert_array_equal(m, expected)
    # a polygon far outside burns nothing and does not fail
    assert not burn_geometries([shapely.box(0, 0, 1, 1)], g).any()


@pytest.mark.parametrize("all_touched", [False, True])
def test_random_polygons_match_rasterio(all_touched):
    rng = np.random.default_rng(7)
    g = _grid(60, 80, res=0.5, x0=1000.0, y0=5000.0)
    geoms = []
    for _ in range(40):
        cx, cy = rng.uniform(995, 1045), rng.uniform(4968, 5005)
        n = rng.integers(3, 9)
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.3, 6.0, n)
        geoms.append(shapely.Polygon(np.c_[cx + rad * np.cos(ang), cy + rad * np.sin(ang)]))
    geoms.append(shapely.Point(1020, 4985).buffer(3).difference(shapely.Point(1020, 4985).buffer(1.5)))
    geoms.append(shapely.MultiPolygon([shapely.box(1001, 4971, 1004, 4974), shapely.box(1030, 4990, 1031, 4995)]))
    for geom in geoms:  # each geometry on its own, then all together
        np.testing.assert_array_equal(burn_geometries([geom], g, all_touched=all_touched),
                                      _rio([geom], g, all_touched))
    np.testing.assert_array_equal(burn_geometries(geoms, g, all_touched=all_touched), _rio(geoms, g, all_touched))


def test_geographic_grid():
    g = RasterGrid(20, 30, Affine(0.001, 0, -66.0, 0, -0.001, 46.0), CRS.from_epsg(4326))
    poly = shapely.Polygon([(-65.99537, 45.99912), (-65.97521, 45.99733), (-65.98466, 45.98307)])
    np.testing.assert_array_equal(burn_geometries([poly], g), _rio([poly], g))
    np.testing.assert_array_equal(burn_geometries([poly], g, all_touched=True), _rio([poly], g, True))


def test_label_bookkeeping_overspecified_unlabelled_and_valid():
    g = _grid(4, 6)
    labels = LabelSet(("a", "b"), (np.array([shapely.box(100, 196, 103, 200)]),  # cols 0..2, all rows
                                    np.array([shapely.box(102, 198, 106, 200)])),  # cols 2..5, rows 0..1
                      crs=g.crs)
    valid = np.ones((4, 6), bool)
    valid[3, 5] = False
    m = burn_labels(labels, g, valid=valid)
    assert m.class_names == ("a", "b")
    expected_a = np.zeros((4, 6), bool); expected_a[:, :3] = True
    expected_b = np.zeros((4, 6), bool); expected_b[:2, 2:] = True
    np.testing.assert_array_equal(m.masks[0], expected_a)
    np.testing.assert_array_equal(m.masks[1], expected_b)
    np.testing.assert_array_equal(m.overspecified, expected_a & expected_b)
    np.testing.assert_array_equal(m.labelled, expected_a | expected_b)
    unl = ~(expected_a | expected_b); unl[3, 5] = False
    np.testing.assert_array_equal(m.unlabelled, unl)
    idx = m.single_class_index()
    assert idx[0, 0] == 0 and idx[0, 4] == 1 and idx[0, 2] == -1 and idx[3, 4] == -1 and idx[3, 5] == -1
    f = m.fractions()
    assert f["a"] == pytest.approx(12 / 23) and f["b"] == pytest.approx(8 / 23)
    assert f["overspecified"] == pytest.approx(2 / 23) and f["unlabelled"] == pytest.approx(5 / 23)


def test_mapping_input_and_progress():
    g = _grid()
    calls = []
    m = burn_labels({"x": [shapely.box(100, 194, 108, 200)], "y": []}, g, progress=lambda d, t: calls.append((d, t)))
    assert m.masks[0].all() and not m.masks[1].any()
    assert calls == [(1, 2), (2, 2)]


def test_label_set_validation():
    with pytest.raises(ClassNameError, match="given twice"):
        LabelSet(("a", "a"), (np.array([]), np.array([])))
    with pytest.raises(ClassNameError, match="no classes"):
        LabelSet((), ())
    with pytest.raises(InputError):
        burn_labels({"a": []}, _grid(), valid=np.ones((2, 2), bool))
    with pytest.raises(InputError):
        LabelMasks(np.zeros((2, 3, 3), bool), ("a",), np.ones((3, 3), bool))
