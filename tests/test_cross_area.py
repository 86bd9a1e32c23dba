"""Target-area calibration on a few hundred patterns, per-image normalisation, photometric augmentation."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from synthetic_training import make_dataset, write_synthetic


def test_subsample_split_is_balanced_bounded_and_seeded():
    from geonav.pipeline.evaluate import subsample_split
    ts = make_dataset(900, "B", seed=4)
    part = subsample_split(ts, 300, seed=1)
    counts = np.bincount(part.targets.argmax(1), minlength=3)
    assert len(part) <= 300 and counts.min() == counts.max() == 100
    again = subsample_split(ts, 300, seed=1)
    assert np.array_equal(part.patches, again.patches)
    assert subsample_split(ts, 5000) is ts


def test_calibrate_on_at_most_n_target_patterns(run_cli, tmp_path):
    data = write_synthetic(tmp_path / "b.npz", 1200, "B", seed=2)
    target = write_synthetic(tmp_path / "t.npz", 1500, "B", seed=3, split_share=(0.1, 0.4, 0.5))
    assert run_cli("train", data, "-o", tmp_path / "m.lrnav", "--epochs", "2", "--device", "cpu")[0] == 0
    code, out, err = run_cli("calibrate", tmp_path / "m.lrnav", target, "--max-patterns", "150",
                             "-o", tmp_path / "mt.lrnav", "--device", "cpu")
    assert code == 0, err
    assert "(150 patterns" in out and "ECE new cal" in out
    from geonav import load_model
    assert load_model(tmp_path / "mt.lrnav").meta["calibration"]["patterns"] == 150


def test_per_image_normalisation_ignores_a_gain_between_images(tmp_path):
    """A per-image model sees an image x 1.7 + 20 exactly as the original (so needs no rescale)."""
    from geonav.core.radiometry import standardise_patches
    ts = make_dataset(64, "B", seed=5)
    x = ts.patches.astype(np.float64)
    m, s = x.mean(axis=(0, 2, 3)), x.std(axis=(0, 2, 3))
    y = x * 1.7 + 20
    a = standardise_patches(x, np.zeros(64, int), [m], [s])
    b = standardise_patches(y, np.zeros(64, int), [m * 1.7 + 20], [s * 1.7])
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_photometric_augmentation_changes_patterns_within_bounds_and_is_seeded():
    from geonav.ml.augment import Augmenter
    x = torch.rand(32, 3, 29, 29) * 4 - 2  # standardised units
    outs = []
    for _ in range(2):
        aug = Augmenter("none", jitter=0.0, seed=7, device=torch.device("cpu"), patch_px=29, photometric=0.2)
        outs.append(aug.apply(x, None, None, slice(0, 32)))
    assert torch.equal(outs[0], outs[1])
    d = (outs[0] - x).abs()
    assert d.mean() > 0.01 and torch.isfinite(outs[0]).all()
    off = Augmenter("none", jitter=0.0, seed=7, device=torch.device("cpu"), patch_px=29, photometric=0.0)
    assert not off.active


def test_luminance_photometric_changes_every_band_alike():
    """--photometric-luminance: grey patterns stay grey (up to the per-pixel noise); the colour mode's
    per-band gain and saturation change shift them."""
    from geonav.ml.augment import Augmenter
    x = (torch.rand(256, 1, 29, 29) * 4 - 2).repeat(1, 3, 1, 1)  # grey: three equal bands
    shift = {}
    for colour in (True, False):
        aug = Augmenter("none", jitter=0.0, seed=3, device=torch.device("cpu"), patch_px=29, photometric=0.35,
                        photometric_colour=colour)
        out = aug.apply(x, None, None, slice(0, 256))
        assert (out - x).abs().mean() > 0.05  # both modes do change the patterns
        shift[colour] = (out[:, 0] - out[:, 1]).mean((1, 2)).abs()  # per pattern: band 1 vs band 2 offset
    # noise sd p/20 in 0..1 units = 0.07 standardised, averaged over 841 pixels: ~0.0024 per pattern
    assert shift[False].max() < 0.02
    assert shift[True].median() > 0.05


@pytest.mark.parametrize("norm", ["per-image"])
def test_train_per_image_records_it_and_classify_uses_the_images_statistics(tmp_path, norm, make_geotiff):
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.train import train_model
    from geonav.pipeline.classify import prepare_input
    ts = make_dataset(600, "B", seed=6)
    ts.meta["images"][0].update(mean=ts.mean.tolist(), std=ts.std.tolist())
    from geonav.io.datasetfile import write_dataset
    write_dataset(tmp_path / "s.npz", ts)
    res = train_model(tmp_path / "s.npz", tmp_path / "m.lrnav", normalisation=norm,
                      config=TrainConfig(epochs=1, device="cpu", photometric=0.2))
    b = res.bundle
    assert b.normalisation == "per-image" and np.allclose(b.mean, 0) and np.allclose(b.std, 1)
    rng = np.random.default_rng(0)
    img = (rng.random((3, 60, 60)) * 3000).astype(np.uint16)  # far outside the set's 0..255: no refusal
    plan = prepare_input(b, make_geotiff(img))
    np.testing.assert_allclose(plan.mean, img.reshape(3, -1).mean(1), rtol=1e-6)
    np.testing.assert_allclose(plan.std, img.reshape(3, -1).std(1), rtol=1e-6)


def test_train_arch_reference_is_the_thesis_network_and_wide_doubles_it(run_cli, tmp_path):
    from geonav import load_model
    data = write_synthetic(tmp_path / "b.npz", 300, "B", seed=2)
    for arch in ("reference", "wide"):
        code, out, err = run_cli("train", data, "-o", tmp_path / f"{arch}.lrnav", "--arch", arch, "--epochs", "1",
                                 "--device", "cpu")
        assert code == 0, err
    ref, wide = load_model(tmp_path / "reference.lrnav").net.arch, load_model(tmp_path / "wide.lrnav").net.arch
    assert (ref.conv1_maps, ref.conv2_maps, ref.hidden) == (6, 50, 100)
    assert (wide.conv1_maps, wide.conv2_maps, wide.hidden) == (12, 100, 200)


@pytest.mark.parametrize("channels,colour", [(3, True), (4, True), (3, False)])
def test_fused_photometric_transform_equals_the_documented_steps(channels, colour):
    """Oracle: the module docstring's steps one by one (gamma, gain, saturation, contrast, brightness,
    noise) on the same draws, against the fused implementation training uses."""
    from geonav.ml.augment import photometric_transform
    g = torch.Generator().manual_seed(5)
    b, p = 16, 0.3
    x = torch.randn(b, channels, 29, 29, generator=g)
    r = torch.rand(b, 4 + channels, generator=g) * 2 - 1
    noise = torch.randn(x.shape, generator=g)
    a = torch.rand(1, channels, 1, 1, generator=g) * 0.3 + 0.1
    bb = torch.rand(1, channels, 1, 1, generator=g) * 0.3 + 0.3
    col = lambda v: v.view(b, 1, 1, 1)  # noqa: E731
    u = (x * a + bb).clamp_min(0) ** col(torch.exp(r[:, 0] * p))
    if colour:
        u = u * (1 + r[:, 4:] * (p / 2)).view(b, channels, 1, 1)
        gm = u[:, :3].mean(1, keepdim=True)
        u = torch.cat([gm + col(1 + r[:, 1] * p) * (u[:, :3] - gm), u[:, 3:]], 1)
    m = u.mean((1, 2, 3), keepdim=True)
    u = m + col(1 + r[:, 2] * p) * (u - m) + col(r[:, 3] * (p / 2))
    want = (u + noise * (p / 20) - bb) / a
    got = photometric_transform(x.clone(), r, noise, p, a, bb, colour=colour)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)
