"""lrnav-geo train / evaluate / calibrate end to end, their refusals, and the weak-vs-strong self-assessment."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import MA_IMAGE, MA_LABELS
from geonav.io.datasetfile import read_dataset, write_dataset
from geonav.ml.bundle import load_model
from geonav.ml.train import TrainConfig
from geonav.pipeline.evaluate import evaluate_bundle
from geonav.pipeline.train import train_model
from synthetic_training import make_dataset, write_synthetic

# the synthetic classes differ by colour alone: no photometric (colour) augmentation in these 3-epoch runs
FAST = ["--epochs", "3", "--threads", "1", "--device", "cpu", "--photometric", "0"]


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    return {"A": write_synthetic(d / "a.npz", 1500, "A", seed=1), "B": write_synthetic(d / "b.npz", 1500, "B", seed=2),
            "dir": d}


def _cli_ok(*args) -> None:
    """Run the CLI outside a test's capsys (module fixtures); it must succeed."""
    from geonav_cli.main import cli
    try:
        cli([str(a) for a in args])
    except SystemExit as exc:
        assert exc.code in (0, None), args


@pytest.fixture(scope="module")
def model_a(synth):
    out = synth["dir"] / "a.lrnav"
    _cli_ok("train", synth["A"], "-o", out, *FAST)
    return out


def _one_error_line(code, err, *needles):
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_train_evaluate_calibrate_end_to_end(run_cli, synth, model_a, tmp_path):
    assert model_a.exists()
    b = load_model(model_a)
    assert b.class_names == ("red", "blue") and b.calibration is not None and b.calibration.method == "bayes"
    tr = b.meta["training"]
    assert tr["config"]["optimizer"] == "sdlm" and 1 <= tr["best_epoch"] <= 3 and len(tr["history"]) == 3
    assert tr["test"]["combined_rate"] > 0.8 and len(tr["ece_after"]) == 2
    assert b.meta["dataset"]["patterns"]["calibration"] > 0
    np.testing.assert_allclose(b.mean, read_dataset(synth["A"]).mean)

    js = tmp_path / "eval.json"
    code, out, err = run_cli("evaluate", model_a, synth["A"], "--json", js, "--device", "cpu")
    assert code == 0, err
    assert "combined classification rate" in out and "balanced accuracy" in out and "ECE cal" in out
    assert "red" in out and "blue" in out and "confusion" not in out
    rep = json.loads(js.read_text())
    assert rep["split"] == "test" and rep["class_names"] == ["red", "blue"]
    assert rep["combined_rate"] == pytest.approx(tr["test"]["combined_rate"])
    assert all(0 <= v <= 1 for v in rep["ece_before"] + rep["ece_after"] + rep["brier_after"])
    code, out, _ = run_cli("evaluate", model_a, synth["A"], "--split", "calibration")
    assert code == 0 and "calibration split" in out

    other = tmp_path / "cdf.lrnav"
    before = model_a.read_bytes()
    code, out, err = run_cli("calibrate", model_a, synth["A"], "--calibration", "cdf", "-o", other)
    assert code == 0, err
    assert "ECE new cal" in out and model_a.read_bytes() == before and "note:" not in err
    assert load_model(other).calibration.method == "cdf"
    # the old spelling still works for one release, said once
    from geonav_cli import options
    options._said_deprecated.clear()
    old = tmp_path / "cdf_old.lrnav"
    code, out, err = run_cli("calibrate", model_a, synth["A"], "--method", "cdf", "-o", old)
    assert code == 0, err
    assert err.count("note: --method is now --calibration") == 1 and load_model(old).calibration.method == "cdf"
    code, out, err = run_cli("calibrate", model_a, synth["A"], "--method", "cdf", "--calibration", "bayes",
                             "-o", tmp_path / "x.lrnav")
    assert code == 1 and "--method cdf and --calibration bayes disagree" in err and not (tmp_path / "x.lrnav").exists()
    code, out, err = run_cli("calibrate", other, synth["A"])  # in place
    assert code == 0, err
    assert load_model(other).calibration.method == "bayes"


def test_method_b_prints_confusion_and_fine_tunes(run_cli, synth, tmp_path):
    m = tmp_path / "b.lrnav"
    code, out, err = run_cli("train", synth["B"], "-o", m, "--optimizer", "adam", "--batch", "32", *FAST)
    assert code == 0, err
    assert "confusion matrix" in out and "true \\ predicted" in out
    assert "epoch  1/3" in err and "patterns/s" in err
    report = tmp_path / "train.json"
    code, out, err = run_cli("train", synth["B"], "-o", tmp_path / "b1.lrnav", "--width", "0.5", "--epochs", "1",
                             "--threads", "1", "--json", report)
    assert code == 0, err
    rep = json.loads(report.read_text())
    assert rep["training"]["width"] == 0.5 and rep["training"]["n_weights"] < load_model(m).net.n_weights()
    assert rep["dataset"]["patterns"]["train"] > 0 and rep["training"]["test"]["confusion"] is not None
    assert load_model(tmp_path / "b1.lrnav").net.arch.hidden == 50
    tuned = tmp_path / "b2.lrnav"
    code, out, err = run_cli("train", synth["B"], "-o", tuned, "--init", m, "--epochs", "1", "--threads", "1")
    assert code == 0, err
    assert "fine-tuned from" in out
    assert any("fine-tuned" in n for n in load_model(tuned).meta["notes"])


def test_same_seed_same_weights_through_the_cli(run_cli, synth, tmp_path):
    paths = []
    for name, seed in (("s1", 4), ("s2", 4), ("s3", 5)):
        p = tmp_path / f"{name}.lrnav"
        code, _, err = run_cli("train", synth["A"], "-o", p, "--epochs", "1", "--seed", seed, "--threads", "1")
        assert code == 0, err
        paths.append(load_model(p).net.state_dict())
    assert all(torch.equal(paths[0][k], paths[1][k]) for k in paths[0])
    assert not all(torch.equal(paths[0][k], paths[2][k]) for k in paths[0])


def test_refusals_through_the_cli(run_cli, synth, model_a, tmp_path):
    junk = tmp_path / "junk.lrnav"
    junk.write_text("not a model\n")
    _one_error_line(*run_cli("evaluate", junk, synth["A"])[::2], "junk.lrnav", "not an lrnav-geo model")
    cut = tmp_path / "cut.lrnav"
    cut.write_bytes(model_a.read_bytes()[:-500])
    _one_error_line(*run_cli("evaluate", cut, synth["A"])[::2], "cut.lrnav", "truncated")
    _one_error_line(*run_cli("calibrate", cut, synth["A"])[::2], "truncated")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "x.lrnav", "--init", junk)[::2], "not an lrnav-geo")
    # a dataset made for other bands (4 channels: RGB + NIR)
    ts = make_dataset(300, "A", seed=3)
    ts.patches = np.concatenate([ts.patches, ts.patches[:, :1]], axis=1)
    ts.meta = {**ts.meta, "bands": [1, 2, 3, 4], "mean": ts.meta["mean"] + [100.0], "std": ts.meta["std"] + [30.0]}
    nir = tmp_path / "nir.npz"
    write_dataset(nir, ts)
    _one_error_line(*run_cli("evaluate", model_a, nir)[::2], "bands 1,2,3", "bands 1,2,3,4")
    _one_error_line(*run_cli("train", nir, "-o", tmp_path / "y.lrnav", "--init", model_a)[::2], "bands 1,2,3,4")
    # other classes
    _one_error_line(*run_cli("evaluate", model_a, synth["B"])[::2], "classes red,blue", "red,blue,ground")
    # missing / unreadable dataset, missing output folder, bad settings
    _one_error_line(*run_cli("train", tmp_path / "none.npz", "-o", tmp_path / "z.lrnav")[::2], "none.npz")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "no" / "z.lrnav")[::2], "does not exist")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "z.lrnav", "--threads", "0")[::2], "--threads")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "z.lrnav", "--lr-decay", "2")[::2], "lr_decay")
    # a calibration split without any positive of a class; an empty split
    ts = read_dataset(synth["A"])
    cal = ts.split == 2
    ts.targets[cal, 0] = -1.0
    nopos = tmp_path / "nopos.npz"
    write_dataset(nopos, ts)
    _one_error_line(*run_cli("calibrate", model_a, nopos)[::2], "'red' is never present", "--calibration-share")
    ts.split[cal] = 0
    nocal = tmp_path / "nocal.npz"
    write_dataset(nocal, ts)
    _one_error_line(*run_cli("evaluate", model_a, nocal, "--split", "calibration")[::2], "no patterns in the calibration")
    assert not (tmp_path / "z.lrnav").exists() and not (tmp_path / "x.lrnav").exists()


@pytest.fixture(scope="module")
def ma_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ma") / "ma_b.npz"
    _cli_ok("dataset", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building", "--method", "B",
            "--background", "other", "--count", "7000", "--seed", "0", "-o", out, "--no-quicklook")
    return out


@pytest.mark.slow
def test_weak_model_stays_near_the_prior_strong_model_is_confident_and_right(ma_dataset, tmp_path):
    """Self-assessment on real data: an under-trained classifier must say that it does not know."""
    common = dict(device="cpu", threads=1, seed=0)
    strong = train_model(ma_dataset, tmp_path / "strong.lrnav", config=TrainConfig(epochs=8, **common))
    weak = train_model(ma_dataset, tmp_path / "weak.lrnav",
                       config=TrainConfig(epochs=1, epoch_fraction=0.08, batch=16, **common))
    test = read_dataset(ma_dataset).select("test")
    ev_s = evaluate_bundle(load_model(tmp_path / "strong.lrnav"), test, device="cpu")
    ev_w = evaluate_bundle(load_model(tmp_path / "weak.lrnav"), test, device="cpu")
    assert weak.history[0]["seconds"] < strong.history[0]["seconds"]
    # same test patches, same prior
    assert strong.bundle.calibration.prior == pytest.approx(weak.bundle.calibration.prior)
    # the strong model is right and confident ...
    assert ev_s.report.balanced_accuracy > 0.75
    assert ev_s.report.combined_rate > ev_w.report.combined_rate
    assert ev_s.mean_abs_from_prior.mean() > 0.2
    # ... the weak one stays near the prior: lower mean |p - prior| on the same patches
    assert ev_w.mean_abs_from_prior.mean() < 0.6 * ev_s.mean_abs_from_prior.mean()
    # and both are calibrated: calibration brings ECE down from the raw outputs' for the strong model
    assert ev_s.ece.mean() < ev_s.ece_raw.mean()


def test_augment_prior_and_regularisation_options_through_the_cli(run_cli, synth, model_a, tmp_path):
    m = tmp_path / "aug.lrnav"
    code, out, err = run_cli("train", synth["B"], "-o", m, "--augment", "dihedral", "--jitter", "0.05",
                             "--weight-decay", "1e-5", "--ema", "0.99", "--class-weights", "balanced",
                             "--prior", "dataset", *FAST)
    assert code == 0, err
    b = load_model(m)
    cfg = b.meta["training"]["config"]
    assert (cfg["augment"], cfg["jitter"], cfg["ema"], cfg["class_weights"]) == ("dihedral", 0.05, 0.99, "balanced")
    ts = read_dataset(synth["B"])
    np.testing.assert_allclose(b.calibration.prior, (ts.targets > 0).mean(0))  # the whole dataset's shares
    assert b.calibration.exclusive and b.meta["calibration"]["prior_source"] == "dataset"
    p = b.calibration.apply(np.random.default_rng(0).uniform(-1.7, 1.7, (50, 3)), axis=1)
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-5)  # Method B: exclusive classes add up to 1
    # calibrate with a user prior; the default is the train + calibration shares
    code, out, err = run_cli("calibrate", model_a, synth["A"], "--prior", "0.3,0.4", "-o", tmp_path / "p.lrnav")
    assert code == 0, err
    assert "prior red 0.300, blue 0.400" in out
    assert list(load_model(tmp_path / "p.lrnav").calibration.prior) == [0.3, 0.4]
    tsa = read_dataset(synth["A"])
    keep = tsa.split != 1
    np.testing.assert_allclose(load_model(model_a).calibration.prior, (tsa.targets[keep] > 0).mean(0))
    _one_error_line(*run_cli("calibrate", model_a, synth["A"], "--prior", "0.3")[::2], "--prior '0.3'", "2 class")
    _one_error_line(*run_cli("calibrate", model_a, synth["A"], "--prior", "often")[::2], "not understood")
    _one_error_line(*run_cli("calibrate", model_a, synth["A"], "--prior", "0,0.5")[::2], "strictly between 0 and 1")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "z.lrnav", "--ema", "1")[::2], "ema")
    _one_error_line(*run_cli("train", synth["A"], "-o", tmp_path / "z.lrnav", "--jitter", "2")[::2], "jitter")
