"""``lrnav-geo dataset`` end to end on the real sample tiles, and its refusals through the CLI."""
import json

import geopandas as gpd
import numpy as np
import pytest
from shapely.geometry import box

from conftest import MA_IMAGE, MA_LABELS, NB1, NB2, NB_CLASSES, NB_LABELS
from geonav.io.datasetfile import read_dataset

MA = [MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building"]
NB = [NB1, NB_LABELS, "--extra-image", NB2, "--class-field", "Cinqclasses", "--classes", NB_CLASSES]


def _coverage(ts, split_codes, shape, image=0):
    """(H, W) count of patch footprints of the given splits covering each pixel (difference array)."""
    h, w = shape
    p = ts.patch_px
    sel = np.isin(ts.split, split_codes) & (ts.image_id == image)
    r0, c0 = ts.rows[sel] - p // 2, ts.cols[sel] - p // 2
    d = np.zeros((h + 1, w + 1), np.int64)
    np.add.at(d, (r0, c0), 1)
    np.add.at(d, (r0 + p, c0), -1)
    np.add.at(d, (r0, c0 + p), -1)
    np.add.at(d, (r0 + p, c0 + p), 1)
    return d.cumsum(0).cumsum(1)[:h, :w]


@pytest.fixture(scope="module")
def ma_sets(tmp_path_factory):
    from geonav_cli.main import cli
    out = tmp_path_factory.mktemp("ma")
    paths = {}
    for method, extra in (("A", []), ("B", ["--background", "other"])):
        paths[method] = out / f"ma_{method}.npz"
        cli([str(a) for a in ["dataset", *MA, "--method", method, *extra, "--split", "halves", "--count", "4000",
                              "--seed", "0", "-o", paths[method]]])  # returns normally on success
    return paths


def test_ma_method_a_and_b_disjoint_footprints(ma_sets):
    for method, path in ma_sets.items():
        ts = read_dataset(path)
        assert ts.method == method and ts.patches.shape[1:] == (3, 29, 29) and ts.patches.dtype == np.uint8
        assert 3900 <= len(ts) <= 4000 and set(np.unique(ts.split)) == {0, 1, 2}
        h, w = ts.meta["images"][0]["height"], ts.meta["images"][0]["width"]
        train = _coverage(ts, [0], (h, w))
        held_out = _coverage(ts, [1, 2], (h, w))
        assert train.any() and held_out.any() and not ((train > 0) & (held_out > 0)).any()
        test_rows = ts.rows[ts.split == 1]
        assert test_rows.min() - 14 >= h // 2  # halves: test patches lie wholly in the bottom half
        # patches really are the image pixels at the stored centres, and x/y are the centres' map coordinates
        import rasterio
        with rasterio.open(MA_IMAGE) as ds:
            img = ds.read()
            xy = ds.xy(int(ts.rows[7]), int(ts.cols[7]))
        r, c = ts.rows[7], ts.cols[7]
        assert (ts.patches[7] == img[:, r - 14:r + 15, c - 14:c + 15]).all()
        assert np.allclose((ts.x[7], ts.y[7]), xy)
        train_px = ts.patches[ts.split == 0].astype(float)
        assert np.allclose(ts.mean, train_px.mean(axis=(0, 2, 3)))


def test_ma_method_b_balanced(ma_sets):
    ts = read_dataset(ma_sets["B"])
    assert ts.class_names == ("building", "other")
    assert ((ts.targets == 1).sum(axis=1) == 1).all()
    for s in (0, 1, 2):
        per_class = (ts.targets[ts.split == s] == 1).sum(axis=0)
        assert per_class[0] == per_class[1] > 0
    counts = ts.meta["counts"]
    assert counts["discarded"]["unlabelled"] == 0  # --background keeps unlabelled centres as 'other'


def test_nb_four_classes_both_methods(tmp_path, run_cli):
    for method in ("A", "B"):
        out = tmp_path / f"nb_{method}.npz"
        code, stdout, err = run_cli("dataset", *NB, "--method", method, "--count", "1200", "--split", "halves",
                                    "-o", out)
        assert code == 0, err
        ts = read_dataset(out)
        assert ts.class_names == ("forest", "water", "road", "building") and set(np.unique(ts.image_id)) == {0, 1}
        d = ts.meta["counts"]["discarded"]
        reasons = ["split_gap", "nodata", "ambiguous"] if method == "A" else \
            ["split_gap", "nodata", "unlabelled", "overspecified"]
        assert set(d) == set(reasons) and d["split_gap"] > 0 and d[reasons[-1]] > 0
        for r in reasons:
            assert r in stdout
        assert "patches per split" in stdout and "forest" in stdout and (tmp_path / f"nb_{method}.png").exists()
        assert ts.meta["counts"]["eligible"] + sum(d.values()) == ts.meta["counts"]["candidates"]
        if method == "B":
            train = ts.targets[ts.split == 0] == 1
            assert len(set(train.sum(axis=0).tolist())) == 1  # same count for all four classes


def test_same_seed_identical_bytes_other_seed_differs(tmp_path, run_cli):
    args = [*NB, "--method", "A", "--count", "800", "--split", "blocks:96", "--no-quicklook"]
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        assert run_cli("dataset", *args, "--seed", seed, "-o", tmp_path / f"{name}.npz")[0] == 0
    a, b, c = ((tmp_path / f"{n}.npz").read_bytes() for n in "abc")
    assert a == b and a != c
    ta, tc = read_dataset(tmp_path / "a.npz"), read_dataset(tmp_path / "c.npz")
    assert not (np.array_equal(ta.rows, tc.rows) and np.array_equal(ta.cols, tc.cols))
    assert not (tmp_path / "a.png").exists()


def test_masks_geotiff_and_pair_give_same_set_as_vector_labels(tmp_path, run_cli):
    for name, image in (("m1.tif", NB1), ("m2.tif", NB2)):
        code, _, err = run_cli("rasterize", image, NB_LABELS, "--class-field", "Cinqclasses", "--classes", NB_CLASSES,
                               "-o", tmp_path / name)
        assert code == 0, err
    common = ["--method", "A", "--count", "600", "--split", "images", "--no-quicklook"]
    assert run_cli("dataset", NB1, "--masks", tmp_path / "m1.tif", "--pair", NB2, tmp_path / "m2.tif", *common,
                   "-o", tmp_path / "m.npz")[0] == 0
    assert run_cli("dataset", *NB, *common, "-o", tmp_path / "v.npz")[0] == 0
    m, v = read_dataset(tmp_path / "m.npz"), read_dataset(tmp_path / "v.npz")
    assert m.class_names == v.class_names
    assert np.array_equal(m.rows, v.rows) and np.array_equal(m.targets, v.targets)
    assert np.array_equal(m.image_id, v.image_id) and np.array_equal(m.patches, v.patches)
    # images split: one whole test image; the other trains, with a calibration strip at its bottom
    codes = [im["split"] for im in m.meta["images"]]
    assert sorted(codes) == [-1, 1]
    test_img = codes.index(1)
    assert (m.split[m.image_id == test_img] == 1).all() and set(m.split[m.image_id != test_img]) == {0, 2}
    msg = _one_line_error(run_cli, NB1, "--masks", tmp_path / "m1.tif", "--classes", "1=forest", "-o", tmp_path / "x.npz")
    assert "masks GeoTIFF" in msg
    msg = _one_line_error(run_cli, NB2, "--masks", tmp_path / "m1.tif", "-o", tmp_path / "x.npz")
    assert "not on the grid" in msg


def test_unlabelled_discard_mode(tmp_path, run_cli):
    out = tmp_path / "d.npz"
    code, stdout, err = run_cli("dataset", *NB, "--unlabelled", "discard:50", "--count", "300", "--no-quicklook",
                                "-o", out)
    assert code == 0, err
    d = read_dataset(out).meta["counts"]["discarded"]
    assert d["unlabelled"] > 0 and "unlabelled" in stdout


# --- refusals: exit 1, one line on stderr ------------------------------------------------------------

def _one_line_error(run_cli, *args):
    code, out, err = run_cli("dataset", *args)
    assert code == 1, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    return lines[0]


@pytest.mark.parametrize("p", ["28", "3"])
def test_bad_patch_px(tmp_path, run_cli, p):
    msg = _one_line_error(run_cli, *MA, "--patch-px", p, "-o", tmp_path / "x.npz")
    assert f"--patch-px {p}" in msg and "odd" in msg


def test_count_too_large_says_how_many(tmp_path, run_cli):
    msg = _one_line_error(run_cli, *NB, "--method", "B", "--count", "10000000", "-o", tmp_path / "x.npz")
    assert "--count 10000000" in msg and "at most" in msg and "patches are possible" in msg
    assert not (tmp_path / "x.npz").exists()


def _synthetic(make_geotiff, tmp_path, size):
    img = make_geotiff(np.full((3, size, size), 100, np.uint8), res=1.0, origin=(500000.0, 6000000.0))
    labels = gpd.GeoDataFrame({"cls": ["1", "2"]},
                              geometry=[box(500002, 6000000 - size + 2, 500010, 6000000 - 2),
                                        box(500012.1, 5999990.1, 500012.3, 5999990.3)],  # between pixel centres
                              crs="EPSG:32633")
    path = tmp_path / "labels.geojson"
    labels.to_file(path, driver="GeoJSON")
    return img, path


def test_class_with_no_pixels(tmp_path, run_cli, make_geotiff):
    img, labels = _synthetic(make_geotiff, tmp_path, 60)
    msg = _one_line_error(run_cli, img, labels, "--class-field", "cls", "--classes", "1=field,2=hut",
                          "--count", "10", "-o", tmp_path / "x.npz")
    assert "'hut'" in msg and "no pixel" in msg


def test_image_smaller_than_patch(tmp_path, run_cli, make_geotiff):
    img, labels = _synthetic(make_geotiff, tmp_path, 20)
    msg = _one_line_error(run_cli, img, labels, "--class-field", "cls", "--classes", "1=field",
                          "--count", "10", "-o", tmp_path / "x.npz")
    assert "20x20 px" in msg and "smaller than one 29x29 patch" in msg


def test_option_refusals(tmp_path, run_cli):
    assert "--split" in _one_line_error(run_cli, *MA, "--split", "quarters", "-o", tmp_path / "x.npz")
    assert "discard:X" in _one_line_error(run_cli, *MA, "--unlabelled", "maybe", "-o", tmp_path / "x.npz")
    assert "two or more" in _one_line_error(run_cli, *MA, "--split", "images", "-o", tmp_path / "x.npz")
    assert "Method B" in _one_line_error(run_cli, *MA, "--method", "B", "--balance", "0.2", "-o", tmp_path / "x.npz")
    assert "--background other" in _one_line_error(run_cli, *MA, "--method", "B", "-o", tmp_path / "x.npz")


def test_nodata_patches_discarded_or_tolerated(tmp_path, run_cli, make_geotiff):
    data = np.full((3, 80, 80), 100, np.uint8)
    data[:, 40:50, 40:50] = 0  # a 10x10 nodata hole
    img = make_geotiff(data, res=1.0, origin=(500000.0, 6000000.0), nodata=0)
    labels = tmp_path / "l.geojson"
    gpd.GeoDataFrame({"cls": ["1"]}, geometry=[box(500005, 5999925, 500030, 5999995)],
                     crs="EPSG:32633").to_file(labels, driver="GeoJSON")
    # one 200-px block covers the image; with seed 0 it is drawn for training, so no split_gap discards
    args = [img, labels, "--class-field", "cls", "--classes", "1=field", "--split", "blocks:200", "--seed", "0",
            "--count", "50", "--no-quicklook"]
    assert run_cli("dataset", *args, "-o", tmp_path / "strict.npz")[0] == 0
    assert run_cli("dataset", *args, "--max-nodata", "0.2", "-o", tmp_path / "loose.npz")[0] == 0
    strict, loose = (read_dataset(tmp_path / f"{n}.npz") for n in ("strict", "loose"))
    centres = np.arange(14, 66)
    overlap = np.clip(np.minimum(centres + 14, 49) - np.maximum(centres - 14, 40) + 1, 0, None)  # per axis
    hole_px = overlap[:, None] * overlap[None, :]
    assert strict.meta["counts"]["discarded"]["split_gap"] == 0
    assert strict.meta["counts"]["discarded"]["nodata"] == np.count_nonzero(hole_px > 0) == 38 * 38
    assert loose.meta["counts"]["discarded"]["nodata"] == np.count_nonzero(hole_px > int(0.2 * 29 * 29))
    assert not (hole_px[strict.rows - 14, strict.cols - 14] > 0).any()
