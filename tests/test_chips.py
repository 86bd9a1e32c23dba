"""Chips sets (``dataset --method chips``): regions that never share a pixel, the file against safetensors'
own reader, label rasters and mixed CRSs/GSDs against resampling by hand with GDAL, and bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine

from conftest import MA_IMAGE, MA_LABELS
from geonav.core.chips import IGNORE, NODATA, VALIDATION
from geonav.core.splits import SplitSpec
from geonav.io.chipfile import is_chips_file, read_chips
from geonav.pipeline.chips import ChipsConfig, make_chips
from geonav.pipeline.dataset import ClassOptions, ImagePair

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
AUSTIN = DATA / "inria-austin" / "austin_sample.tif"
AUSTIN_MASK = DATA / "inria-austin" / "austin_sample_buildings_mask.tif"
OAM = DATA / "openaerialmap-buildings"
needs_data = pytest.mark.skipif(not AUSTIN.exists(), reason=f"{DATA} (the shared data) is not here")


@pytest.fixture(scope="module")
def ma_chips(tmp_path_factory):
    out = tmp_path_factory.mktemp("chips") / "ma.lrchips"
    make_chips([ImagePair(str(MA_IMAGE), str(MA_LABELS))], ClassOptions(class_field="class", classes="1=building"),
               ChipsConfig(chip_px=128, background="other"), out)
    return out


def test_splits_never_share_a_pixel_and_halves_keep_test_below(ma_chips):
    cs = read_chips(ma_chips)
    with rasterio.open(MA_IMAGE) as src:
        h, w = src.height, src.width
        image = src.read()
    owner = np.full((h + 128, w + 128), -1, np.int8)
    for n in range(len(cs)):
        r, c = int(cs.rows[n]), int(cs.cols[n])
        used = np.asarray(cs.labels[n]) != NODATA
        block = owner[r:r + 128, c:c + 128]
        assert not (block[used] >= 0).any(), "a pixel appears in two chips"
        block[used] = cs.split[n]
        # the pixels are the image's own, untouched where used, 0 where blanked
        ih, iw = min(128, h - r), min(128, w - c)
        px = np.asarray(cs.pixels[n])
        assert np.array_equal(px[:, :ih, :iw][:, used[:ih, :iw]], image[:, r:r + ih, c:c + iw][:, used[:ih, :iw]])
        assert not px[:, ~used].any()
    owner = owner[:h, :w]
    half = h // 2
    assert set(np.unique(owner[half:])) <= {-1, 1}          # the bottom half is test only
    assert 1 not in set(np.unique(owner[:half]))            # and the top half never test
    counts = {k: int((cs.split == code).sum()) for k, code in (("train", 0), ("test", 1), ("calibration", 2),
                                                               ("validation", VALIDATION))}
    assert all(v > 0 for v in counts.values()), counts
    assert cs.meta["counts"]["chips"] == counts


def test_labels_follow_the_method_b_rules_per_pixel(ma_chips):
    """Burn the labels independently with rasterio (GDAL) and compare with every chip's labels."""
    import geopandas as gpd
    from rasterio.features import rasterize
    cs = read_chips(ma_chips)
    with rasterio.open(MA_IMAGE) as src:
        shapes = gpd.read_file(MA_LABELS).to_crs(src.crs).geometry
        burnt = rasterize(((g, 1) for g in shapes), out_shape=src.shape, transform=src.transform, fill=0)
        valid = src.read_masks(1) > 0
    expect = np.where(burnt == 1, 0, 1).astype(np.uint8)  # building 0, other (background) 1
    expect[~valid] = NODATA
    for n in range(len(cs)):
        r, c = int(cs.rows[n]), int(cs.cols[n])
        lab = np.asarray(cs.labels[n])
        ih, iw = min(128, expect.shape[0] - r), min(128, expect.shape[1] - c)
        used = lab[:ih, :iw] != NODATA
        assert np.array_equal(lab[:ih, :iw][used], expect[r:r + ih, c:c + iw][used])
    assert cs.class_names == ("building", "other")
    assert not (np.asarray(cs.labels) == IGNORE).any()  # a background class labels every valid pixel


def test_file_reads_the_same_through_safetensors(ma_chips):
    from safetensors.numpy import load_file
    cs = read_chips(ma_chips)
    raw = load_file(str(ma_chips))
    for k in ("pixels", "labels", "image_id", "area_id", "split", "rows", "cols"):
        assert np.array_equal(raw[k], np.asarray(getattr(cs, k))), k
    assert isinstance(cs.pixels, np.memmap)  # streamed from disk, not read whole
    assert is_chips_file(ma_chips) and not is_chips_file(MA_IMAGE)
    area = cs.meta["areas"][0]
    assert area["name"] == "22978945_15" and area["footprint"]["type"] == "Polygon"
    # the area's pixels per class count every labelled pixel of the image, kept in a chip or not
    assert area["pixels_per_class"][0] >= int((np.asarray(cs.labels) == 0).sum()) > 0


def test_area_balance_bookkeeping_and_areas_split(tmp_path):
    """Two areas: ``--split areas`` puts whole areas in one split; every chip knows its image and area."""
    a = str(MA_IMAGE)
    pairs = [ImagePair(a, str(MA_LABELS), "east"), ImagePair(a, str(MA_LABELS), "west")]
    out = tmp_path / "two.lrchips"
    make_chips(pairs, ClassOptions(class_field="class", classes="1=building"),
               ChipsConfig(chip_px=128, background="other", split=SplitSpec("areas", calibration_share=0.0)), out)
    cs = read_chips(out)
    assert [x["name"] for x in cs.meta["areas"]] == ["east", "west"]
    assert set(np.asarray(cs.area_id)) == {0, 1} and np.array_equal(cs.area_id, cs.image_id)
    test_areas = set(np.asarray(cs.area_id)[np.asarray(cs.split) == 1])
    assert len(test_areas) == 1
    assert not (set(np.asarray(cs.area_id)[np.asarray(cs.split) == 0]) & test_areas)


@needs_data
def test_label_raster_and_gsd_equal_resampling_by_hand_with_gdal(tmp_path):
    """Austin (0.3 m, a 0/255 label raster) at 0.6 m: the chips hold exactly what gdalwarp gives (average for
    the image, mode for the labels, on the grid aligned with the image's corner)."""
    from rasterio.warp import Resampling, reproject
    out = tmp_path / "au.lrchips"
    make_chips([ImagePair(str(AUSTIN), str(AUSTIN_MASK))], ClassOptions(classes="255=building"),
               ChipsConfig(chip_px=128, background="other", gsd_m=0.6), out)
    cs = read_chips(out)
    from geonav.core.gsd import grid_at_gsd
    from geonav.io.rasters import grid_of
    with rasterio.open(AUSTIN) as src, rasterio.open(AUSTIN_MASK) as lab:
        target = grid_at_gsd(grid_of(src), 0.6)  # 0.6 ground metres (UTM's scale factor: not 0.6 CRS units)
        t, h, w = target.transform, target.height, target.width
        img = np.zeros((3, h, w), np.uint8)
        reproject(src.read(), img, src_transform=src.transform, src_crs=src.crs, dst_transform=t, dst_crs=src.crs,
                  resampling=Resampling.average)
        lb = np.zeros((h, w), np.uint8)
        reproject(lab.read(1), lb, src_transform=lab.transform, src_crs=lab.crs, dst_transform=t, dst_crs=lab.crs,
                  resampling=Resampling.mode)
    assert cs.meta["images"][0]["height"] == h and cs.meta["images"][0]["width"] == w
    expect = np.where(lb == 255, 0, 1)
    for n in range(len(cs)):
        r, c = int(cs.rows[n]), int(cs.cols[n])
        ih, iw = min(128, h - r), min(128, w - c)
        used = np.asarray(cs.labels[n])[:ih, :iw] != NODATA
        assert np.array_equal(np.asarray(cs.labels[n])[:ih, :iw][used], expect[r:r + ih, c:c + iw][used])
        assert np.array_equal(np.asarray(cs.pixels[n])[:, :ih, :iw][:, used], img[:, r:r + ih, c:c + iw][:, used])


@needs_data
def test_mixed_crs_gsd_and_label_kinds_in_one_set(tmp_path, run_cli):
    """Web Mercator mosaic + EPSG:4326 labels, Austin's label raster, Massachusetts with an ESRI WKT: one set at
    the median GSD, said once; a list file gives each pair its own class field and value map."""
    lst = tmp_path / "pairs.txt"
    lst.write_text(f"# image labels area options\n{OAM / 'kampala_0.tif'} {OAM / 'kampala_0_buildings.gpkg'} kampala "
                   f"field=class classes=1=building\n"
                   f"{AUSTIN} {AUSTIN_MASK} austin classes=255=building\n"
                   f"{MA_IMAGE} {MA_LABELS} massachusetts field=class classes=1=building\n")
    out = tmp_path / "mix.lrchips"
    code, stdout, err = run_cli("dataset", "--list", lst, "--method", "chips", "--background", "other", "--chip-px", "96",
                                "--split", "areas", "-o", out, "--no-quicklook")
    assert code == 0, err
    assert err.count("resampled to their median") == 1, err  # said once
    cs = read_chips(out)
    assert [a["name"] for a in cs.meta["areas"]] == ["kampala", "austin", "massachusetts"]
    gsd = cs.meta["gsd_m"]
    assert all(abs(im["gsd_m"] - gsd) / gsd < 0.02 for im in cs.meta["images"])
    assert "3 area(s)" in stdout and "kampala" in stdout


def _grid_image(path, h, w, res, value=100, crs="EPSG:32633"):
    prof = dict(driver="GTiff", height=h, width=w, count=3, dtype="uint8", crs=crs,
                transform=Affine(res, 0, 500000.0, 0, -res, 6000000.0))
    rng = np.random.default_rng(0)
    with rasterio.open(path, "w", **prof) as dst:
        dst.write(rng.integers(0, 255, (3, h, w), dtype=np.uint8))
    return str(path)


def _labels(path, features, crs="EPSG:32633"):
    path.write_text(json.dumps({"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": crs}},
                                "features": [{"type": "Feature", "properties": {"class": c},
                                              "geometry": {"type": "Polygon", "coordinates": [ring]}}
                                             for c, ring in features]}))
    return str(path)


def _square(x0, y0, s):
    return [[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s], [x0, y0]]


def _one_error(code, err, *needles):
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("error:"), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_bad_input_one_line_and_nothing_written(tmp_path, run_cli):
    img = _grid_image(tmp_path / "img.tif", 200, 200, 1.0)
    lab = _labels(tmp_path / "lab.geojson", [(1, _square(500050, 5999850, 40)), (2, _square(400000, 5000000, 10))])
    out = tmp_path / "c.lrchips"
    base = ["dataset", img, lab, "--class-field", "class", "--method", "chips", "--background", "other", "-o", out]
    # chips larger than the image
    _one_error(*run_cli(*base, "--classes", "1=building", "--chip-px", "256")[::2], "img.tif", "256 px chip", "--chip-px")
    # an image with no pixel of a class (water lies far away from the image)
    code, _, err = run_cli(*base, "--classes", "1=building,2=water", "--chip-px", "64")
    assert code == 1 and "'water'" in err and "cover no pixel" in err and "error:" in err.strip().splitlines()[-1]
    # GSDs more than 4x apart without --gsd
    coarse = _grid_image(tmp_path / "coarse.tif", 60, 60, 5.0)
    _one_error(*run_cli(*base, "--classes", "1=building", "--chip-px", "32", "--pair", coarse, lab)[::2], "4x", "--gsd")
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".c.")]


def test_label_raster_bad_input(tmp_path, run_cli):
    img = _grid_image(tmp_path / "img.tif", 96, 96, 1.0)
    mask = np.zeros((96, 96), np.uint8)
    mask[10:40, 10:40] = 255
    prof = dict(driver="GTiff", height=96, width=96, count=1, dtype="uint8", crs="EPSG:32633",
                transform=Affine(1.0, 0, 500000.0, 0, -1.0, 6000000.0))
    with rasterio.open(tmp_path / "mask.tif", "w", **prof) as dst:
        dst.write(mask, 1)
    with rasterio.open(tmp_path / "shifted.tif", "w", **dict(prof, transform=Affine(1.0, 0, 500010.0, 0, -1.0, 6000000.0))) as dst:
        dst.write(mask, 1)
    out = tmp_path / "c.lrchips"
    base = ["dataset", img, "--method", "chips", "--background", "other", "--chip-px", "32", "-o", out]
    _one_error(*run_cli(*base[:2], tmp_path / "shifted.tif", *base[2:], "--classes", "255=building")[::2],
               "shifted.tif", "not on the grid")
    _one_error(*run_cli(*base[:2], tmp_path / "mask.tif", *base[2:], "--classes", "254=building")[::2],
               "254", "--classes")
    code, _, err = run_cli(*base[:2], tmp_path / "mask.tif", *base[2:], "--classes", "255=building")
    assert code == 0, err
    assert read_chips(out).class_names == ("building", "other")


def test_too_little_disk_is_refused_before_writing(tmp_path, run_cli, monkeypatch):
    import shutil
    from collections import namedtuple
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 1000, 1000))
    out = tmp_path / "c.lrchips"
    _one_error(*run_cli("dataset", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building", "--method",
                        "chips", "--background", "other", "--chip-px", "128", "-o", out, "--no-quicklook")[::2],
               "GB", "free", "--count")
    assert not out.exists()


def test_default_method_follows_the_output_name(tmp_path, run_cli):
    """No --method: a .npz output is a Method A patch set (as before chips existed), anything else a chips set."""
    from geonav.io.datasetfile import read_dataset
    args = ["dataset", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building", "--no-quicklook"]
    code, out, err = run_cli(*args, "--background", "other", "--chip-px", "128", "-o", tmp_path / "set.lrchips")
    assert code == 0, err
    assert is_chips_file(tmp_path / "set.lrchips") and "chips of 128x128 px" in out
    code, out, err = run_cli(*args, "--count", "300", "-o", tmp_path / "set.npz")
    assert code == 0, err
    assert read_dataset(tmp_path / "set.npz").method == "A"


def test_training_draws_evenly_over_areas(monkeypatch):
    """Area A holds 9 times the chips of area B: balanced draws take about as many crops from each, unbalanced
    ones follow the chip counts."""
    import geonav.ml.train_chips as tc
    from geonav.ml.context import ContextArchitecture, ContextNet
    rng = np.random.default_rng(0)
    n_a, n_b = 27, 3
    px = rng.integers(0, 255, (n_a + n_b, 3, 32, 32)).astype(np.uint8)
    lab = (px.mean(1) > 127).astype(np.uint8)
    area = np.r_[np.zeros(n_a, int), np.ones(n_b, int)]
    seen = []
    real = tc.chip_inputs

    def spy(data, idx, *a, **k):
        if a:  # training crops (validation reads whole chips without offsets)
            seen.extend(int(data.area_id[data.chip(int(i))]) for i in idx)
        return real(data, idx, *a, **k)

    monkeypatch.setattr(tc, "chip_inputs", spy)
    data = tc.ChipData(px, lab, np.zeros(n_a + n_b, int), area, np.full((1, 3), 127.0), np.full((1, 3), 74.0))
    for balance, expect in ((True, 0.5), (False, n_b / (n_a + n_b))):
        seen.clear()
        cfg = tc.ChipTrainConfig(epochs=1, steps_per_epoch=50, batch=8, crop_px=16, device="cpu", threads=1,
                                 area_balance=balance)
        tc.train_context(ContextNet(ContextArchitecture(widths=(4, 8))), data, data, config=cfg)
        share_b = np.mean(np.asarray(seen) == 1)
        assert len(seen) == 400 and abs(share_b - expect) < 0.07, (balance, share_b)


def test_model_records_its_training_areas(tmp_path):
    """Footprints against rasterio's own transform of the image bounds; pixel counts per class; colour stats."""
    from rasterio.warp import transform_bounds
    from shapely.geometry import box, shape
    from geonav import load_model
    from geonav.ml.train_chips import ChipTrainConfig
    from geonav.pipeline.train_context import train_context_model
    chips = tmp_path / "ma.lrchips"
    make_chips([ImagePair(str(MA_IMAGE), str(MA_LABELS), "boston")], ClassOptions(class_field="class", classes="1=building"),
               ChipsConfig(chip_px=128, background="other"), chips)
    train_context_model(chips, tmp_path / "m.lrnav", widths=(4, 8, 8, 8),
                        config=ChipTrainConfig(epochs=1, steps_per_epoch=1, device="cpu", threads=1))
    areas = load_model(tmp_path / "m.lrnav").meta["areas"]
    assert [a["name"] for a in areas] == ["boston"]
    with rasterio.open(MA_IMAGE) as src:
        expect = box(*transform_bounds(src.crs, "EPSG:4326", *src.bounds, densify_pts=21))
        px = src.read()
        valid = src.read_masks(1) > 0
    got = shape(areas[0]["footprint"])
    assert got.symmetric_difference(expect).area < 0.01 * expect.area
    assert np.allclose(areas[0]["mean"], px[:, valid].mean(1), rtol=1e-6)
    cs = read_chips(chips)
    assert areas[0]["pixels_per_class"] == cs.meta["areas"][0]["pixels_per_class"]
    assert sum(areas[0]["pixels_per_class"]) == int(valid.sum())  # every valid pixel: a building or other
