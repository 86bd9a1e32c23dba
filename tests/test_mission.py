"""The simulated world: truth classes, true cost, sensor footprint, driving distance."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.core.mission import advance, dedupe_track, sensor_cells, true_cost_map, truth_index


def test_truth_index_dearest_class_wins_and_background_fills():
    masks = np.zeros((3, 2, 3), bool)
    masks[0, 0, 0] = masks[1, 0, 0] = True  # overlap of classes 0 and 1
    masks[1, 1, 1] = True
    valid = np.ones((2, 3), bool)
    valid[1, 2] = False
    w = np.array([30.0, -20.0, 5.0])
    idx = truth_index(masks, w, 2, valid)
    assert idx.tolist() == [[0, 2, 2], [2, 1, -1]]
    cost = true_cost_map(idx, w, 30.0, 1.0, valid)
    assert cost[0, 0] == 60 and cost[1, 1] == 10 and cost[0, 1] == 35 and np.isinf(cost[1, 2])
    no_bg = true_cost_map(truth_index(masks, w, None, valid), w, 30.0, 1.0, valid)
    assert no_bg[0, 1] == 30  # nothing known: c_unknown


def test_sensor_cells_is_the_disk_by_brute_force():
    shape = (40, 50)
    dx, dy = np.full(40, 0.5), np.full(40, 2.0)
    rr, cc = sensor_cells(shape, (20, 3), 7.0, dx, dy)
    got = set(zip(rr.tolist(), cc.tolist()))
    want = {(r, c) for r in range(40) for c in range(50) if ((r - 20) * 2.0) ** 2 + ((c - 3) * 0.5) ** 2 <= 49.0}
    assert got == want


def test_advance_covers_the_distance_in_metres():
    path = np.array([[0, 0], [0, 1], [1, 2], [2, 2], [3, 3]])
    dx, dy = np.ones(4), np.ones(4)
    j, m = advance(path, 0, 2.0, dx, dy)
    assert j == 2 and m == pytest.approx(1 + math.sqrt(2))
    j, m = advance(path, 0, math.inf, dx, dy)
    assert j == 4 and m == pytest.approx(2 + 2 * math.sqrt(2))
    assert advance(path, 4, 5.0, dx, dy) == (4, 0.0)
    r, c = dedupe_track(np.array([1, 1, 2, 2]), np.array([5, 5, 5, 6]))
    assert r.tolist() == [1, 2, 2] and c.tolist() == [5, 5, 6]
