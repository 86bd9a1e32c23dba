"""``lrnav-geo classify`` and ``lrnav-geo costmap`` through the real CLI: outputs and every refusal."""
import numpy as np
import pytest
import rasterio

from classify_helpers import make_bundle, read_all, smooth_image, write_image

PROFILE = """[cost]
c_unknown = 30.0
c_min = 1.0
[cost.weights]
building = {b}
road = -30.0
grass = -20.0
debris = 20.0
"""


@pytest.fixture
def image(small_image):
    return small_image(100, 120)


def _profile(tmp_path, name="mission.toml", building=30.0, extra=""):
    p = tmp_path / name
    p.write_text(PROFILE.format(b=building) + extra)
    return p


def test_classify_writes_probabilities_cost_style_and_quicklook(tmp_path, run_cli, model, image):
    prof = _profile(tmp_path)
    code, out, err = run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
                             "--profile", prof, "--block", "64", "--device", "cpu", "--threads", "2",
                             "--cache", tmp_path / "cache")
    assert code == 0, err
    assert "wrote" in out and "km²/s" in out and "computed 1, from cache 0" in out  # 64 px: one 128-px tile
    code, out, err = run_cli("classify", model, image, "-o", tmp_path / "p2.tif", "--device", "cpu",
                             "--cache", tmp_path / "cache")
    assert code == 0 and "computed 0, from cache 1" in out
    assert (tmp_path / "p.tif").read_bytes() == (tmp_path / "p2.tif").read_bytes()
    probs, prof_, desc, *_ = read_all(tmp_path / "p.tif")
    assert desc == ("building", "road", "grass", "debris") and probs.shape == (4, 100, 120)
    assert np.nanmin(probs) >= 0.02 - 1e-6 and np.nanmax(probs) <= 0.98 + 1e-6
    for f in ("c.tif", "c.qml", "c.png"):
        assert (tmp_path / f).exists()


def test_costmap_with_changed_weights_equals_fresh_classify_and_never_runs_the_cnn(
        tmp_path, run_cli, model, image, monkeypatch):
    p30, p55 = _profile(tmp_path, "a.toml", 30.0), _profile(tmp_path, "b.toml", 55.0)
    for dtype in ("float32", "uint8"):
        assert run_cli("classify", model, image, "-o", tmp_path / f"p{dtype}.tif", "--cost", tmp_path / "c30.tif",
                       "--profile", p30, "--dtype", dtype, "--device", "cpu")[0] == 0
        assert run_cli("classify", model, image, "-o", tmp_path / "fresh_p.tif", "--cost", tmp_path / "fresh.tif",
                       "--profile", p55, "--dtype", dtype, "--device", "cpu")[0] == 0

        from geonav.ml import dense

        def no_cnn(*a, **k):
            raise AssertionError("costmap ran the CNN")
        with monkeypatch.context() as m:
            m.setattr(dense.TileNet, "__call__", no_cnn)
            m.setattr(dense.TileNet, "__init__", no_cnn)
            code, out, err = run_cli("costmap", tmp_path / f"p{dtype}.tif", "--profile", p55, "-o", tmp_path / "re.tif")
        assert code == 0, err
        fresh, fprof, fdesc, ft, fcrs = read_all(tmp_path / "fresh.tif")
        re, rprof, rdesc, rt, rcrs = read_all(tmp_path / "re.tif")
        assert np.array_equal(fresh, re, equal_nan=True) and fdesc == rdesc == ("cost_per_m",)
        assert ft == rt and fcrs == rcrs and np.isnan(rprof["nodata"])
        old, *_ = read_all(tmp_path / "c30.tif")
        assert not np.array_equal(old, re, equal_nan=True)  # the weights really changed the cost
        assert (tmp_path / "re.qml").exists() and (tmp_path / "re.png").exists()


def test_fast_mode_through_the_cli(tmp_path, run_cli, model, image):
    code, out, err = run_cli("classify", model, image, "-o", tmp_path / "f.tif", "--mode", "fast", "--device", "cpu")
    assert code == 0, err
    with rasterio.open(tmp_path / "f.tif") as f, rasterio.open(image) as src:
        assert f.res == (3.2, 3.2) and f.width == (120 - 15) // 4 + 1
        x, y = f.xy(0, 0)
        assert (x, y) == src.xy(14, 14)


def _refused(run_cli, *args, match):
    code, out, err = run_cli(*args)
    assert code == 1, (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert match in lines[0], lines[0]
    return lines[0]


def test_refusals(tmp_path, run_cli, model, image):
    one_band = write_image(tmp_path / "gray.tif", smooth_image(100, 120, channels=1))
    _refused(run_cli, "classify", model, one_band, "-o", tmp_path / "o.tif", match="gray.tif has 1 band")
    no_crs = write_image(tmp_path / "nocrs.tif", smooth_image(100, 120), crs=None)
    _refused(run_cli, "classify", model, no_crs, "-o", tmp_path / "o.tif", match="has no CRS")
    small = write_image(tmp_path / "small.tif", smooth_image(20, 200))
    _refused(run_cli, "classify", model, small, "-o", tmp_path / "o.tif", match="smaller than the model's 29x29")
    bad_prof = _profile(tmp_path, "bad.toml", extra="water = 30.0\n")
    _refused(run_cli, "classify", model, image, "-o", tmp_path / "o.tif", "--cost", tmp_path / "c.tif",
             "--profile", bad_prof, match="bad.toml: profile weights name class(es) ['water']")
    _refused(run_cli, "classify", model, image, "-o", tmp_path / "o.tif", "--block", "0", match="--block 0")
    _refused(run_cli, "classify", tmp_path / "nomodel.lrnav", image, "-o", tmp_path / "o.tif", match="does not exist")
    _refused(run_cli, "classify", model, image, "-o", tmp_path / "no_dir" / "o.tif", match="does not exist")
    assert not (tmp_path / "o.tif").exists()
    # costmap: a raster without class names, and a profile missing one of the file's classes
    _refused(run_cli, "costmap", image, "-o", tmp_path / "c.tif", match="without class names")
    assert run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--device", "cpu")[0] == 0
    short = tmp_path / "short.toml"
    short.write_text("[cost.weights]\nbuilding = 30.0\nroad = -30.0\n")
    _refused(run_cli, "costmap", tmp_path / "p.tif", "--profile", short, "-o", tmp_path / "c.tif", match="grass")
