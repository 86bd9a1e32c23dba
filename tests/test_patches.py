"""Cutting patches and their statistics; the training-set file format round trip and its refusals."""
import json
import zipfile

import numpy as np
import pytest

from geonav.core.patches import band_stats, cut_patches
from geonav.errors import DatasetError, InputError
from geonav.io.datasetfile import ARRAYS, TrainingSet, read_dataset, write_dataset


def test_cut_patches_equals_slicing():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(3, 40, 50), dtype=np.uint8)
    rows = np.array([2, 20, 37, 2])
    cols = np.array([2, 25, 47, 47])
    out = cut_patches(img, rows, cols, 5)
    assert out.shape == (4, 3, 5, 5) and out.dtype == np.uint8 and out.flags.c_contiguous
    for n, (r, c) in enumerate(zip(rows, cols)):
        assert (out[n] == img[:, r - 2:r + 3, c - 2:c + 3]).all()
    assert out[1, 0, 2, 2] == img[0, 20, 25]  # the centre pixel is the centre of the patch
    assert cut_patches(img, [], [], 5).shape == (0, 3, 5, 5)


@pytest.mark.parametrize("r,c", [(1, 10), (10, 48), (38, 10), (10, 1)])
def test_cut_patches_refuses_edge(r, c):
    img = np.zeros((1, 40, 50), np.uint8)
    with pytest.raises(InputError, match="closer than 2 px to the edge"):
        cut_patches(img, [r], [c], 5)


def test_band_stats():
    rng = np.random.default_rng(1)
    p = rng.integers(0, 256, size=(300, 3, 7, 7), dtype=np.uint8)
    mean, std = band_stats(p)
    ref = p.astype(np.float64).transpose(1, 0, 2, 3).reshape(3, -1)
    assert np.allclose(mean, ref.mean(axis=1)) and np.allclose(std, ref.std(axis=1))
    assert band_stats(p[:0])[1].tolist() == [1.0, 1.0, 1.0]


def _small_set(n=6, method="B"):
    rng = np.random.default_rng(2)
    t = -np.ones((n, 2), np.float32)
    t[np.arange(n), np.arange(n) % 2] = 1
    meta = {"format": "lrnav-geo-dataset", "version": 1, "method": method, "class_names": ["a", "b"],
            "patch_px": 5, "bands": [1, 2], "mean": [1.0, 2.0], "std": [1.0, 1.0], "images": [{"image": "x.tif"}]}
    return TrainingSet(patches=rng.integers(0, 256, (n, 2, 5, 5), dtype=np.uint8), targets=t,
                       rows=np.arange(n, dtype=np.int32), cols=np.arange(n, dtype=np.int32),
                       x=np.arange(n) * 1.0, y=np.arange(n) * 2.0, image_id=np.zeros(n, np.int32),
                       split=(np.arange(n) % 3).astype(np.int8), meta=meta)


def test_roundtrip_deterministic_and_plain_numpy(tmp_path):
    ts = _small_set()
    write_dataset(tmp_path / "a.npz", ts)
    write_dataset(tmp_path / "b.npz", ts)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = read_dataset(tmp_path / "a.npz")
    for k in ARRAYS:
        assert (getattr(back, k) == getattr(ts, k)).all() and getattr(back, k).dtype == ARRAYS[k][0]
    assert back.meta == ts.meta and back.class_names == ("a", "b")
    test = back.select("test")
    assert len(test) == 2 and (test.split == 1).all()
    with np.load(tmp_path / "a.npz", allow_pickle=False) as f:  # readable with plain numpy, no pickle
        assert json.loads(str(f["meta"]))["method"] == "B" and f["patches"].shape == (6, 2, 5, 5)
    assert [i.filename for i in zipfile.ZipFile(tmp_path / "a.npz").infolist()] == [k + ".npy" for k in ARRAYS] + ["meta.npy"]


def test_read_refusals(tmp_path):
    with pytest.raises(DatasetError, match="no such file"):
        read_dataset(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="not a readable .npz"):
        read_dataset(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", patches=np.zeros((1, 1, 5, 5), np.uint8))
    with pytest.raises(DatasetError, match=r"member\(s\) \['targets'"):
        read_dataset(tmp_path / "other.npz")
    ts = _small_set()
    write_dataset(tmp_path / "ok.npz", ts)
    data = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated"):
        read_dataset(tmp_path / "cut.npz")


def test_write_refuses_inconsistent(tmp_path):
    ts = _small_set()
    ts.targets[0, 0] = 0.5
    with pytest.raises(DatasetError, match="other than -1 and \\+1"):
        write_dataset(tmp_path / "x.npz", ts)
    ts = _small_set()
    ts.targets[0] = 1
    with pytest.raises(DatasetError, match="exactly one \\+1"):
        write_dataset(tmp_path / "x.npz", ts)
    ts = _small_set()
    ts.meta["patch_px"] = 7
    with pytest.raises(DatasetError, match="patch_px 7"):
        write_dataset(tmp_path / "x.npz", ts)
    assert not (tmp_path / "x.npz").exists()
