"""The fully convolutional network equals the patch network (geonav.ml.dense)."""
import numpy as np
import pytest
import torch

from geonav.errors import ModelFileError
from geonav.ml.dense import TileNet
from geonav.ml.model import Architecture, ReferenceCNN


def _net(seed=0, **arch):
    torch.manual_seed(seed)
    net = ReferenceCNN(Architecture(**arch)).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(2.0)
    return net


def _patch(net, x, tops):
    pats = np.stack([x[:, r:r + 29, c:c + 29] for r, c in tops])
    with torch.no_grad():
        return net(torch.from_numpy(np.ascontiguousarray(pats))).numpy()


@pytest.mark.parametrize("arch", [{}, {"in_channels": 4, "n_classes": 3, "conv1_maps": 4, "conv2_maps": 20, "hidden": 30}])
def test_dense_equals_patch_network_on_cut_out_windows(arch):
    net = _net(**arch)
    tn = TileNet(net, mode="dense", tile_px=32)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(net.arch.in_channels, tn.tile_input_px, tn.tile_input_px)).astype(np.float32)
    out = tn(x)
    assert out.shape == (net.arch.n_classes, 32, 32)
    idx = np.concatenate([rng.integers(0, 32, (60, 2)), [[0, 0], [31, 31], [0, 31], [3, 5]]])
    ref = _patch(net, x, idx)
    np.testing.assert_allclose(out[:, idx[:, 0], idx[:, 1]].T, ref, rtol=0, atol=2e-5)
    assert np.abs(ref).max() > 0.5  # outputs really spread over the tanh range


def test_fast_equals_patch_network_at_stride_4_and_dense_at_those_windows():
    net = _net(2)
    fast = TileNet(net, mode="fast", tile_px=8)
    dense = TileNet(net, mode="dense", tile_px=32)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, dense.tile_input_px, dense.tile_input_px)).astype(np.float32)
    assert fast.tile_input_px == 4 * 7 + 29
    f = fast(x[:, :fast.tile_input_px, :fast.tile_input_px])
    d = dense(x)
    i, j = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    ref = _patch(net, x, np.stack([4 * i.ravel(), 4 * j.ravel()], axis=1))
    np.testing.assert_allclose(f.reshape(4, -1).T, ref, rtol=0, atol=2e-5)
    np.testing.assert_allclose(f, d[:, ::4, ::4][:, :8, :8], rtol=0, atol=2e-5)


def test_same_tile_gives_the_same_bytes():
    tn = TileNet(_net(3), mode="dense", tile_px=32)
    x = np.random.default_rng(4).normal(size=(3, 60, 60)).astype(np.float32)
    assert tn(x).tobytes() == tn(x.copy()).tobytes()


def test_refuses_patch_size_that_is_not_exact():
    with pytest.raises(ModelFileError, match="densely"):
        TileNet(ReferenceCNN(Architecture(patch_px=30)), mode="dense", tile_px=32)


@pytest.mark.parametrize("mode", ["dense", "fast"])
def test_normalising_never_writes_into_the_callers_pixels(mode):
    """A float32 tile is normalised inside the network's own copy (it used to be normalised in place:
    the caller's pixels, e.g. a tile that is a whole float32 block, came back changed)."""
    tn = TileNet(_net(5), mode=mode, tile_px=8)
    x = np.random.default_rng(6).uniform(0, 255, (3, tn.tile_input_px, tn.tile_input_px)).astype(np.float32)
    before = x.copy()
    mean, inv_std = np.full(3, 120, np.float32), np.full(3, 1 / 60, np.float32)
    a = tn(x, mean=mean, inv_std=inv_std)
    assert np.array_equal(x, before)
    assert tn(x, mean=mean, inv_std=inv_std).tobytes() == a.tobytes()
    np.testing.assert_allclose(a, tn((x - mean[:, None, None]) * inv_std[:, None, None]), rtol=0, atol=1e-5)
