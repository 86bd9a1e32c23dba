"""Cost per metre from probabilities (geonav.core.cost)."""
import numpy as np
import pytest

from geonav.core.cost import cost_from_probability, dequantize_probability, quantize_probability
from geonav.errors import InputError

W = np.array([30.0, -30.0, -20.0, 20.0])  # building, road, grass, debris (the thesis's urban weights)


def test_thesis_formula_with_floor():
    probs = np.array([[[1.0, 0.0, 0.0, 0.5]],     # building
                      [[0.0, 1.0, 0.0, 0.0]],     # road
                      [[0.0, 0.0, 1.0, 0.0]],     # grass
                      [[0.0, 0.0, 0.0, 0.5]]], dtype=np.float32)  # debris
    cost = cost_from_probability(probs, W, 30.0, 1.0)
    assert cost.dtype == np.float32 and cost.shape == (1, 4)
    # 30+30 = 60 ; 30-30 = 0 -> floor 1 ; 30-20 = 10 ; 30 + 15 + 10 = 55
    np.testing.assert_array_equal(cost, [[60.0, 1.0, 10.0, 55.0]])


def test_unknown_ground_costs_c_unknown_and_nan_propagates():
    probs = np.zeros((4, 2, 2), dtype=np.float32)
    probs[2, 1, 1] = np.nan
    cost = cost_from_probability(probs, W, 25.0, 2.0)
    assert cost[0, 0] == 25.0
    assert np.isnan(cost[1, 1]) and np.isfinite(cost).sum() == 3


def test_refusals():
    with pytest.raises(InputError):
        cost_from_probability(np.zeros((3, 2, 2)), W, 30.0, 1.0)
    with pytest.raises(InputError):
        cost_from_probability(np.zeros((4, 2, 2)), W, 30.0, 0.0)


def test_uint8_quantisation_round_trip():
    p = np.array([[[0.0, 1.0, 0.5, np.nan, 0.25]]], dtype=np.float32)
    q = quantize_probability(p)
    np.testing.assert_array_equal(q, [[[0, 254, 127, 255, 64]]])
    back = dequantize_probability(q)
    assert np.isnan(back[0, 0, 3])
    ok = ~np.isnan(p)
    assert np.max(np.abs(back[ok] - p[ok])) <= 0.5 / 254 + 1e-7
