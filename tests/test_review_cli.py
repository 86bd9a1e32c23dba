"""Review findings, through the CLI: user mistakes that used to destroy inputs or give silently wrong output.

Each case: exit 1, one line on stderr starting with ``error:`` that names the file/value and the fix, and the
inputs left byte-identical.
"""
import os
import signal
import warnings

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import shapely

from classify_helpers import make_bundle, smooth_image, write_image
from conftest import MA_IMAGE, MA_LABELS
from geonav.io.atomic import atomic_path

MA_CLASSES = ("--class-field", "class", "--classes", "1=building")


def _refused(run_cli, *args, must=()):
    code, out, err = run_cli(*args)
    assert code == 1, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for frag in must:
        assert frag in lines[0], (frag, lines[0])
    return lines[0]


@pytest.fixture
def image(small_image):
    return small_image(60, 70)


@pytest.fixture
def ma_shapefile(tmp_path):
    path = tmp_path / "lab.shp"
    gpd.read_file(MA_LABELS).to_file(path)
    return path


# --- an output never replaces an input ----------------------------------------------------------------

def test_rasterize_refuses_to_overwrite_the_shapefile_or_its_sidecars(run_cli, ma_shapefile, tmp_path):
    before = {p: p.read_bytes() for p in tmp_path.iterdir()}
    for target in ("lab.shp", "lab.dbf"):
        _refused(run_cli, "rasterize", MA_IMAGE, ma_shapefile, *MA_CLASSES, "-o", tmp_path / target,
                 must=(target, "would overwrite the labels", "lab.shp", "another output name"))
    _refused(run_cli, "rasterize", MA_IMAGE, ma_shapefile, *MA_CLASSES, "-o", tmp_path / "m.tif",
             "--quicklook", tmp_path / "m.tif", must=("-o and --quicklook both name",))
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_dataset_refuses_to_overwrite_labels_and_the_same_image_twice_for_split_images(run_cli, ma_shapefile,
                                                                                     tmp_path):
    before = ma_shapefile.read_bytes()
    _refused(run_cli, "dataset", MA_IMAGE, ma_shapefile, *MA_CLASSES, "-o", ma_shapefile, "--no-quicklook",
             must=("would overwrite the labels",))
    assert ma_shapefile.read_bytes() == before
    # the same file under another spelling: train and test would be the same pixels
    alias = os.path.join(os.path.dirname(MA_IMAGE), "..", os.path.basename(os.path.dirname(MA_IMAGE)),
                         os.path.basename(MA_IMAGE))
    _refused(run_cli, "dataset", MA_IMAGE, ma_shapefile, *MA_CLASSES, "--extra-image", alias, "--split", "images",
             "-o", tmp_path / "d.npz", must=("--split images", "given twice", "same pixels"))
    assert not (tmp_path / "d.npz").exists()


def test_classify_costmap_route_refuse_to_overwrite_their_inputs(run_cli, model, image, tmp_path):
    model_bytes, image_bytes = model.read_bytes(), open(image, "rb").read()
    _refused(run_cli, "classify", model, image, "-o", model, must=("would overwrite the model",))
    _refused(run_cli, "classify", model, image, "-o", image, must=("would overwrite the input image",))
    _refused(run_cli, "classify", model, image, "-o", tmp_path / "x.tif", "--cost", tmp_path / "x.tif",
             must=("-o and --cost both name",))
    assert model.read_bytes() == model_bytes and open(image, "rb").read() == image_bytes
    assert run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
                   "--device", "cpu")[0] == 0
    probs, cost = (tmp_path / "p.tif").read_bytes(), (tmp_path / "c.tif").read_bytes()
    _refused(run_cli, "costmap", tmp_path / "p.tif", "-o", tmp_path / "p.tif",
             must=("would overwrite the probability GeoTIFF",))
    with rasterio.open(tmp_path / "c.tif") as ds:
        x, y = ds.xy(30, 30)
    _refused(run_cli, "route", tmp_path / "c.tif", "--waypoints-crs", "EPSG:32633", "--start", f"{x},{y}",
             "--goal", f"{x + 10},{y - 10}", "-o", tmp_path / "c.tif", must=("would overwrite the cost raster",))
    assert (tmp_path / "p.tif").read_bytes() == probs and (tmp_path / "c.tif").read_bytes() == cost


# --- silently wrong outputs, now refused ------------------------------------------------------------------

def test_one_class_value_with_two_names_is_refused(run_cli, tmp_path):
    _refused(run_cli, "rasterize", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building,1=roof",
             "-o", tmp_path / "m.tif", must=("'1'", "two names", "'building'", "'roof'"))
    assert not (tmp_path / "m.tif").exists()


def test_geojson_without_crs_holding_projected_coordinates(run_cli, tmp_path):
    """GeoJSON without a crs member is lon/lat (RFC 7946); projected numbers in one must not be 'reprojected'."""
    gdf = gpd.read_file(MA_LABELS)
    path = tmp_path / "nocrs.geojson"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gdf.set_crs(None, allow_override=True).to_file(path, driver="GeoJSON")
    _refused(run_cli, "rasterize", MA_IMAGE, path, *MA_CLASSES, "-o", tmp_path / "m.tif",
             must=("nocrs.geojson", "not longitude/latitude", "--labels-crs"))
    code, _, err = run_cli("rasterize", MA_IMAGE, path, *MA_CLASSES, "--labels-crs", "EPSG:26986",
                           "-o", tmp_path / "m.tif")
    assert code == 0, err
    assert run_cli("rasterize", MA_IMAGE, MA_LABELS, *MA_CLASSES, "-o", tmp_path / "ref.tif")[0] == 0
    with rasterio.open(tmp_path / "m.tif") as a, rasterio.open(tmp_path / "ref.tif") as b:
        assert np.array_equal(a.read(), b.read()) and a.read(1).sum() > 1000


def test_empty_label_layer_says_so(run_cli, tmp_path):
    empty = tmp_path / "empty.gpkg"
    gpd.read_file(MA_LABELS).iloc[:0].to_file(empty)
    _refused(run_cli, "rasterize", MA_IMAGE, empty, *MA_CLASSES, "-o", tmp_path / "m.tif",
             must=("empty.gpkg", "holds no features"))


@pytest.mark.parametrize("dtype, scale, what", [("uint16", 256, "far wider than"), ("float32", 1 / 255, "far below")])
def test_classify_refuses_images_outside_the_models_value_range(run_cli, model, tmp_path, dtype, scale, what):
    data = (smooth_image(60, 70).astype(np.float64) * scale).astype(dtype)
    img = write_image(tmp_path / f"{dtype}.tif", data)
    _refused(run_cli, "classify", model, img, "-o", tmp_path / "p.tif",
             must=(f"{dtype}.tif: band 1", what, "(uint8) the model was trained on", "rescale"))
    assert not (tmp_path / "p.tif").exists()
    code, out, err = run_cli("classify", model, img, "-o", tmp_path / "p.tif", "--rescale", f"{1 / scale!r}",
                             "--device", "cpu")
    assert code == 0, err


def test_route_and_estimate_refuse_a_probability_or_multiband_raster(run_cli, model, image, tmp_path):
    assert run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--device", "cpu")[0] == 0
    with rasterio.open(tmp_path / "p.tif") as ds:
        x, y = ds.xy(30, 30)
    pts = ("--waypoints-crs", "EPSG:32633", "--start", f"{x},{y}", "--goal", f"{x + 10},{y - 10}")
    _refused(run_cli, "route", tmp_path / "p.tif", *pts, "-o", tmp_path / "r.geojson",
             must=("p.tif is a probability GeoTIFF", "lrnav-geo costmap"))
    _refused(run_cli, "route", image, *pts, "-o", tmp_path / "r.geojson", must=("img.tif is 3 bands",))
    assert run_cli("costmap", tmp_path / "p.tif", "-o", tmp_path / "c.tif")[0] == 0
    assert run_cli("route", tmp_path / "c.tif", *pts, "-o", tmp_path / "r.geojson")[0] == 0
    _refused(run_cli, "estimate", tmp_path / "r.geojson", tmp_path / "p.tif", must=("probability GeoTIFF",))
    _refused(run_cli, "route", tmp_path / "c.tif", *pts, "--margin-m", "-5", "-o", tmp_path / "r2.geojson",
             must=("--margin-m -5", ">= 0"))


# --- odd but valid inputs: no Python warning on the terminal -----------------------------------------------

def test_nodata_and_alpha_together_warn_once_through_logging_not_a_python_warning(tmp_path, recwarn):
    from geonav.io.rasters import open_raster, read_window
    from geonav.grid import Window
    path = tmp_path / "rgba.tif"
    data = np.full((4, 40, 40), 100, np.uint8)
    data[:, :5] = 0
    with rasterio.open(path, "w", driver="GTiff", height=40, width=40, count=4, dtype="uint8", crs="EPSG:32633",
                       transform=rasterio.transform.from_origin(500000, 6000000, 1, 1), nodata=0,
                       photometric="RGB", alpha="YES") as dst:
        dst.write(data)
    with open_raster(path) as src:
        assert src.bands == (1, 2, 3)
        _, valid = read_window(src.dataset, Window(0, 0, 40, 40), bands=src.bands)
    assert not valid[:5].any() and valid[5:].all()
    assert not [w for w in recwarn if "shadow" in str(w.message).lower()]


# --- a killed run (SIGTERM: kill, a scheduler's time limit) leaves no temporary ----------------------------

def test_sigterm_inside_atomic_path_removes_the_temporary(tmp_path):
    target = tmp_path / "out.tif"
    with pytest.raises(SystemExit) as exc:
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half")
            os.kill(os.getpid(), signal.SIGTERM)
    assert exc.value.code == 128 + signal.SIGTERM
    assert os.listdir(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is only held while writing


# --- coverage the issue asks for that had no test through the CLI ------------------------------------------

def test_jpeg_with_a_world_file_needs_crs_then_matches_the_geotiff_grid(run_cli, tmp_path):
    from PIL import Image
    with rasterio.open(MA_IMAGE) as src:
        data, t = src.read(), src.transform
    Image.fromarray(np.moveaxis(data, 0, -1)).save(tmp_path / "ortho.jpg", quality=95)
    # a world file gives the centre of the top-left pixel
    (tmp_path / "ortho.jgw").write_text(f"{t.a}\n0\n0\n{t.e}\n{t.c + t.a / 2}\n{t.f + t.e / 2}\n")
    _refused(run_cli, "rasterize", tmp_path / "ortho.jpg", MA_LABELS, *MA_CLASSES, "-o", tmp_path / "m.tif",
             must=("ortho.jpg has no CRS", "--crs"))
    code, _, err = run_cli("rasterize", tmp_path / "ortho.jpg", MA_LABELS, *MA_CLASSES, "--crs", "EPSG:26986",
                           "-o", tmp_path / "m.tif")
    assert code == 0, err
    with rasterio.open(tmp_path / "m.tif") as m:
        assert m.crs.to_epsg() == 26986 and m.transform.almost_equals(t) and m.shape == data.shape[1:]


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="refusal only without a CUDA device")
def test_classify_device_cuda_without_cuda_is_one_line(run_cli, model, image, tmp_path):
    _refused(run_cli, "classify", model, image, "-o", tmp_path / "p.tif", "--device", "cuda",
             must=("--device cuda", "--device cpu"))


def test_an_all_nodata_image_is_refused_not_written_as_an_all_nodata_file(run_cli, model, tmp_path):
    """A wrong nodata value (here 0 on a black image) must not give silently empty outputs."""
    img = write_image(tmp_path / "black.tif", np.zeros((3, 60, 70), np.uint8), nodata=0)
    _refused(run_cli, "classify", model, img, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
             "--profile", _thesis_profile(tmp_path), must=("black.tif", "nothing was classified", "nodata"))
    with rasterio.open(img) as ds:
        x0, y0 = ds.xy(5, 5)
        x1, y1 = ds.xy(40, 40)
    labels = tmp_path / "l.geojson"
    gpd.GeoDataFrame({"c": [1]}, geometry=[shapely.box(x0, y1, x1, y0)], crs="EPSG:32633").to_file(labels)
    _refused(run_cli, "rasterize", img, labels, "--class-field", "c", "--classes", "1=field", "-o",
             tmp_path / "m.tif", must=("black.tif", "every pixel is nodata"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["black.tif", "l.geojson", "mission.toml", "model.lrnav"]


def _thesis_profile(tmp_path):
    p = tmp_path / "mission.toml"
    p.write_text("[cost]\nc_unknown = 30.0\nc_min = 1.0\n[cost.weights]\n"
                 "building = 30.0\nroad = -30.0\ngrass = -20.0\ndebris = 20.0\n")
    return p


def test_a_text_or_model_file_as_dataset_is_named_plainly(run_cli, model, tmp_path):
    txt = tmp_path / "notes.npz"
    txt.write_text("hello\n")
    for path in (txt, model):  # used to quote numpy's "contains pickled (object) data ... allow_pickle"
        msg = _refused(run_cli, "train", path, "-o", tmp_path / "x.lrnav",
                       must=(path.name, "not a readable .npz training set", "not a zip archive", "lrnav-geo dataset"))
        assert "pickle" not in msg


def test_a_second_output_in_a_missing_folder_is_refused_before_the_first_is_written(run_cli, tmp_path):
    _refused(run_cli, "rasterize", MA_IMAGE, MA_LABELS, *MA_CLASSES, "-o", tmp_path / "m.tif",
             "--quicklook", tmp_path / "no" / "q.png", must=("q.png", "output folder", "does not exist"))
    assert not (tmp_path / "m.tif").exists()


def test_train_evaluate_calibrate_refuse_to_overwrite_the_training_set(tmp_path, run_cli):
    """-o / --json naming the dataset would destroy it: refused before any work, file untouched."""
    ds = tmp_path / "ds.npz"
    ds.write_bytes(b"not really a dataset, but it must survive")
    model = tmp_path / "m.lrnav"
    model.write_bytes(b"x")
    for args in (("train", ds, "-o", ds), ("train", ds, "-o", model, "--json", ds),
                 ("calibrate", model, ds, "-o", ds), ("evaluate", model, ds, "--json", ds)):
        code, _, err = run_cli(*args)
        assert code == 1, args
        assert err.startswith("error:") and len(err.strip().splitlines()) == 1, err
        assert ds.read_bytes() == b"not really a dataset, but it must survive"


def test_train_names_the_bad_option(tmp_path, run_cli):
    from synthetic_training import write_synthetic

    ds = write_synthetic(tmp_path / "sq.npz", 60, "A")
    code, _, err = run_cli("train", ds, "-o", tmp_path / "m.lrnav", "--epochs", "0")
    assert code == 1 and err.strip() == "error: --epochs 0 must be >= 1, e.g. --epochs 20"
    assert not (tmp_path / "m.lrnav").exists()


def test_dataset_block_split_problems_are_never_silent(tmp_path, run_cli):
    from geonav.io.datasetfile import read_dataset

    base = ["dataset", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building", "--method", "A",
            "--count", "1000", "--no-quicklook"]
    code, _, err = run_cli(*base, "--split", "blocks:10", "-o", tmp_path / "small.npz")
    assert code == 1 and "smaller than the 29-px patch" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "small.npz").exists()
    # one block covers the tile: no test or calibration region; allowed, but said and recorded
    code, out, err = run_cli(*base, "--split", "blocks:5000", "-o", tmp_path / "big.npz")
    assert code == 0
    assert "leaves no test and no calibration region" in out + err and "--split blocks:" in out + err
    ds = read_dataset(tmp_path / "big.npz")
    assert (ds.split == 0).all()
    assert any("leaves no test" in n for n in ds.meta["counts"]["notes"])
