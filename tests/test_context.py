"""The context network end to end: its reach against gradients, tiles against the plain module, block and thread
independence through the engine, the model file, training on chips through the CLI, and its refusals."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import MA_IMAGE, MA_LABELS
from geonav.ml.context import ContextArchitecture, ContextNet, ContextTileNet, logits_to_raw


def _random_bn(net: ContextNet, seed: int = 0) -> ContextNet:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.bias.shape, generator=g) - 0.5)
    return net.eval()


@pytest.mark.parametrize("widths", [(4, 8), (4, 8, 8), (4, 8, 8, 8)])
def test_reach_is_exactly_what_the_gradients_show(widths):
    arch = ContextArchitecture(widths=widths)
    net = _random_bn(ContextNet(arch))
    s = 4 * arch.down_px + 2 * arch.reach_px + 8
    s += -s % arch.down_px
    torch.manual_seed(1)
    reach = 0
    c = s // 2
    for _ in range(3):  # a few inputs: a pixel whose every ReLU on some path is off shows no gradient there
        x = torch.randn(1, 3, s, s, requires_grad=True)
        y = net(x)
        for d in range(arch.down_px):  # every pooling phase
            g, = torch.autograd.grad(y[0, :, c + d, c + d].sum(), x, retain_graph=True)
            nz = (g[0].abs().sum(0) > 0).nonzero()
            if len(nz):
                reach = max(reach, int((c + d - nz.min(0).values).max()), int((nz.max(0).values - (c + d)).max()))
    assert reach == arch.reach_px
    assert arch.halo_px >= arch.reach_px and arch.halo_px % arch.down_px == 0
    assert ContextArchitecture().receptive_field_px >= 100  # the default sees ~100 px (~100 m at 1 m)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_tile_equals_the_module_on_the_same_window(precision):
    from geonav.ml.precision import bf16_support
    if precision == "bf16" and not bf16_support("cpu")[0]:
        pytest.skip(f"no fast bf16 here: {bf16_support('cpu')[1]}")
    arch = ContextArchitecture(widths=(8, 16, 32))
    net = _random_bn(ContextNet(arch), 3)
    tile = ContextTileNet(net, tile_px=32, precision=precision)
    x = np.random.default_rng(1).normal(size=(3, tile.tile_input_px, tile.tile_input_px)).astype(np.float32)
    with torch.no_grad():
        ref = logits_to_raw(net(torch.from_numpy(x)[None]))[0].numpy()
    h = arch.halo_px
    ref = ref[:, h:h + 32, h:h + 32]
    got = tile(x)
    tol = 1e-4 if precision == "fp32" else 0.08  # bf16: 8 mantissa bits through every convolution
    assert got.shape == (2, 32, 32) and np.abs(got - ref).max() < tol
    assert np.abs(got).max() <= 1.7159 + 1e-6


@pytest.fixture(scope="module")
def context_bundle():
    from geonav.ml.bundle import ModelBundle
    torch.manual_seed(0)
    net = _random_bn(ContextNet(ContextArchitecture(n_classes=2, widths=(8, 16, 32, 32))), 5)
    return ModelBundle(net=net, class_names=("building", "other"), method="B", bands=(1, 2, 3),
                       mean=np.zeros(3), std=np.ones(3), normalisation="per-image")


def _image(h=300, w=260, seed=0):
    from classify_helpers import smooth_image
    return smooth_image(h, w, seed=seed)


def test_engine_bytes_do_not_depend_on_block_size_threads_or_nodata_layout(context_bundle):
    from geonav import classify_array
    from geonav.ml.device import set_cpu_threads
    img = _image()
    valid = np.ones(img.shape[1:], bool)
    valid[:20, :] = False          # a nodata border
    keep = torch.get_num_threads()
    try:
        ref = None
        for threads, block in ((2, 4096), (1, 64), (2, 100), (1, 16)):
            set_cpu_threads(threads)
            p = classify_array(context_bundle, img, valid, device="cpu", block_px=block).values
            ref = p if ref is None else ref
            assert p.tobytes() == ref.tobytes(), (threads, block)
    finally:
        torch.set_num_threads(keep)
    assert np.isnan(ref[:, :20]).all() and np.isfinite(ref[:, 20:]).all()  # valid where the pixel is
    assert np.allclose(ref.sum(0)[20:], 1.0, atol=1e-5)                     # exclusive classes
    # the whole image through the plain module (zero-padded beyond the image, as the tiles see it)
    from geonav.core.radiometry import band_stats
    mean, std = band_stats(img, valid)
    x = (img.astype(np.float32) - mean[:, None, None].astype(np.float32)) / std[:, None, None].astype(np.float32)
    x[:, ~valid] = 0
    h = context_bundle.net.arch.halo_px
    d = context_bundle.net.arch.down_px
    H, W = img.shape[1:]
    pad = np.zeros((3, -(-(H + 2 * h) // d) * d, -(-(W + 2 * h) // d) * d), np.float32)
    pad[:, h:h + H, h:h + W] = x
    with torch.no_grad():
        raw = logits_to_raw(context_bundle.net(torch.from_numpy(pad)[None]))[0, :, h:h + H, h:h + W].numpy()
    p_module = (raw + 1.7159) / (2 * 1.7159)
    assert np.nanmax(np.abs(ref[:, 20:] - p_module[:, 20:])) < 1e-4


def test_fast_mode_is_refused_with_the_fix(context_bundle):
    from geonav import classify_array
    from geonav.errors import InputError
    with pytest.raises(InputError, match="mode.*dense"):
        classify_array(context_bundle, _image(), mode="fast", device="cpu")


def test_model_file_round_trips_without_pickle(tmp_path, context_bundle):
    from geonav import classify_array, load_model, save_model
    from geonav.ml.dense import bundle_fingerprint
    path = tmp_path / "ctx.lrnav"
    save_model(path, context_bundle)
    with open(path, "rb") as f:
        assert b"pickle" not in f.read(4096).lower()
    back = load_model(path)
    assert isinstance(back.net, ContextNet) and back.net.arch == context_bundle.net.arch
    assert bundle_fingerprint(back) == bundle_fingerprint(context_bundle)
    img = _image(120, 140, seed=4)
    a = classify_array(context_bundle, img, device="cpu").values
    b = classify_array(back, img, device="cpu").values
    assert a.tobytes() == b.tobytes()


def test_train_cli_on_chips_then_classify_evaluate_calibrate(tmp_path, run_cli):
    import rasterio
    chips = tmp_path / "ma.lrchips"
    code, out, err = run_cli("dataset", MA_IMAGE, MA_LABELS, "--class-field", "class", "--classes", "1=building",
                             "--method", "chips", "--background", "other", "--chip-px", "128", "-o", chips)
    assert code == 0, err
    assert "chips of 128x128 px" in out and (tmp_path / "ma.png").exists()
    model = tmp_path / "ctx.lrnav"
    code, out, err = run_cli("train", chips, "-o", model, "--epochs", "2", "--steps-per-epoch", "3", "--widths",
                             "8,16,32,32", "--device", "cpu", "--threads", "1")
    assert code == 0, err
    assert "context network" in out and "test chips:" in out and "labelled pixels" in out
    assert err.count("validation balanced accuracy") == 2
    code, out, err = run_cli("evaluate", model, chips, "--split", "validation")
    assert code == 0 and "validation chips" in out, err
    code, out, err = run_cli("calibrate", model, chips, "--max-patterns", "500", "-o", tmp_path / "cal.lrnav")
    assert code == 0 and "500 pixels" in out, err
    probs = tmp_path / "p.tif"
    code, out, err = run_cli("classify", model, MA_IMAGE, "-o", probs, "--device", "cpu", "--no-quicklook")
    assert code == 0, err
    with rasterio.open(probs) as src:
        p = src.read()
        assert src.descriptions == ("building", "other") and p.shape[1:] == (901, 1182)
    assert np.isfinite(p).mean() > 0.95  # valid wherever the pixel is (the reference loses a 14 px border)
    # the architectures do not mix: a patch set cannot train the context network, nor chips the reference
    code, _, err = run_cli("train", chips, "-o", tmp_path / "r.lrnav", "--arch", "reference")
    assert code == 1 and "chips set" in err and "--method B" in err
    code, _, err = run_cli("classify", model, MA_IMAGE, "-o", tmp_path / "f.tif", "--mode", "fast")
    assert code == 1 and "--mode dense" in err


def _calibrated_context(seed=5):
    from geonav.core.calibration import Calibration
    from geonav.ml.bundle import ModelBundle
    torch.manual_seed(seed)
    net = _random_bn(ContextNet(ContextArchitecture(n_classes=2, widths=(8, 16, 32, 32))), seed)
    g = np.linspace(-1.7159, 1.7159, 9)
    cal = Calibration(grid=g, table=np.stack([np.linspace(0.02, 0.97, 9), np.linspace(0.04, 0.95, 9)]),
                      prior=np.full(2, 0.5), exclusive=True)
    return ModelBundle(net=net, class_names=("building", "other"), method="B", bands=(1, 2, 3),
                       mean=np.full(3, 110.0), std=np.full(3, 45.0), calibration=cal)


def test_route_model_with_the_context_network_equals_classify_then_route(tmp_path):
    """The lazy route's floor stays admissible for the context network: the same path and cost as
    classifying everything first."""
    import rasterio
    from rasterio.windows import Window as RioWindow
    from pyproj import Transformer
    from conftest import SAMPLES
    from geonav.io.profiles import load_profile
    from geonav.pipeline.classify import classify_image
    from geonav.pipeline.lazy_route import route_from_image
    from geonav.pipeline.route import route_on_raster
    profile = SAMPLES / "demo" / "mission.toml"
    img = tmp_path / "crop.tif"
    with rasterio.open(MA_IMAGE) as ds:
        prof = ds.profile
        win = RioWindow(300, 200, 512, 384)
        prof.update(width=512, height=384, transform=ds.window_transform(win))
        data = ds.read(window=win)
    with rasterio.open(img, "w", **prof) as dst:
        dst.write(data)
    bundle = _calibrated_context()
    classify_image(bundle, img, tmp_path / "p.tif", cost_path=tmp_path / "cost.tif", block_px=128, device="cpu",
                   cost_profile=load_profile(profile).cost, quicklook=False)
    with rasterio.open(img) as ds:
        to_ll = Transformer.from_crs(ds.crs, "EPSG:4326", always_xy=True)
        ll = lambda r, c: to_ll.transform(*ds.xy(r, c))  # noqa: E731
        kw = dict(profile=profile, start=ll(30, 30), goal=ll(350, 480))
    ref = route_on_raster(tmp_path / "cost.tif", **kw)
    lazy = route_from_image(bundle, img, block_px=128, device="cpu", **kw)
    assert np.array_equal(lazy.route.rows, ref.route.rows) and np.array_equal(lazy.route.cols, ref.route.cols)
    assert lazy.route.total("cost") == pytest.approx(ref.route.total("cost"), rel=1e-9)
    assert lazy.blocks_classified > 0


def test_batch_with_the_context_network_equals_classify_of_the_merged_image(tmp_path):
    """Seams included: each tile reads its context (the network's halo) from its neighbours through the group's
    VRT, on a LocalCluster of one worker."""
    from test_batch import cut_tiles, read_bits
    from geonav import save_model
    from geonav.config import CostProfile
    from geonav.pipeline.batch import run_batch
    from geonav.pipeline.classify import classify_image
    bundle = _calibrated_context(7)
    model = tmp_path / "ctx.lrnav"
    save_model(model, bundle)
    merged, tiles = cut_tiles(tmp_path / "in")
    prof = CostProfile({"building": 30.0, "other": -25.0})
    classify_image(bundle, merged, tmp_path / "p.tif", cost_path=tmp_path / "c.tif", cost_profile=prof, device="cpu",
                   quicklook=False)
    res = run_batch(str(model), [str(tmp_path / "in" / "tiles")], tmp_path / "out", profile=prof, mode="dense",
                    workers=1)
    assert res.ok, res.failed
    for a_path, b_path in ((tmp_path / "p.tif", tmp_path / "out" / "probs.vrt"), (tmp_path / "c.tif", tmp_path / "out" / "cost.vrt")):
        a, ta, _ = read_bits(a_path)
        b, tb, _ = read_bits(b_path)
        assert ta == tb
        np.testing.assert_array_equal(a, b)


def test_classify_warns_once_far_from_every_training_area(tmp_path, run_cli, caplog):
    """Ground distance > 50 km and colour distance > 1 sd from every recorded area: one warning, the fix named;
    near in either respect: no warning."""
    from geonav import save_model
    from geonav.core.areas import area_distances
    b = _calibrated_context(2)
    far = {"name": "elsewhere", "footprint": {"type": "Polygon", "coordinates": [[[100, 50], [100.1, 50], [100.1, 50.1],
                                                                               [100, 50.1], [100, 50]]]},
           "mean": [20.0, 20.0, 20.0], "std": [5.0, 5.0, 5.0], "pixels_per_class": [1, 1], "images": ["x.tif"]}
    b.meta = {"areas": [far]}
    model = tmp_path / "far.lrnav"
    save_model(model, b)
    import rasterio
    from rasterio.windows import Window as RioWindow
    crop = tmp_path / "crop.tif"
    with rasterio.open(MA_IMAGE) as src:
        prof = dict(src.profile, width=200, height=200, transform=src.window_transform(RioWindow(300, 300, 200, 200)))
        data = src.read(window=RioWindow(300, 300, 200, 200))
    with rasterio.open(crop, "w", **prof) as dst:
        dst.write(data)
    with caplog.at_level("WARNING"):
        code, out, err = run_cli("classify", model, crop, "-o", tmp_path / "p.tif", "--device", "cpu",
                                 "--no-quicklook")
    assert code == 0, err
    said = [r.getMessage() for r in caplog.records if "km from the nearest area" in r.getMessage()]
    assert len(said) == 1 and "elsewhere" in said[0] and "calibrate" in said[0]
    caplog.clear()
    # the same colours as the image: no warning however far
    px = data.reshape(3, -1).astype(float)
    near_colour = dict(far, mean=list(px.mean(1)), std=list(px.std(1)))
    b.meta = {"areas": [near_colour]}
    save_model(model, b)
    with caplog.at_level("WARNING"):
        code, out, err = run_cli("classify", model, crop, "-o", tmp_path / "p2.tif", "--device", "cpu",
                                 "--no-quicklook")
    assert code == 0 and not [r for r in caplog.records if "km from the nearest area" in r.getMessage()], err
    d = area_distances([far], (-71.0, 42.3), [100.0, 100.0, 100.0])[0]
    assert d.km > 5000 and d.colour == pytest.approx(16.0)
