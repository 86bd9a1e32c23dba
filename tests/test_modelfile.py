"""The .lrnav model file: round trip, safetensors compatibility, and refusals with clear messages."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.numpy import save as st_save

from geonav.core.calibration import fit_calibration
from geonav.errors import InputError, ModelFileError
from geonav.io.modelfile import FORMAT, read_model_file
from geonav.ml.bundle import check_bands, check_dataset_fit, load_model, save_model
from geonav.ml.bundle import ModelBundle
from geonav.ml.evaluate import raw_outputs
from geonav.ml.model import Architecture, ReferenceCNN
from geonav.ml.train import init_weights


def _bundle(channels=3, classes=("road", "tree"), calibrated=True, seed=0) -> ModelBundle:
    net = ReferenceCNN(Architecture(in_channels=channels, n_classes=len(classes)))
    init_weights(net, torch.Generator().manual_seed(seed))
    rng = np.random.default_rng(seed)
    calib = None
    if calibrated:
        raw = rng.normal(0, 0.8, (500, len(classes)))
        calib = fit_calibration(raw, np.where(raw + rng.normal(0, 0.5, raw.shape) > 0, 1.0, -1.0))
    return ModelBundle(net=net.eval(), class_names=tuple(classes), method="A", bands=tuple(range(1, channels + 1)),
                       mean=np.linspace(90, 120, channels), std=np.linspace(30, 40, channels), calibration=calib,
                       meta={"training": {"epochs_run": 3, "history": [{"epoch": 1, "loss": 0.5}]},
                             "dataset": {"path": "/data/ma.npz"}})


@pytest.fixture
def model_path(tmp_path):
    p = tmp_path / "m.lrnav"
    save_model(p, _bundle())
    return p


def test_round_trip_gives_identical_outputs(model_path):
    orig = _bundle()
    back = load_model(model_path)
    patches = np.random.default_rng(1).integers(0, 256, (300, 3, 29, 29), dtype=np.uint8)
    a = raw_outputs(orig.net, patches, mean=orig.mean, std=orig.std, device="cpu")
    b = raw_outputs(back.net, patches, mean=back.mean, std=back.std, device="cpu")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(orig.calibration.apply(a, axis=1), back.calibration.apply(b, axis=1))
    for k, v in orig.net.state_dict().items():
        assert torch.equal(v, back.net.state_dict()[k])
    assert back.class_names == ("road", "tree") and back.method == "A" and back.bands == (1, 2, 3)
    np.testing.assert_array_equal(back.mean, orig.mean)
    np.testing.assert_array_equal(back.std, orig.std)
    assert back.net.arch == orig.net.arch and not back.net.training
    assert back.meta["training"]["history"] == [{"epoch": 1, "loss": 0.5}]
    assert back.meta["dataset"]["path"] == "/data/ma.npz"
    assert back.meta["library_version"]


def test_is_a_plain_safetensors_file_with_tagged_metadata(model_path):
    with safe_open(str(model_path), framework="numpy") as f:
        meta = f.metadata()
        assert set(f.keys()) == {"conv1.weight", "conv1.bias", "conv2.weight", "conv2.bias", "fc1.weight",
                                 "fc1.bias", "fc2.weight", "fc2.bias"}
    assert meta["format"] == FORMAT and meta["format_version"] == "1"
    doc = json.loads(meta["lrnav"])
    assert doc["architecture"]["conv2_maps"] == 50 and doc["patch_px"] == 29
    assert b"pickle" not in model_path.read_bytes()[:64]


def test_uncalibrated_model_round_trips(tmp_path):
    p = tmp_path / "u.lrnav"
    save_model(p, _bundle(calibrated=False))
    assert load_model(p).calibration is None


def test_write_is_atomic(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        save_model(tmp_path / "nope" / "m.lrnav", _bundle())
    assert not (tmp_path / "nope").exists()
    p = tmp_path / "m.lrnav"
    save_model(p, _bundle(seed=1))
    save_model(p, _bundle(seed=2))  # overwrite leaves no temporary files behind
    assert [q.name for q in tmp_path.iterdir()] == ["m.lrnav"]


@pytest.mark.parametrize("cut", [3, 20, 200, -100])
def test_truncated_file_is_refused(model_path, tmp_path, cut):
    data = model_path.read_bytes()
    bad = tmp_path / "cut.lrnav"
    bad.write_bytes(data[:cut])
    with pytest.raises(ModelFileError, match="truncated|not an lrnav-geo model") as exc:
        load_model(bad)
    assert str(bad) in str(exc.value) and "\n" not in str(exc.value)


def test_not_a_model_is_refused(tmp_path):
    cases = {"text.lrnav": b"hello, this is not a model at all\n" * 10,
             "tiff.lrnav": b"II*\x00" + bytes(500),
             "empty.lrnav": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ModelFileError, match="not an lrnav-geo model"):
            load_model(tmp_path / name)
    other = tmp_path / "other.safetensors"
    other.write_bytes(st_save({"w": np.zeros(3, dtype=np.float32)}, metadata={"format": "pt"}))
    with pytest.raises(ModelFileError, match="safetensors file but not an lrnav-geo model"):
        load_model(other)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "missing.lrnav")


def _rewrite_meta(src, dst, **changes):
    with safe_open(str(src), framework="numpy") as f:
        meta = dict(f.metadata())
        arrays = {k: f.get_tensor(k) for k in f.keys()}
    meta.update(changes)
    dst.write_bytes(st_save(arrays, metadata=meta))
    return dst


def test_incompatible_version_and_corrupt_content_are_refused(model_path, tmp_path):
    with pytest.raises(ModelFileError, match="format version '2'.*upgrade lrnav-geo"):
        load_model(_rewrite_meta(model_path, tmp_path / "v2.lrnav", format_version="2"))
    with pytest.raises(ModelFileError, match="corrupt"):
        load_model(_rewrite_meta(model_path, tmp_path / "j.lrnav", lrnav="{not json"))
    doc = json.loads(json.loads(model_path.read_bytes()[8:8 + struct.unpack("<Q", model_path.read_bytes()[:8])[0]])
                     ["__metadata__"]["lrnav"])
    doc["architecture"]["hidden"] = 64
    with pytest.raises(ModelFileError, match="fc1.weight has shape"):
        load_model(_rewrite_meta(model_path, tmp_path / "a.lrnav", lrnav=json.dumps(doc)))
    doc["architecture"]["hidden"] = 100
    doc["bands"] = [1, 2]
    with pytest.raises(ModelFileError, match="2 bands"):
        load_model(_rewrite_meta(model_path, tmp_path / "b.lrnav", lrnav=json.dumps(doc)))


def test_other_bands_and_other_datasets_are_refused(model_path):
    b = load_model(model_path)
    check_bands(b, 3, "rgb.tif")
    check_bands(b, 4, "rgbn.tif")  # RGB model on an RGB+NIR image reads bands 1-3
    nir = _bundle(channels=4)
    with pytest.raises(ModelFileError, match=r"made for bands 1,2,3,4 \(4 channels\) but rgb.tif has 3 band"):
        check_bands(nir, 3, "rgb.tif")
    kw = dict(class_names=("road", "tree"), bands=(1, 2, 3), patch_px=29, method="A", path="d.npz")
    check_dataset_fit(b, **kw)
    for change, msg in [({"bands": (1, 2, 4)}, "bands 1,2,3 but d.npz holds bands 1,2,4"),
                        ({"patch_px": 33}, "33 px"), ({"class_names": ("road",)}, "classes road,tree"),
                        ({"method": "B"}, "method B")]:
        with pytest.raises(ModelFileError, match=msg):
            check_dataset_fit(b, **{**kw, **change})
