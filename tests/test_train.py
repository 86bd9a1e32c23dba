"""Training: SDLM's Hessian and step, learning a synthetic problem, determinism, early stop, fine-tuning."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import functional_call, jacrev, vmap

from geonav.core.metrics import classification_report
from geonav.errors import InputError
from geonav.ml.evaluate import raw_outputs
from geonav.ml.model import TANH_A, TANH_S, Architecture, ReferenceCNN
from geonav.ml.sdlm import SDLM, diagonal_hessian
from geonav.ml.train import TrainConfig, init_weights, train_forward, train_network
from synthetic_training import make_dataset


def _splits(ts):
    return {name: ts.select(name) for name in ("train", "test", "calibration")}


def _fit(ts, **cfg):
    s = _splits(ts)
    net = ReferenceCNN(Architecture(in_channels=3, n_classes=len(ts.class_names)))
    res = train_network(net, s["train"].patches, s["train"].targets, s["test"].patches, s["test"].targets,
                        mean=ts.mean, std=ts.std, config=TrainConfig(**{"device": "cpu", "threads": 1, "photometric": 0.0, **cfg}))
    return res, s


def _exact_gauss_newton(net, x):
    params = {k: v.detach() for k, v in net.named_parameters()}

    def out(p, xi):
        return functional_call(net, p, (xi[None],))[0]

    jac = vmap(jacrev(out), in_dims=(None, 0))(params, x)  # name -> (N, K, *shape)
    return {k: (j ** 2).sum(1).mean(0) for k, j in jac.items()}  # mean over patterns of sum_k (dy_k/dw)^2


@pytest.mark.parametrize("patch_px", [13, 29])
def test_diagonal_hessian_against_exact_gauss_newton(patch_px):
    arch = Architecture(in_channels=3, n_classes=3, patch_px=patch_px, conv1_maps=4, conv2_maps=6, hidden=8)
    net = ReferenceCNN(arch)
    init_weights(net, torch.Generator().manual_seed(1))
    x = torch.randn(16, 3, patch_px, patch_px, generator=torch.Generator().manual_seed(2))
    h = dict(zip([n for n, _ in net.named_parameters()], diagonal_hessian(net, x)))
    exact = _exact_gauss_newton(net, x)
    exact_layers = ("fc1", "fc2")  # every path from their weights to an output is unique
    for k in h:
        assert torch.all(h[k] >= 0) and torch.all(torch.isfinite(h[k])), k
        if k.split(".")[0] in exact_layers:
            torch.testing.assert_close(h[k], exact[k], rtol=1e-4, atol=1e-8)
        else:
            # LeCun's approximation drops the cross terms between paths that fan out and reconverge
            ratio = float(h[k].sum() / exact[k].sum())
            assert 0.1 < ratio < 10, (k, ratio)


def test_training_forward_is_bit_identical_to_the_module():
    net = ReferenceCNN(Architecture(n_classes=4))
    init_weights(net, torch.Generator().manual_seed(3))
    x = torch.randn(50, 3, 29, 29, generator=torch.Generator().manual_seed(4))
    consts = (torch.tensor(TANH_A), torch.tensor(TANH_S))
    with torch.no_grad():
        assert torch.equal(train_forward(net, x, consts), net(x))


def test_sdlm_step_is_lr_over_mu_plus_h_times_gradient():
    net = ReferenceCNN(Architecture(n_classes=2))
    opt = SDLM(net.parameters(), lr=0.05, mu=0.1)
    hs = [torch.rand_like(p) for p in net.parameters()]
    opt.set_hessian(hs)
    before = [p.detach().clone() for p in net.parameters()]
    loss = net(torch.randn(4, 3, 29, 29)).square().sum()
    loss.backward()
    opt.step()
    for p, b, h in zip(net.parameters(), before, hs):
        torch.testing.assert_close(p.detach(), b - 0.05 / (0.1 + h) * p.grad)
    after = [p.detach().clone() for p in net.parameters()]
    opt.step_with([p.grad for p in net.parameters()])  # the training loop's path: same update
    for p, a, b in zip(net.parameters(), after, before):
        torch.testing.assert_close(p.detach() - a, a - b)
    with pytest.raises(ValueError, match="does not match"):
        opt.set_hessian(hs[:-1])


@pytest.mark.parametrize("method", ["A", "B"])
@pytest.mark.parametrize("optimizer", ["sdlm", "adam"])
def test_synthetic_squares_learned_above_95_percent(method, optimizer):
    ts = make_dataset(2000, method, seed=11)
    res, s = _fit(ts, epochs=5, optimizer=optimizer, seed=0)
    raw = raw_outputs(res.net, s["test"].patches, mean=ts.mean, std=ts.std, device="cpu")
    rep = classification_report(raw, s["test"].targets, class_names=ts.class_names, method=method)
    assert rep.combined_rate > 0.95, (method, optimizer, rep.combined_rate, res.history)
    assert min(rep.rate) > 0.95
    assert res.history[-1]["loss"] < res.history[0]["loss"]
    assert all(h["patterns_per_s"] > 0 for h in res.history)


def test_training_is_deterministic_for_a_seed():
    ts = make_dataset(600, "A", seed=3)
    a, _ = _fit(ts, epochs=2, seed=5)
    b, _ = _fit(ts, epochs=2, seed=5)
    c, _ = _fit(ts, epochs=2, seed=6)
    sa, sb, sc = a.net.state_dict(), b.net.state_dict(), c.net.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]


def test_early_stop_returns_the_best_epoch():
    # random labels: the test loss can only get worse once the net starts memorising
    ts = make_dataset(500, "A", seed=4)
    rng = np.random.default_rng(0)
    ts.targets[:] = np.where(rng.random(ts.targets.shape) < 0.5, 1.0, -1.0)
    res, s = _fit(ts, epochs=25, optimizer="adam", lr=3e-3, lr_decay=1.0, patience=2)
    assert res.stopped_early and len(res.history) < 25
    losses = [h["test_loss"] for h in res.history]
    assert res.best_epoch == int(np.argmin(losses)) + 1
    assert all(v >= losses[res.best_epoch - 1] for v in losses[res.best_epoch:])
    raw = raw_outputs(res.net, s["test"].patches, mean=ts.mean, std=ts.std, device="cpu")
    now = 0.5 * float(((raw - s["test"].targets) ** 2).sum(1).mean())
    assert now == pytest.approx(losses[res.best_epoch - 1], rel=1e-5)


def test_fine_tuning_starts_from_given_weights_and_never_gets_worse():
    ts = make_dataset(800, "B", seed=8)
    first, s = _fit(ts, epochs=2, seed=0)
    start = {k: v.clone() for k, v in first.net.state_dict().items()}
    start_loss = first.history[first.best_epoch - 1]["test_loss"]
    res = train_network(first.net, s["train"].patches, s["train"].targets, s["test"].patches, s["test"].targets,
                        mean=ts.mean, std=ts.std, init=False,
                        config=TrainConfig(epochs=1, lr=1e-4, optimizer="sgd", device="cpu"))
    assert min(h["test_loss"] for h in res.history) <= start_loss + 1e-6 or res.best_epoch == 0
    moved = any(not torch.equal(start[k], v) for k, v in res.net.state_dict().items())
    assert moved == (res.best_epoch == 1)


def test_epoch_fraction_limits_patterns_seen():
    ts = make_dataset(600, "A", seed=9)
    seen = []
    s = _splits(ts)
    n = len(s["train"])
    net = ReferenceCNN(Architecture(n_classes=2))
    train_network(net, s["train"].patches, s["train"].targets, s["test"].patches, s["test"].targets,
                  mean=ts.mean, std=ts.std, config=TrainConfig(epochs=1, epoch_fraction=0.1, batch=8, device="cpu"),
                  progress=lambda done, total: seen.append((done, total)))
    assert seen[-1][0] == seen[-1][1] == round(0.1 * n)


def test_reference_size_and_width_scaling():
    from geonav.pipeline.train import architecture_for
    assert ReferenceCNN(architecture_for(3, 4, 29)).n_weights() == 133_510  # the thesis's count
    half = architecture_for(3, 4, 29, width=0.5)
    assert (half.conv1_maps, half.conv2_maps, half.hidden) == (3, 25, 50)
    assert architecture_for(4, 2, 29, width=2).conv2_maps == 100
    with pytest.raises(InputError, match="`width`"):
        architecture_for(3, 4, 29, width=0)


def test_refusals():
    with pytest.raises(InputError, match="optimizer 'rmsprop' is unknown"):
        TrainConfig(optimizer="rmsprop")
    with pytest.raises(InputError, match="lr_decay"):
        TrainConfig(lr_decay=1.5)
    ts = make_dataset(100, "A", seed=1)
    s = _splits(ts)
    net = ReferenceCNN(Architecture(n_classes=3))
    with pytest.raises(InputError, match=r"expects \(N, 3, 29, 29\) and \(N, 3\)"):
        train_network(net, s["train"].patches, s["train"].targets, s["test"].patches, s["test"].targets,
                      mean=ts.mean, std=ts.std, config=TrainConfig(device="cpu"))
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="no CUDA GPU"):
            raw_outputs(ReferenceCNN(), s["test"].patches, mean=ts.mean, std=ts.std, device="cuda")
    with pytest.raises(InputError, match="standard deviations"):
        raw_outputs(ReferenceCNN(Architecture(n_classes=2)), s["test"].patches, mean=ts.mean, std=np.zeros(3),
                    device="cpu")


def test_dihedral_gives_the_8_symmetries_of_the_square_and_keeps_the_centre():
    from geonav.ml.augment import dihedral
    x = torch.arange(2 * 3 * 5 * 5, dtype=torch.float32).view(2, 3, 5, 5)
    outs = [dihedral(x, k) for k in range(8)]
    assert outs[0] is x
    # all 8 differ (the input has no symmetry), each is a permutation of the pixels of every band
    assert len({tuple(o.flatten().tolist()) for o in outs}) == 8
    for o in outs:
        assert o.is_contiguous() and o.shape == x.shape
        assert torch.equal(o.flatten(2).sort(-1).values, x.flatten(2).sort(-1).values)
        assert torch.equal(o[:, :, 2, 2], x[:, :, 2, 2])  # the centre pixel (Method B's label) stays
    img = x[0, 0].numpy()
    want = [np.rot90(img, k % 4) if k < 4 else np.fliplr(np.rot90(img, k % 4)) for k in range(8)]
    for o, w in zip(outs, want):
        np.testing.assert_array_equal(o[0, 0].numpy(), w)
    with pytest.raises(InputError, match="0..7"):
        dihedral(x, 8)


def test_augmenter_gives_every_pattern_a_dihedral_image_of_itself():
    from geonav.ml.augment import Augmenter, dihedral
    aug = Augmenter("dihedral", jitter=0.0, seed=3, device=torch.device("cpu"), patch_px=29)
    offsets, jit = aug.draw(40, 2600)
    assert jit is None and len(offsets) == 40 and set(offsets) == set(range(8))
    again, _ = Augmenter("dihedral", jitter=0.0, seed=3, device=torch.device("cpu"), patch_px=29).draw(40, 2600)
    assert offsets == again  # seeded
    x = torch.randn(61, 3, 29, 29, generator=torch.Generator().manual_seed(0))  # a batch not divisible by 8
    for off in (0, 5):
        y = aug.apply(x, off, None, slice(0, 61))
        assert y.shape == x.shape and y.is_contiguous()
        used = []
        for i in range(61):
            match = [k for k in range(8) if torch.equal(y[i:i + 1], dihedral(x[i:i + 1], k))]
            assert len(match) == 1, i  # exactly one symmetry of the pattern itself, no pixel changed
            used.append(match[0])
        counts = np.bincount(used, minlength=8)
        assert counts.min() >= 7 and counts.max() <= 8  # all 8 symmetries, near-equal shares per batch
    jaug = Augmenter("none", jitter=0.2, seed=3, device=torch.device("cpu"), patch_px=29)
    offsets, jit = jaug.draw(1, 4)
    assert offsets is None and jit.shape == (2, 4)
    assert torch.all((jit[0] >= 0.8) & (jit[0] <= 1.2)) and torch.all(jit[1].abs() <= 0.2)
    y = jaug.apply(x[:4], None, jit, slice(0, 4))
    torch.testing.assert_close(y, x[:4] * jit[0].view(-1, 1, 1, 1) + jit[1].view(-1, 1, 1, 1))


def test_augmented_training_is_deterministic_learns_and_leaves_the_plain_run_alone():
    ts = make_dataset(600, "B", seed=3)
    a, s = _fit(ts, epochs=3, seed=5, augment="dihedral", jitter=0.1, weight_decay=1e-4)
    b, _ = _fit(ts, epochs=3, seed=5, augment="dihedral", jitter=0.1, weight_decay=1e-4)
    plain, _ = _fit(ts, epochs=3, seed=5, augment="none")
    sa, sb, sp = a.net.state_dict(), b.net.state_dict(), plain.net.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sp[k]) for k in sa)  # the augmentation did act
    raw = raw_outputs(a.net, s["test"].patches, mean=ts.mean, std=ts.std, device="cpu")
    rep = classification_report(raw, s["test"].targets, class_names=ts.class_names, method="B")
    assert rep.combined_rate > 0.9, rep.combined_rate  # the synthetic squares are symmetric: still learned
    with pytest.raises(InputError, match="augmentation 'mixup' is unknown"):
        TrainConfig(augment="mixup")
    with pytest.raises(InputError, match="jitter"):
        TrainConfig(jitter=1.5)
