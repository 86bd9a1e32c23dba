"""geonav.io.vectors: labels from real and synthetic files, class maps, buffering, CRS handling, refusals."""
import logging
import warnings

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import rasterio.features
import shapely
from affine import Affine
from pyproj import CRS, Transformer

from conftest import MA_IMAGE, MA_LABELS, NB1, NB2, NB_CLASSES, NB_LABELS
from geonav.core.masks import burn_labels
from geonav.errors import ClassNameError, ExtentError, InputError, MissingCRS, VectorReadError
from geonav.grid import RasterGrid
from geonav.io.rasters import open_raster
from geonav.io.vectors import parse_class_map, parse_label_files, read_labels, same_crs

NB_NAMES = ("forest", "water", "road", "building")


def _grid_of(path):
    with open_raster(path) as src:
        return src.grid


def _rio_fractions(image, labels, field, values):
    """Independent measurement: plain geopandas + rasterio centre-of-pixel burning."""
    gdf = gpd.read_file(labels)
    with rasterio.open(image) as ds:
        shape, transform = (ds.height, ds.width), ds.transform
        valid = np.all(ds.read_masks() > 0, axis=0)
    out = []
    for v in values:
        geoms = gdf.geometry[gdf[field].astype(str) == str(v)]
        m = rasterio.features.rasterize(((g, 1) for g in geoms), out_shape=shape, transform=transform).astype(bool)
        out.append(m & valid)
    stack = np.stack(out)
    n = valid.sum()
    return [m.sum() / n for m in stack], (valid & ~stack.any(0)).sum() / n, stack


@pytest.mark.parametrize("image, expected, unlabelled", [
    (NB1, (0.105, 0.141, 0.052, 0.038), 0.664),
    (NB2, (0.566, 0.214, 0.006, 0.012), None),
])
def test_nb_aerial_fractions_match_rasterio_and_the_issue(image, expected, unlabelled):
    grid = _grid_of(image)
    labels = read_labels(grid, path=NB_LABELS, class_field="Cinqclasses", classes=NB_CLASSES)
    assert labels.class_names == NB_NAMES
    masks = burn_labels(labels, grid)
    ref, ref_unl, ref_stack = _rio_fractions(image, NB_LABELS, "Cinqclasses", [1, 2, 3, 4])
    np.testing.assert_array_equal(masks.masks, ref_stack)
    fr = masks.fractions()
    for name, exp, r in zip(NB_NAMES, expected, ref):
        assert fr[name] == pytest.approx(r, abs=1e-12)
        assert fr[name] == pytest.approx(exp, abs=0.005)
    assert fr["unlabelled"] == pytest.approx(ref_unl, abs=1e-12)
    if unlabelled is not None:
        assert fr["unlabelled"] == pytest.approx(unlabelled, abs=0.005)


def test_class_order_is_the_order_given_and_values_may_merge():
    grid = _grid_of(NB1)
    ls = read_labels(grid, path=NB_LABELS, class_field="Cinqclasses", classes="4=building,1=veg,5=veg")
    assert ls.class_names == ("building", "veg")
    gdf = gpd.read_file(NB_LABELS)
    assert ls.counts == ((gdf.Cinqclasses == "4").sum(), gdf.Cinqclasses.isin(["1", "5"]).sum())


def test_values_match_as_text_and_as_numbers(tmp_path):
    grid = _grid_of(NB1)
    gdf = gpd.read_file(NB_LABELS)
    gdf["num"] = gdf.Cinqclasses.astype(int)          # integer field
    gdf["flt"] = gdf.Cinqclasses.astype(float)        # real field
    p = tmp_path / "numeric.gpkg"
    gdf.to_file(p)
    base = burn_labels(read_labels(grid, path=NB_LABELS, class_field="Cinqclasses", classes=NB_CLASSES), grid)
    for field, classes in [("num", NB_CLASSES), ("flt", NB_CLASSES), ("Cinqclasses", "1.0=forest,2=water,3=road,4.0=building")]:
        m = burn_labels(read_labels(grid, path=p, class_field=field, classes=classes), grid)
        np.testing.assert_array_equal(m.masks, base.masks)


def test_massachusetts_esri_wkt_is_the_raster_crs_no_warning_no_reprojection(caplog):
    grid = _grid_of(MA_IMAGE)
    file_crs = CRS.from_user_input(gpd.read_file(MA_LABELS).crs)
    assert file_crs.to_wkt() != grid.crs.to_wkt()  # really not byte-identical
    assert same_crs(file_crs, grid.crs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.INFO, logger="geonav"):
            ls = read_labels(grid, label_files=[f"building={MA_LABELS}"])
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert not [r for r in caplog.records if "reproject" in r.getMessage()]
    raw = gpd.read_file(MA_LABELS).geometry.values
    assert ls.counts == (405,)
    assert all(shapely.equals_exact(a, b, 0) for a, b in zip(ls.geometries[0], raw))  # untouched coordinates
    m = burn_labels(ls, grid)
    with rasterio.open(MA_IMAGE) as ds:
        ref = rasterio.features.rasterize(((g, 1) for g in raw), out_shape=ds.shape, transform=ds.transform)
    np.testing.assert_array_equal(m.masks[0], ref.astype(bool))
    assert 0.04 < m.fractions()["building"] < 0.08


def test_labels_in_epsg4326_burn_the_same_mask_up_to_edge_pixels(tmp_path):
    grid = _grid_of(NB2)
    gdf = gpd.read_file(NB_LABELS)
    p = tmp_path / "labels_4326.gpkg"
    gdf.to_crs(4326).to_file(p)
    a = burn_labels(read_labels(grid, path=NB_LABELS, class_field="Cinqclasses", classes=NB_CLASSES), grid)
    lb = read_labels(grid, path=p, class_field="Cinqclasses", classes=NB_CLASSES)
    b = burn_labels(lb, grid)
    diff = a.masks != b.masks
    # pixels touched by a polygon outline (in the original CRS) are the only ones allowed to differ
    edges = np.stack([rasterio.features.rasterize(
        ((shapely.boundary(g), 1) for g in gdf.geometry[gdf.Cinqclasses == v]), out_shape=grid.shape,
        transform=grid.transform, all_touched=True).astype(bool) for v in "1234"])
    assert not (diff & ~edges).any()
    assert diff.sum() <= 0.01 * a.masks.sum()
    # the labels really were in degrees and came back to the raster CRS within millimetres
    assert -70 < gpd.read_file(p).total_bounds[0] < -67  # Baker Lake, N.B., in degrees
    ref = gdf.geometry[gdf.Cinqclasses == "1"].values
    assert max(shapely.hausdorff_distance(lb.geometries[0], ref)) < 0.01


def _line_file(tmp_path, crs, coords, **attrs):
    gdf = gpd.GeoDataFrame(attrs, geometry=[shapely.LineString(c) for c in coords], crs=crs)
    p = tmp_path / "lines.gpkg"
    gdf.to_file(p)
    return p


def test_lines_are_buffered_by_total_width_in_metres(tmp_path):
    grid = RasterGrid(200, 200, Affine(0.5, 0, 500000, 0, -0.5, 6000100), CRS.from_epsg(32633))
    p = _line_file(tmp_path, 32633, [[(500010, 6000050), (500090, 6000050)]], width=[6.0])
    ls = read_labels(grid, label_files=[f"track={p}"], buffer_m=4.0)
    assert ls.geometries[0][0].area == pytest.approx(80 * 4 + np.pi * 2 ** 2, rel=0.01)
    ls = read_labels(grid, label_files=[f"track={p}"], buffer_field="width")
    assert ls.geometries[0][0].area == pytest.approx(80 * 6 + np.pi * 3 ** 2, rel=0.01)
    m = burn_labels(ls, grid)
    assert m.masks[0].sum() * 0.25 == pytest.approx(80 * 6 + np.pi * 9, rel=0.03)


def test_buffer_on_a_geographic_raster_is_in_metres(tmp_path):
    grid = RasterGrid(100, 100, Affine(1e-5, 0, -66.0, 0, -1e-5, 46.0), CRS.from_epsg(4326))
    p = _line_file(tmp_path, 4326, [[(-65.9998, 45.9995), (-65.9992, 45.9995)]])
    ls = read_labels(grid, label_files=[f"track={p}"], buffer_m=4.0)
    g = gpd.GeoSeries(ls.geometries[0], crs=4326).to_crs(32620)
    length = gpd.GeoSeries([shapely.LineString([(-65.9998, 45.9995), (-65.9992, 45.9995)])], crs=4326).to_crs(32620).length[0]
    assert g.area[0] == pytest.approx(length * 4 + np.pi * 4, rel=0.02)


def test_lines_without_a_width_are_refused(tmp_path):
    grid = RasterGrid(200, 200, Affine(0.5, 0, 500000, 0, -0.5, 6000100), CRS.from_epsg(32633))
    p = _line_file(tmp_path, 32633, [[(500010, 6000050), (500090, 6000050)]])
    with pytest.raises(InputError, match="`buffer_m`"):
        read_labels(grid, label_files=[f"track={p}"])


def test_refusals_name_the_file_and_the_fix(tmp_path):
    grid = _grid_of(NB1)
    with pytest.raises(ClassNameError, match=r"no field 'Cinq'.*Cinqclasses"):
        read_labels(grid, path=NB_LABELS, class_field="Cinq", classes=NB_CLASSES)
    with pytest.raises(ClassNameError, match=r"no value '7'; values found: 1, 2, 3, 4, 5"):
        read_labels(grid, path=NB_LABELS, class_field="Cinqclasses", classes="1=forest,7=sand")
    gdf = gpd.read_file(NB_LABELS)
    nocrs = tmp_path / "nocrs.gpkg"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # pyogrio: "crs was not provided" is the point
        gdf.set_crs(None, allow_override=True).to_file(nocrs)
    with pytest.raises(MissingCRS, match=r"nocrs.gpkg has no CRS; pass `labels_crs`"):
        read_labels(grid, path=nocrs, class_field="Cinqclasses", classes=NB_CLASSES)
    ok = read_labels(grid, path=nocrs, class_field="Cinqclasses", classes=NB_CLASSES, labels_crs="EPSG:2953")
    assert ok.counts == (7, 3, 4, 28)
    with pytest.raises(ExtentError, match=r"do not overlap.*label bounds.*raster bounds"):
        read_labels(_grid_of(MA_IMAGE), path=NB_LABELS, class_field="Cinqclasses", classes=NB_CLASSES,
                    require_overlap=True)
    junk = tmp_path / "junk.gpkg"
    junk.write_text("not a geopackage")
    with pytest.raises(VectorReadError, match="junk.gpkg"):
        read_labels(grid, label_files=[f"x={junk}"])
    with pytest.raises(VectorReadError, match="no such file"):
        read_labels(grid, label_files=[f"x={tmp_path / 'missing.shp'}"])
    with pytest.raises(InputError, match="`class_field`"):
        read_labels(grid, path=NB_LABELS)
    with pytest.raises(InputError, match="no labels given"):
        read_labels(grid)


def test_parsers():
    assert parse_class_map("1=forest, 2 = water") == [("1", "forest"), ("2", "water")]
    assert parse_label_files(["building=b.gpkg", ("road", "r.shp")]) == [("building", "b.gpkg"), ("road", "r.shp")]
    for bad in ("1forest", "=x", "1="):
        with pytest.raises(InputError, match="VALUE=NAME"):
            parse_class_map(bad)
    with pytest.raises(InputError, match="NAME=FILE"):
        parse_label_files(["buildings.gpkg"])


def test_multi_layer_file_reads_the_first_layer_without_a_python_warning(tmp_path, caplog):
    grid = _grid_of(NB1)
    p = tmp_path / "two_layers.gpkg"
    gdf = gpd.read_file(NB_LABELS)
    gdf.to_file(p, layer="labels")
    gdf.iloc[:1].to_file(p, layer="other")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ls = read_labels(grid, path=p, class_field="Cinqclasses", classes=NB_CLASSES)
    assert ls.counts == (7, 3, 4, 28)
    assert any("2 layers" in r.getMessage() for r in caplog.records)


def test_bad_labels_crs_text(tmp_path):
    gdf = gpd.read_file(NB_LABELS)
    p = tmp_path / "nocrs.gpkg"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        gdf.set_crs(None, allow_override=True).to_file(p)
    with pytest.raises(InputError, match="`labels_crs` 'EPSG:nope'"):
        read_labels(_grid_of(NB1), path=p, class_field="Cinqclasses", classes=NB_CLASSES, labels_crs="EPSG:nope")


def test_buffer_on_a_web_mercator_raster_is_in_ground_metres(tmp_path):
    # at 60 N one Web Mercator metre is about half a ground metre: a 4 m wide track is ~8 projected metres wide
    x0, y0 = 1_000_000.0, 8_400_000.0
    grid = RasterGrid(400, 400, Affine(0.5, 0, x0, 0, -0.5, y0 + 100), CRS.from_epsg(3857))
    p = _line_file(tmp_path, 3857, [[(x0 + 20, y0 + 50), (x0 + 180, y0 + 50)]])
    ls = read_labels(grid, label_files=[f"track={p}"], buffer_m=4.0)
    poly = ls.geometries[0][0]
    # ground area via a local equal-distance projection (the oracle is pyproj, not our scale helper)
    lon, lat = Transformer.from_crs(3857, 4326, always_xy=True).transform(x0 + 100, y0 + 50)
    local = CRS.from_proj4(f"+proj=aeqd +lat_0={lat} +lon_0={lon} +datum=WGS84 +units=m")
    ground = gpd.GeoSeries([poly], crs=3857).to_crs(local)
    line = gpd.GeoSeries([shapely.LineString([(x0 + 20, y0 + 50), (x0 + 180, y0 + 50)])], crs=3857).to_crs(local)
    assert ground.area[0] == pytest.approx(line.length[0] * 4 + np.pi * 4, rel=0.02)
