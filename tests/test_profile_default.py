"""No --profile: cost weights from the model's class names (docs/profiles.md "Without a profile"), said once;
a class without a default weight is refused with the table to write."""
import subprocess
import sys

import numpy as np
import pytest
import rasterio

from classify_helpers import make_bundle


def _model(path, classes):
    from geonav.core.calibration import Calibration
    from geonav.ml.bundle import save_model

    bundle = make_bundle(0, classes=classes)
    k = len(classes)
    bundle.calibration = Calibration(grid=np.linspace(-1.7159, 1.7159, 9), table=np.tile(np.linspace(0.02, 0.98, 9), (k, 1)),
                                     prior=np.full(k, 1.0 / k), method="bayes", n_samples=100)
    save_model(path, bundle)
    return path


@pytest.fixture(autouse=True)
def _fresh_note():
    from geonav import config
    config._noted.clear()  # the note is said once per process and class list; each test starts afresh
    yield


def test_classify_without_a_profile_uses_the_class_defaults_and_says_so(tmp_path, run_cli, small_image):
    image = small_image(60, 70)
    model = _model(tmp_path / "bo.lrnav", ("building", "other"))
    # a real process: the note as a user sees it on stderr, parameter shown as its option
    run = subprocess.run([sys.executable, "-m", "geonav_cli.main", "--progress", "none", "classify", str(model),
                          str(image), "-o", str(tmp_path / "p.tif"), "--cost", str(tmp_path / "c.tif"), "--device", "cpu"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert ("WARNING geonav.config: no cost weights in the --profile: the default weights of the model's classes "
            "(building 30, other -25; c_unknown 30, c_min 1; see docs/profiles.md)") in run.stderr
    assert run.stderr.count("default weights of the model's classes") == 1
    explicit = tmp_path / "bo.toml"  # the oracle: the same weights written out by hand
    explicit.write_text("[cost]\nc_unknown = 30.0\nc_min = 1.0\n[cost.weights]\nbuilding = 30.0\nother = -25.0\n")
    code, out, err2 = run_cli("classify", model, image, "-o", tmp_path / "p2.tif", "--cost", tmp_path / "c2.tif",
                              "--profile", explicit, "--device", "cpu")
    assert code == 0 and "default weights" not in err2
    with rasterio.open(tmp_path / "c.tif") as a, rasterio.open(tmp_path / "c2.tif") as b:
        np.testing.assert_array_equal(a.read(), b.read())
        probs = rasterio.open(tmp_path / "p.tif").read().astype(np.float64)
        cost = a.read(1).astype(np.float64)
    want = np.maximum(probs[0] * 30.0 - probs[1] * 25.0 + 30.0, 1.0)  # max(sum p_k w_k + c_unknown, c_min)
    ok = np.isfinite(want)
    np.testing.assert_allclose(cost[ok], want[ok], rtol=1e-5, atol=1e-4)


def test_a_profile_with_mobility_only_also_takes_the_class_defaults(tmp_path, run_cli, small_image, caplog):
    image = small_image(40, 40)
    model = _model(tmp_path / "fen.lrnav", ("water", "track", "trees"))
    prof = tmp_path / "mob.toml"
    prof.write_text("[cost]\nc_unknown = 20.0\n[mobility]\nbattery_kwh = 1.0\n")
    with caplog.at_level("WARNING"):
        code, out, err = run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
                                 "--profile", prof, "--device", "cpu")
    assert code == 0, err
    assert "(water 30, track -30, trees 20; c_unknown 20, c_min 1;" in caplog.text


def test_a_class_without_a_default_weight_is_refused_with_the_table_to_write(tmp_path, run_cli, small_image):
    image = small_image(40, 40)
    model = _model(tmp_path / "nb.lrnav", ("forest", "water", "road", "building"))
    code, out, err = run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--cost", tmp_path / "c.tif",
                             "--device", "cpu")
    assert code == 1
    line, = err.strip().splitlines()
    assert line.startswith("error: no cost weights for class(es) ['forest'] of the model")
    assert "without a --profile only the classes" in line
    assert "[cost.weights] forest = ..., water = ..., road = ..., building = ..." in line
    assert "Traceback" not in err
    assert not (tmp_path / "p.tif").exists() and not (tmp_path / "c.tif").exists()  # nothing half-written


def test_costmap_without_a_profile_takes_the_defaults_of_the_files_classes(tmp_path, run_cli, small_image, caplog):
    image = small_image(40, 40)
    model = _model(tmp_path / "bo.lrnav", ("building", "other"))
    assert run_cli("classify", model, image, "-o", tmp_path / "p.tif", "--device", "cpu")[0] == 0
    with caplog.at_level("WARNING"):
        code, out, err = run_cli("costmap", tmp_path / "p.tif", "-o", tmp_path / "c.tif")
    assert code == 0, err
    assert "building 30, other -25" in caplog.text and "building=30, other=-25" in out


def test_library_default_profile_weights():
    from geonav import load_profile
    from geonav.errors import ConfigError

    cost = load_profile(None).cost
    np.testing.assert_array_equal(cost.weights_for(["road", "other"]), [-30.0, -25.0])
    assert cost.resolved_for(["road", "other"]).weights == {"road": -30.0, "other": -25.0}
    with pytest.raises(ConfigError) as exc:
        cost.weights_for(["cliff"])
    assert exc.value.param == "profile"
