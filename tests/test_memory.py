"""The pattern memory: balance per class, ring-buffer recency, reservoir retention, the file."""
from __future__ import annotations

import numpy as np
import pytest

from geonav.core.memory import PatternMemory, model_fingerprint, pattern_groups
from geonav.errors import InputError, MemoryFileError
from geonav.io.memoryfile import load_memory, save_memory


def _patterns(n, cls, K=3, value=None):
    """n Method B patterns of class ``cls``; pixel value = running id (mod 256) so patterns are traceable."""
    ids = np.arange(n) if value is None else np.full(n, value)
    p = np.broadcast_to((ids % 256).astype(np.uint8)[:, None, None, None], (n, 2, 5, 5)).copy()
    t = -np.ones((n, K), np.float32)
    t[:, cls] = 1
    return p, t


def _mem(S=4, L=3, method="B", K=3):
    return PatternMemory.empty(class_names=[f"c{i}" for i in range(K)], method=method, fingerprint="f",
                               channels=2, patch_px=5, short_per_class=S, long_per_class=L)


def test_no_class_crowds_out_another():
    rng = np.random.default_rng(0)
    m = _mem()
    m.add(*_patterns(2, 0), cycle=0, rng=rng)
    m.add(*_patterns(1000, 1), cycle=1, rng=rng)  # a flood of one class
    c = m.counts()
    assert c["c0"] == {"short": 2, "long": 0, "evicted": 0}  # the rare class is untouched
    assert c["c1"]["short"] == 4 and c["c1"]["long"] == 3 and c["c1"]["evicted"] == 996
    p, t = m.balanced_sample(50, rng)
    groups = pattern_groups(t, "B")
    assert np.bincount(groups, minlength=3).tolist() == [50, 50, 0]


def test_ring_keeps_the_most_recent_and_reservoir_the_evicted():
    rng = np.random.default_rng(1)
    m = _mem(S=4, L=3)
    p, t = _patterns(10, 2)
    m.add(p, t, cycle=7, rng=rng)
    S = m.short_per_class
    ring = sorted(int(v) for v in m.patches[2, :S][:, 0, 0, 0])
    assert ring == [6, 7, 8, 9]
    kept = [int(v) for v in m.patches[2, S:][m.filled[2, S:]][:, 0, 0, 0]]
    assert len(kept) == 3 and set(kept) <= set(range(6))  # only evicted patterns reach the reservoir
    assert np.all(m.cycle[2][m.filled[2]] == 7)


def test_reservoir_is_uniform_over_old_periods():
    """Reservoir sampling: every evicted pattern equally likely to be retained (chi-square-free check:
    each of the 20 evicted ids kept in 15 % (3/20) of 4000 runs, within 4 standard errors)."""
    hits = np.zeros(20)
    runs = 4000
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        m = _mem(S=2, L=3)
        m.add(*_patterns(22, 0), cycle=0, rng=rng)
        hits[m.patches[0, 2:][:, 0, 0, 0]] += 1
    share = hits / runs
    se = np.sqrt(0.15 * 0.85 / runs)
    assert np.all(np.abs(share - 0.15) < 4 * se), share


def test_method_a_groups_and_none_group():
    t = np.array([[1, -1], [-1, 1], [1, 1], [-1, -1]], np.float32)
    assert pattern_groups(t, "A").tolist() == [0, 1, 0, 2]
    with pytest.raises(InputError, match="exactly one"):
        pattern_groups(t, "B")
    m = _mem(method="A", K=2)
    assert m.group_names == ("c0", "c1", "(none)")


def test_add_refuses_wrong_shapes():
    m = _mem()
    p, t = _patterns(3, 0)
    with pytest.raises(InputError, match="do not fit"):
        m.add(p[:, :1], t, cycle=0, rng=np.random.default_rng(0))


def test_with_classes_keeps_patterns_and_marks_new_class_absent():
    rng = np.random.default_rng(0)
    m = _mem(K=2)
    m.add(*_patterns(3, 1, K=2), cycle=0, rng=rng)
    m2 = m.with_classes(["c0", "c1", "new"], "g")
    assert m2.counts()["c1"]["short"] == 3 and m2.fingerprint == "g"
    _, t, _ = m2.contents()
    assert np.all(t[:, 2] == -1) and np.all(t[:, 1] == 1)
    with pytest.raises(InputError, match="must start with"):
        m.with_classes(["x", "c1"], "g")


def test_file_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(0)
    m = _mem()
    m.add(*_patterns(9, 1), cycle=3, rng=rng)
    f = tmp_path / "mem.npz"
    save_memory(f, m)
    back = load_memory(f, fingerprint="f")
    for k in ("patches", "targets", "filled", "cycle", "head", "evicted"):
        assert np.array_equal(getattr(back, k), getattr(m, k))
    assert back.class_names == m.class_names and back.short_per_class == 4
    with pytest.raises(MemoryFileError, match="belongs to another model"):
        load_memory(f, fingerprint="other")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(MemoryFileError, match="not a memory file"):
        load_memory(bad)
    with pytest.raises(MemoryFileError, match="no such"):
        load_memory(tmp_path / "none.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(2))
    with pytest.raises(MemoryFileError, match="missing"):
        load_memory(tmp_path / "other.npz")


def test_fingerprint_ignores_weights_but_not_classes():
    a = model_fingerprint(class_names=["b", "o"], method="B", bands=[1, 2, 3], patch_px=29, mean=[1, 2, 3], std=[1, 1, 1])
    b = model_fingerprint(class_names=["b", "o"], method="b", bands=[1, 2, 3], patch_px=29, mean=[1, 2, 3], std=[1, 1, 1])
    c = model_fingerprint(class_names=["b", "x"], method="B", bands=[1, 2, 3], patch_px=29, mean=[1, 2, 3], std=[1, 1, 1])
    assert a == b != c
