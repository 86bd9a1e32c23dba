"""Thesis metrics (geonav.core.metrics) on hand-made outputs with expected values written inline."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.core.metrics import classification_report, confusion_matrix
from geonav.errors import InputError

# 6 patterns, 2 independent classes (Method A)
T = np.array([[1, -1], [1, 1], [-1, -1], [-1, 1], [1, -1], [-1, -1]], dtype=np.float32)
Y = np.array([[0.9, -0.8], [0.5, -0.2], [-1.0, -1.1], [0.3, 0.7], [-0.4, -0.9], [-0.6, 0.2]])
#            right right   right wrong   right right   wrong right  wrong right   right wrong


def test_method_a_rates_by_hand():
    r = classification_report(Y, T, class_names=["road", "tree"], method="A")
    assert r.n_patterns == 6
    assert r.rate == pytest.approx([4 / 6, 4 / 6])
    assert r.combined_rate == pytest.approx(2 / 6)  # only rows 0 and 2 have both right
    # class 0: tp 2 (rows 0,1), fn 1 (row 4), tn 2 (rows 2,5), fp 1 (row 3)
    assert r.precision[0] == pytest.approx(2 / 3)
    assert r.recall[0] == pytest.approx(2 / 3)
    assert r.iou[0] == pytest.approx(2 / 4)
    assert r.class_balanced_accuracy[0] == pytest.approx(0.5 * (2 / 3 + 2 / 3))
    # class 1: tp 1 (row 3), fn 1 (row 1), tn 3 (rows 0,2,4), fp 1 (row 5)
    assert r.precision[1] == pytest.approx(1 / 2)
    assert r.recall[1] == pytest.approx(1 / 2)
    assert r.iou[1] == pytest.approx(1 / 3)
    assert r.class_balanced_accuracy[1] == pytest.approx(0.5 * (1 / 2 + 3 / 4))
    assert r.balanced_accuracy == pytest.approx(np.mean(r.class_balanced_accuracy))
    assert r.frequency == pytest.approx([0.5, 2 / 6])
    assert r.confusion is None


def test_method_b_confusion_and_balanced_accuracy():
    t = -np.ones((7, 3))
    truth = [0, 0, 0, 1, 1, 2, 2]
    t[np.arange(7), truth] = 1
    y = -np.ones((7, 3))
    pred = [0, 0, 1, 1, 1, 2, 0]
    y[np.arange(7), pred] = 0.5
    cm = confusion_matrix(y, t)
    np.testing.assert_array_equal(cm, [[2, 1, 0], [0, 2, 0], [1, 0, 1]])
    r = classification_report(y, t, class_names=["road", "grass", "water"], method="B")
    assert r.confusion == cm.tolist()
    assert r.confusion_labels == ["road", "grass", "water"]
    assert r.balanced_accuracy == pytest.approx((2 / 3 + 1 + 1 / 2) / 3)
    assert r.combined_rate == pytest.approx(5 / 7)  # every output's sign right iff the argmax is right here


def test_single_output_method_b_is_a_two_by_two_table():
    t = np.array([[1], [1], [-1], [-1], [-1]], dtype=float)
    y = np.array([[0.2], [-0.1], [-0.5], [0.4], [-0.9]])
    r = classification_report(y, t, class_names=["building"], method="B")
    assert r.confusion == [[2, 1], [1, 1]]
    assert r.confusion_labels == ["absent", "building"]
    assert r.balanced_accuracy == pytest.approx(0.5 * (2 / 3 + 1 / 2))


def test_undefined_ratios_are_nan_and_json_none():
    t = np.array([[-1], [-1], [1]], dtype=float)
    y = np.array([[-1.0], [-1.0], [-1.0]])  # never predicts present
    r = classification_report(y, t, class_names=["water"])
    assert math.isnan(r.precision[0])
    assert r.recall[0] == 0.0 and r.iou[0] == 0.0
    d = r.to_dict()
    assert d["precision"] == [None] and d["class_names"] == ["water"]


def test_refusals():
    with pytest.raises(InputError, match="must both be"):
        classification_report(Y, T[:, :1], class_names=["a"])
    with pytest.raises(InputError, match="no patterns"):
        classification_report(np.zeros((0, 2)), np.zeros((0, 2)), class_names=["a", "b"])
    with pytest.raises(InputError, match="class names"):
        classification_report(Y, T, class_names=["a"])
    with pytest.raises(InputError, match="method"):
        classification_report(Y, T, class_names=["a", "b"], method="C")
