"""``lrnav-geo rasterize`` end to end: the mask GeoTIFF, the printed table, the quicklook, every refusal."""
import warnings

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import rasterio.features
import rasterio.windows
import shapely
from affine import Affine
from rasterio.control import GroundControlPoint

from conftest import MA_IMAGE, MA_LABELS, NB1, NB_CLASSES, NB_LABELS
from geonav.errors import InputError
from geonav.io.maskfile import read_masks_tif

NB_ARGS = ("--class-field", "Cinqclasses", "--classes", NB_CLASSES)


def test_nb_aerial_masks_file_has_the_image_grid_and_named_bands(run_cli, tmp_path):
    out, ql = tmp_path / "masks.tif", tmp_path / "masks.png"
    code, stdout, err = run_cli("rasterize", NB1, NB_LABELS, *NB_ARGS, "-o", out, "--quicklook", ql)
    assert code == 0, err
    with rasterio.open(NB1) as img, rasterio.open(out) as m:
        assert (m.width, m.height, m.transform) == (img.width, img.height, img.transform)
        assert m.crs == img.crs
        assert m.descriptions == ("forest", "water", "road", "building", "labelled")
        assert m.dtypes == ("uint8",) * 5 and m.nodata == 255
        assert m.profile["tiled"] and m.profile["compress"] == "deflate"
        data = m.read()
        gdf = gpd.read_file(NB_LABELS)
        for k, v in enumerate("1234"):
            ref = rasterio.features.rasterize(((g, 1) for g in gdf.geometry[gdf.Cinqclasses == v]),
                                              out_shape=img.shape, transform=img.transform)
            np.testing.assert_array_equal(data[k], ref)
        np.testing.assert_array_equal(data[4], data[:4].max(axis=0))
    lines = {ln.split()[0]: ln.split() for ln in stdout.splitlines() if ln.strip()}
    assert float(lines["forest"][-1]) == pytest.approx(0.105, abs=0.005)
    assert float(lines["water"][-1]) == pytest.approx(0.141, abs=0.005)
    assert float(lines["road"][-1]) == pytest.approx(0.052, abs=0.005)
    assert float(lines["building"][-1]) == pytest.approx(0.038, abs=0.005)
    assert float(lines["unlabelled"][-1]) == pytest.approx(0.664, abs=0.005)
    assert "over-specified" in lines
    from PIL import Image
    with Image.open(ql) as im:
        assert im.format == "PNG" and im.width == 280 and im.height >= 341
    masks, grid = read_masks_tif(out)
    assert masks.class_names == ("forest", "water", "road", "building") and grid.shape == (341, 280)
    assert masks.fractions()["forest"] == pytest.approx(float(lines["forest"][-1]), abs=1e-4)


def test_label_per_file_and_all_touched_on_massachusetts(run_cli, tmp_path):
    a, b = tmp_path / "centre.tif", tmp_path / "touched.tif"
    assert run_cli("rasterize", MA_IMAGE, "--label", f"building={MA_LABELS}", "-o", a)[0] == 0
    code, out, err = run_cli("rasterize", MA_IMAGE, "--label", f"building={MA_LABELS}", "-o", b, "--all-touched")
    assert code == 0, err and "all touched" in out
    with rasterio.open(a) as ca, rasterio.open(b) as cb, rasterio.open(MA_IMAGE) as img:
        assert ca.descriptions == ("building", "labelled")
        ma, mb = ca.read(1), cb.read(1)
        raw = gpd.read_file(MA_LABELS).geometry
        ref = rasterio.features.rasterize(((g, 1) for g in raw), out_shape=img.shape, transform=img.transform,
                                          all_touched=True)
    assert (mb >= ma).all() and mb.sum() > ma.sum()
    np.testing.assert_array_equal(mb, ref)


def test_image_nodata_is_nodata_in_every_band(run_cli, make_geotiff, tmp_path):
    data = np.full((3, 20, 30), 100, np.uint8)
    data[:, :, :10] = 0  # left third: no data
    img = make_geotiff(data, nodata=0, res=1.0, origin=(500000.0, 6000020.0))
    lab = tmp_path / "field.gpkg"
    gpd.GeoDataFrame({"kind": ["a"]}, geometry=[shapely.box(500005, 6000000, 500015, 6000020)], crs=32633).to_file(lab)
    out = tmp_path / "m.tif"
    code, stdout, err = run_cli("rasterize", img, lab, "--class-field", "kind", "--classes", "a=field", "-o", out)
    assert code == 0, err
    with rasterio.open(out) as m:
        d = m.read()
    assert (d[:, :, :10] == 255).all()
    assert (d[0, :, 10:15] == 1).all() and (d[0, :, 15:] == 0).all() and (d[1, :, 10:15] == 1).all()
    field_row = [ln for ln in stdout.splitlines() if ln.startswith("field")][0]
    assert float(field_row.split()[-1]) == pytest.approx(5 / 20)  # of the 400 valid pixels, 100 are field


def _gcp_tif(path):
    gcps = [GroundControlPoint(0, 0, 500000, 6000000), GroundControlPoint(0, 10, 500010, 6000000),
            GroundControlPoint(10, 0, 500000, 5999990)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.open(path, "w", driver="GTiff", height=10, width=10, count=3, dtype="uint8") as dst:
            dst.write(np.ones((3, 10, 10), np.uint8))
            dst.gcps = (gcps, "EPSG:32633")
    return path


@pytest.fixture
def odd_inputs(tmp_path, make_geotiff):
    gdf = gpd.read_file(NB_LABELS)
    nocrs = tmp_path / "nocrs_labels.gpkg"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        gdf.set_crs(None, allow_override=True).to_file(nocrs)
    lines = tmp_path / "tracks.gpkg"
    gpd.GeoDataFrame({"c": ["1"]}, geometry=[shapely.LineString([(2332270, 7599500), (2332390, 7599600)])],
                     crs=2953).to_file(lines)
    junk = tmp_path / "junk.gpkg"
    junk.write_text("not a geopackage")
    notimg = tmp_path / "notes.tif"
    notimg.write_text("not an image")
    rot = make_geotiff(np.ones((3, 8, 8), np.uint8), name="rotated.tif",
                       transform=Affine.translation(2332263, 7599627) @ Affine.rotation(10) @ Affine.scale(0.5, -0.5))
    return dict(nocrs_img=make_geotiff(np.ones((3, 8, 8), np.uint8), crs=None, name="nocrs.tif"),
                gcp=_gcp_tif(tmp_path / "gcps.tif"), rot=rot, notimg=notimg, nocrs=nocrs, lines=lines, junk=junk)


REFUSALS = [
    # (id, args builder, fragments that must appear in the one-line message)
    ("raster without CRS", lambda p, o: (p["nocrs_img"], NB_LABELS, *NB_ARGS, "-o", o), ["nocrs.tif", "--crs"]),
    ("GCP-only raster", lambda p, o: (p["gcp"], NB_LABELS, *NB_ARGS, "-o", o), ["gcps.tif", "GCPs", "gdalwarp"]),
    ("rotated raster", lambda p, o: (p["rot"], NB_LABELS, *NB_ARGS, "-o", o), ["rotated.tif", "rotated", "gdalwarp"]),
    ("unopenable raster", lambda p, o: (p["notimg"], NB_LABELS, *NB_ARGS, "-o", o), ["notes.tif", "GDAL cannot open"]),
    ("missing raster", lambda p, o: ("nowhere.tif", NB_LABELS, *NB_ARGS, "-o", o), ["nowhere.tif", "no such file"]),
    ("labels without CRS", lambda p, o: (NB1, p["nocrs"], *NB_ARGS, "-o", o), ["nocrs_labels.gpkg", "--labels-crs"]),
    ("unknown field", lambda p, o: (NB1, NB_LABELS, "--class-field", "Classe", "--classes", NB_CLASSES, "-o", o),
     ["BakerLake_2017_clipped.gpkg", "'Classe'", "Cinqclasses", "--class-field"]),
    ("unknown value", lambda p, o: (NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", "1=forest,9=x", "-o", o),
     ["BakerLake_2017_clipped.gpkg", "'9'", "values found: 1, 2, 3, 4, 5", "--classes"]),
    ("labels off the raster", lambda p, o: (NB1, "--label", f"building={MA_LABELS}", "-o", o),
     ["buildings_22978945_15.gpkg", "do not overlap", "label bounds", "raster bounds"]),
    ("unreadable labels", lambda p, o: (NB1, "--label", f"x={p['junk']}", "-o", o), ["junk.gpkg", "cannot read"]),
    ("bad --classes", lambda p, o: (NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", "1:forest", "-o", o),
     ["'1:forest'", "VALUE=NAME"]),
    ("bad --label", lambda p, o: (NB1, "--label", str(MA_LABELS), "-o", o), ["NAME=FILE"]),
    ("LABELS without a field", lambda p, o: (NB1, NB_LABELS, "-o", o), ["BakerLake_2017_clipped.gpkg", "--class-field"]),
    ("no labels at all", lambda p, o: (NB1, "-o", o), ["no labels given", "--label"]),
    ("band out of range", lambda p, o: (NB1, NB_LABELS, *NB_ARGS, "--bands", "1,2,5", "-o", o),
     ["23322E759967N_clipped_1m_1of2.tif", "[5]", "--bands"]),
    ("lines without width", lambda p, o: (NB1, "--label", f"track={p['lines']}", "-o", o), ["tracks.gpkg", "--buffer-m"]),
    ("reserved class name", lambda p, o: (NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", "1=labelled", "-o", o),
     ["'labelled'", "rename"]),
    ("output folder missing", lambda p, o: (NB1, NB_LABELS, *NB_ARGS, "-o", o.parent / "no" / "m.tif"), ["does not exist"]),
    ("output over the image", lambda p, o: (NB1, NB_LABELS, *NB_ARGS, "-o", NB1), ["overwrite the input image"]),
]


@pytest.mark.parametrize("name, build, fragments", REFUSALS, ids=[r[0] for r in REFUSALS])
def test_refusals_are_one_line_exit_1(run_cli, odd_inputs, tmp_path, name, build, fragments):
    out = tmp_path / "masks.tif"
    code, stdout, err = run_cli("rasterize", *build(odd_inputs, out))
    assert code == 1, (stdout, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    assert not out.exists()


def test_bad_usage_exits_1_in_one_line(run_cli, tmp_path):
    code, _, err = run_cli("rasterize", NB1, NB_LABELS, *NB_ARGS)  # no -o
    assert code == 1 and "-o" in err and len(err.strip().splitlines()) == 1  # README, "Exit status"


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_a_killed_write_leaves_no_file_at_the_target(run_cli, tmp_path, monkeypatch, exc):
    from geonav.io import geotiff

    def boom(self, data, window=None):  # write the first 10 rows, then die
        self._ds.write(data[:, :10].astype(self.dtype), window=rasterio.windows.Window(0, 0, data.shape[2], 10))
        raise exc("killed mid-write")

    monkeypatch.setattr(geotiff.GeoTiffWriter, "write", boom)
    out = tmp_path / "masks.tif"
    code, _, _ = run_cli("rasterize", NB1, NB_LABELS, *NB_ARGS, "-o", out)
    assert code != 0
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary left behind either
    # an existing output survives an interrupted rewrite untouched
    out.write_bytes(b"previous result")
    run_cli("rasterize", NB1, NB_LABELS, *NB_ARGS, "-o", out)
    assert out.read_bytes() == b"previous result"


def test_read_masks_tif_refuses_a_plain_image():
    with pytest.raises(InputError, match="not a mask file"):
        read_masks_tif(NB1)


def test_help_mentions_both_ways(run_cli):
    code, out, _ = run_cli("rasterize", "--help")
    assert code == 0 and "--class-field" in out and "--label" in out and "--quicklook" in out


def test_crs_options_and_line_buffers_through_the_cli(run_cli, make_geotiff, tmp_path):
    # an image without CRS (given with --crs), labels without CRS (given with --labels-crs), a 4 m track
    img = make_geotiff(np.full((3, 40, 40), 90, np.uint8), crs=None, res=1.0, origin=(500000.0, 6000040.0))
    tracks = tmp_path / "tracks.shp"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        gpd.GeoDataFrame({"w": [4.0]}, geometry=[shapely.LineString([(500005, 6000020), (500035, 6000020)])],
                         crs=None).to_file(tracks)
    out = tmp_path / "m.tif"
    args = ("rasterize", img, "--label", f"track={tracks}", "-o", out)
    code, _, err = run_cli(*args, "--buffer-m", "4")
    assert code == 1 and "--crs" in err
    code, _, err = run_cli(*args, "--buffer-m", "4", "--crs", "EPSG:32633")
    assert code == 1 and "tracks.shp has no CRS; pass --labels-crs" in err
    for extra in (("--buffer-m", "4"), ("--buffer-field", "w")):
        code, stdout, err = run_cli(*args, *extra, "--crs", "EPSG:32633", "--labels-crs", "EPSG:32633")
        assert code == 0, err
        masks, grid = read_masks_tif(out)
        assert grid.crs.to_epsg() == 32633
        rows, cols = np.nonzero(masks.masks[0])
        assert set(rows) == {18, 19, 20, 21}                  # 4 m wide around y = 6000020
        assert cols.min() in (3, 4) and cols.max() in (35, 36)  # round caps of radius 2 m


def test_read_masks_tif_keeps_nodata_as_invalid(run_cli, make_geotiff, tmp_path):
    data = np.full((3, 10, 10), 50, np.uint8)
    data[:, :, :3] = 0
    img = make_geotiff(data, nodata=0, res=1.0, origin=(500000.0, 6000010.0))
    lab = tmp_path / "a.geojson"
    gpd.GeoDataFrame({"k": [1]}, geometry=[shapely.box(500000, 6000000, 500010, 6000005)], crs=32633).to_file(lab)
    out = tmp_path / "m.tif"
    assert run_cli("rasterize", img, lab, "--class-field", "k", "--classes", "1=a", "-o", out)[0] == 0
    masks, _ = read_masks_tif(out)
    assert not masks.valid[:, :3].any() and masks.valid[:, 3:].all()
    assert masks.masks[0].sum() == 5 * 7 and masks.fractions()["a"] == pytest.approx(0.5)


@pytest.mark.parametrize("all_touched", [False, True])
def test_block_by_block_equals_whole_image(tmp_path, monkeypatch, all_touched):
    from geonav.pipeline import rasterize as pr
    monkeypatch.setattr(pr, "QUICKLOOK_PX", 300)  # preview step 4 on the 1182 px wide tile
    outs = {}
    for block in (50, 4096):  # 50 -> 48 (a multiple of the preview step), blocks cut through buildings
        out, ql = tmp_path / f"m{block}.tif", tmp_path / f"m{block}.png"
        s = pr.rasterize_labels(MA_IMAGE, out, label_files=[f"building={MA_LABELS}"], all_touched=all_touched,
                                quicklook_path=ql, block_px=block)
        with rasterio.open(out) as ds:
            outs[block] = (ds.read(), s.fractions, np.asarray(__import__("PIL.Image").Image.open(ql)))
    a, b = outs[50], outs[4096]
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    np.testing.assert_array_equal(a[2][18:], b[2][18:])  # below the title strip (file names differ)
    assert a[2].shape == (18 + 226, 296, 3)
