"""Bayesian / CDF calibration, ECE and Brier (geonav.core.calibration, pure numpy)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from geonav.core.calibration import (Calibration, brier_score, expected_calibration_error, fit_calibration,
                                     raw_to_unit)
from geonav.errors import InputError


def _gauss(x, m, s):
    return np.exp(-0.5 * ((x - m) / s) ** 2) / (s * np.sqrt(2 * np.pi))


def _two_gaussians(n, prior, rng, m1=0.6, s1=0.35, m0=-0.5, s0=0.45):
    t = np.where(rng.random(n) < prior, 1.0, -1.0)
    x = np.where(t > 0, rng.normal(m1, s1, n), rng.normal(m0, s0, n))
    return x, t


@pytest.mark.parametrize("prior", [0.5, 0.2])
def test_bayes_matches_analytic_posterior(prior):
    rng = np.random.default_rng(1)
    x, t = _two_gaussians(40000, prior, rng)
    cal = fit_calibration(x[:, None], t[:, None], method="bayes")
    g = np.linspace(-1.3, 1.5, 57)
    p1, p0 = prior * _gauss(g, 0.6, 0.35), (1 - prior) * _gauss(g, -0.5, 0.45)
    exact = p1 / (p1 + p0)
    got = cal.apply(g[None, :], axis=0)[0]
    assert np.max(np.abs(got - exact)) < 0.04
    assert np.mean(np.abs(got - exact)) < 0.012
    assert cal.prior[0] == pytest.approx(prior, abs=0.01)


def test_calibrated_probabilities_bounded_and_monotone_even_for_bimodal_classes():
    rng = np.random.default_rng(2)
    n = 6000
    t = np.where(rng.random((n, 2)) < 0.4, 1.0, -1.0)
    # class 0: "present" outputs are bimodal (some strongly negative): the raw posterior is not monotone
    pos0 = np.where(rng.random(n) < 0.25, rng.normal(-1.2, 0.1, n), rng.normal(0.8, 0.3, n))
    x0 = np.where(t[:, 0] > 0, pos0, rng.normal(-0.3, 0.4, n))
    x1 = np.where(t[:, 1] > 0, rng.normal(1.5, 0.2, n), rng.normal(-1.5, 0.2, n))  # well separated
    raw = np.stack([x0, x1], axis=1)
    for method in ("bayes", "cdf"):
        cal = fit_calibration(raw, t, method=method)
        grid = np.linspace(-3, 3, 1001)
        p = cal.apply(np.stack([grid, grid]), axis=0)
        assert p.dtype == np.float32
        assert np.all((p >= 0) & (p <= 1))
        assert np.all(np.diff(p, axis=1) >= -1e-7), method
        assert np.all(np.diff(cal.table, axis=1) >= -1e-12)
    cal = fit_calibration(raw, t)
    # well separated class: confident at both ends
    assert cal.apply(np.array([[0.0], [1.6]]), axis=0)[1, 0] > 0.98
    assert cal.apply(np.array([[0.0], [-1.6]]), axis=0)[1, 0] < 0.02


def test_cdf_variant_is_product_of_cdfs():
    rng = np.random.default_rng(3)
    x, t = _two_gaussians(5000, 0.5, rng)
    cal = fit_calibration(x[:, None], t[:, None], method="cdf", bins=32)
    x = np.clip(x, -1.7159, 1.7159)  # outputs beyond the scaled tanh's range count as its ends
    g = cal.grid
    pos, neg = np.sort(x[t > 0]), np.sort(x[t < 0])
    want = (np.searchsorted(pos, g, side="right") / pos.size) * (np.searchsorted(neg, g, side="right") / neg.size)
    np.testing.assert_allclose(cal.table[0], want, atol=1e-12)
    assert cal.method == "cdf"


def test_calibration_lowers_ece_and_brier():
    rng = np.random.default_rng(4)
    x, t = _two_gaussians(20000, 0.3, rng)
    half = x.size // 2
    cal = fit_calibration(x[:half, None], t[:half, None])
    raw_p = raw_to_unit(x[half:, None])
    cal_p = cal.apply(x[half:, None], axis=1)
    tt = t[half:, None]
    assert expected_calibration_error(cal_p, tt)[0] < 0.02 < expected_calibration_error(raw_p, tt)[0]
    assert brier_score(cal_p, tt)[0] < brier_score(raw_p, tt)[0]


def test_no_data_region_stays_near_prior_not_confident():
    # outputs only in [-0.2, 0.2]: the table far outside must not claim certainty
    rng = np.random.default_rng(5)
    t = np.where(rng.random(4000) < 0.3, 1.0, -1.0)
    x = rng.uniform(-0.2, 0.2, 4000)
    cal = fit_calibration(x[:, None], t[:, None])
    p = cal.apply(np.array([[-1.7, 0.0, 1.7]]), axis=0)[0]
    assert np.all(np.abs(p - 0.3) < 0.1)


def test_apply_axes_nan_and_json_round_trip():
    rng = np.random.default_rng(6)
    raw = rng.normal(0, 0.8, (3000, 3))
    t = np.where(raw + rng.normal(0, 0.5, raw.shape) > 0, 1.0, -1.0)
    cal = fit_calibration(raw, t)
    img = rng.normal(0, 1, (3, 7, 5))
    img[1, 2, 3] = np.nan
    p_img = cal.apply(img, axis=0)
    assert p_img.shape == (3, 7, 5) and np.isnan(p_img[1, 2, 3])
    p_rows = cal.apply(np.moveaxis(img, 0, -1), axis=-1)
    np.testing.assert_array_equal(np.moveaxis(p_rows, -1, 0), p_img)
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_array_equal(back.apply(img, axis=0), p_img)
    assert back.method == "bayes" and back.n_samples == 3000
    with pytest.raises(InputError, match="3 classes"):
        cal.apply(img[:2], axis=0)


def test_refusals():
    raw = np.zeros((10, 2))
    t = -np.ones((10, 2))
    t[:5, 1] = 1
    with pytest.raises(InputError, match="class 0 is never present"):
        fit_calibration(raw, t)
    with pytest.raises(InputError, match="must both be"):
        fit_calibration(raw, t[:, :1])
    with pytest.raises(InputError, match="unknown"):
        fit_calibration(raw, -t, method="platt")
    with pytest.raises(InputError, match="NaN"):
        fit_calibration(np.full((10, 2), np.nan), np.where(np.arange(20).reshape(10, 2) % 3, 1.0, -1.0))
    with pytest.raises(InputError, match="not a calibration"):
        Calibration.from_dict({"grid": [0, 1]})
    bad = fit_calibration(np.array([[-1.0], [1.0]]), np.array([[-1.0], [1.0]])).to_dict()
    bad["table"][0] = bad["table"][0][::-1]
    with pytest.raises(InputError, match="inconsistent"):
        Calibration.from_dict(bad)


def test_ece_and_brier_hand_values():
    t = np.array([[1], [-1], [-1], [1], [-1], [-1], [-1], [-1], [-1], [-1]], dtype=float)
    p_one = np.ones((10, 1))
    assert expected_calibration_error(p_one, t)[0] == pytest.approx(0.8)
    assert brier_score(p_one, t)[0] == pytest.approx(0.8)
    p = np.full((10, 1), 0.2)
    assert expected_calibration_error(p, t)[0] == pytest.approx(0.0, abs=1e-12)
    assert brier_score(p, t)[0] == pytest.approx((2 * 0.64 + 8 * 0.04) / 10)
    # two bins: p=0.1 for 5 patterns with 1 positive (|0.1-0.2|), p=0.9 for 5 with 5 positive (|0.9-1|)
    p2 = np.array([0.1] * 5 + [0.9] * 5)[:, None]
    t2 = np.array([1, -1, -1, -1, -1, 1, 1, 1, 1, 1], dtype=float)[:, None]
    assert expected_calibration_error(p2, t2, bins=10)[0] == pytest.approx(0.5 * 0.1 + 0.5 * 0.1)
    # a perfectly calibrated forecaster has a small ECE
    rng = np.random.default_rng(7)
    pr = rng.random((50000, 1))
    y = np.where(rng.random((50000, 1)) < pr, 1.0, -1.0)
    assert expected_calibration_error(pr, y)[0] < 0.01
    np.testing.assert_allclose(raw_to_unit(np.array([-1.7159, 0.0, 1.7159, 3.0])), [0, 0.5, 1, 1])


def test_core_modules_stay_pure():
    import subprocess
    import sys
    code = ("import sys, geonav.core.calibration, geonav.core.metrics; "
            "bad = [m for m in ('torch', 'rasterio', 'click', 'dask') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("deploy", [0.25, 0.6])
def test_prior_reweights_the_class_densities_of_an_unrepresentative_split(deploy):
    """Calibration split with 45 % positives, deployment prior 25 % / 60 %: Bayes with the given prior."""
    rng = np.random.default_rng(7)
    x, t = _two_gaussians(40000, 0.45, rng)
    cal = fit_calibration(x[:, None], t[:, None], prior=np.array([deploy]))
    g = np.linspace(-1.3, 1.5, 57)
    p1, p0 = deploy * _gauss(g, 0.6, 0.35), (1 - deploy) * _gauss(g, -0.5, 0.45)
    got = cal.apply(g[None, :], axis=0)[0]
    assert np.mean(np.abs(got - p1 / (p1 + p0))) < 0.012 and np.max(np.abs(got - p1 / (p1 + p0))) < 0.04
    assert cal.prior[0] == deploy
    # on deployment data drawn with that prior the reweighted table is calibrated, the split's is not
    xd, td = _two_gaussians(40000, deploy, np.random.default_rng(8))
    plain = fit_calibration(x[:, None], t[:, None])
    e_new = expected_calibration_error(cal.apply(xd[:, None], axis=1), td[:, None])[0]
    e_old = expected_calibration_error(plain.apply(xd[:, None], axis=1), td[:, None])[0]
    assert e_new < 0.01 < e_old
    with pytest.raises(InputError, match="strictly between 0 and 1"):
        fit_calibration(x[:, None], t[:, None], prior=np.array([1.0]))
    with pytest.raises(InputError, match="must hold 1"):
        fit_calibration(x[:, None], t[:, None], prior=np.array([0.2, 0.3]))


def test_exclusive_calibration_sums_to_one_and_survives_json():
    rng = np.random.default_rng(9)
    cls = rng.integers(0, 3, 6000)
    t = -np.ones((6000, 3))
    t[np.arange(6000), cls] = 1
    raw = np.clip(t * 0.8 + rng.normal(0, 0.6, t.shape), -1.7, 1.7)
    cal = fit_calibration(raw, t, exclusive=True)
    indep = fit_calibration(raw, t)
    p = cal.apply(raw, axis=1)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-5)
    assert abs(indep.apply(raw, axis=1).sum(axis=1) - 1).max() > 0.05  # not so without the option
    # the normalisation keeps the ranking of the classes of each pattern
    np.testing.assert_array_equal(p.argmax(1), indep.apply(raw, axis=1).argmax(1))
    img = np.moveaxis(raw[:20].reshape(4, 5, 3), -1, 0).copy()
    img[1, 2, 3] = np.nan
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.exclusive and not Calibration.from_dict(indep.to_dict()).exclusive
    np.testing.assert_array_equal(back.apply(img, axis=0), cal.apply(img, axis=0))
    assert np.isnan(cal.apply(img, axis=0)[:, 2, 3]).all()  # a missing output leaves the pixel undefined
    assert not fit_calibration(raw[:, :1], t[:, :1], exclusive=True).exclusive  # one class: nothing to share
