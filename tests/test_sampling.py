"""Method A / B rules, splits and selection on small synthetic masks with hand-placed shapes."""
import numpy as np
import pytest

from geonav.core.sampling import candidates_method_a, candidates_method_b, check_patch_px
from geonav.core.selection import allocate, select_method_a, select_method_b
from geonav.core.splits import (CALIBRATION, TEST, TRAIN, SplitSpec, assign_image_splits, footprint_split,
                                split_regions, window_sums, window_sums_numpy)
from geonav.errors import InputError


def _scene():
    """20x20, P=5. Class 0: 3x3 square rows/cols 5..7. Class 1: 2x2 square rows/cols 7..8 (overlaps at (7,7)).
    Pixel (15,15) is nodata."""
    m = np.zeros((2, 20, 20), dtype=bool)
    m[0, 5:8, 5:8] = True
    m[1, 7:9, 7:9] = True
    valid = np.ones((20, 20), dtype=bool)
    valid[15, 15] = False
    return m, valid, np.zeros((20, 20), dtype=np.int8)


def test_method_a_presence_absence_ambiguity_exact():
    m, valid, region = _scene()
    a = candidates_method_a(m[:1], valid, region, patch_px=5, min_pixels=4)
    # 16x16 centres; the square overlaps a patch centred at (r, c) on o(r)*o(c) pixels, o = 1,2,3,3,3,2,1 for 3..9
    assert a.n_candidates == 256
    assert a.discarded == {"split_gap": 0, "nodata": 25, "unlabelled": 0, "ambiguous": 24}
    assert a.n_eligible == 256 - 25 - 24
    got = {(int(r), int(c)): bool(p) for r, c, p in zip(a.rows, a.cols, a.labels[:, 0])}
    assert got[(6, 6)] and got[(4, 4)] and got[(8, 5)]           # 9, 4 and 6 pixels: present
    assert (3, 6) not in got and (9, 9) not in got               # 3 and 1 pixels: ambiguous
    assert got[(10, 6)] is False and got[(2, 2)] is False        # 0 pixels: absent
    assert sum(got.values()) == 25                               # rows 4..8 x cols 4..8


def test_method_a_two_classes_independent_targets():
    m, valid, region = _scene()
    a = candidates_method_a(m, valid, region, patch_px=5, min_pixels=4)
    got = {(int(r), int(c)): tuple(p) for r, c, p in zip(a.rows, a.cols, a.labels)}
    assert got[(7, 7)] == (True, True)       # both present: several +1 are allowed in Method A
    assert got[(4, 4)] == (True, False)      # class 1 does not reach rows/cols <= 4
    assert (5, 5) not in got                 # class 1 covers 1 pixel: ambiguous
    sel = select_method_a([a], 50, rng=np.random.default_rng(0), class_names=("a", "b"))
    assert set(np.unique(sel.targets)) <= {-1.0, 1.0} and sel.targets.shape == (50, 2)


def test_method_a_matches_brute_force():
    rng = np.random.default_rng(3)
    m = np.zeros((3, 30, 34), dtype=bool)
    for k in range(3):
        for _ in range(4):
            r, c, h, w = rng.integers(0, 28), rng.integers(0, 32), rng.integers(1, 9), rng.integers(1, 9)
            m[k, r:r + h, c:c + w] = True
    valid = rng.random((30, 34)) > 0.01
    a = candidates_method_a(m, valid, np.zeros((30, 34), np.int8), patch_px=7, min_pixels=10, max_nodata_share=0.03,
                            unlabelled_max_share=0.8)
    expect = {}
    for r in range(3, 27):
        for c in range(3, 31):
            win = m[:, r - 3:r + 4, c - 3:c + 4].sum(axis=(1, 2))
            if (~valid[r - 3:r + 4, c - 3:c + 4]).sum() > 1:
                continue
            if (~m[:, r - 3:r + 4, c - 3:c + 4].any(axis=0)).sum() > 39:
                continue
            if ((win > 0) & (win < 10)).any():
                continue
            expect[(r, c)] = tuple(win >= 10)
    got = {(int(r), int(c)): tuple(p) for r, c, p in zip(a.rows, a.cols, a.labels)}
    assert got == expect


def test_method_b_centre_rules_exact():
    m, valid, region = _scene()
    b = candidates_method_b(m, valid, region, patch_px=5)
    assert b.discarded == {"split_gap": 0, "nodata": 25, "unlabelled": 256 - 25 - 12, "overspecified": 1}
    got = {(int(r), int(c)): int(k) for r, c, k in zip(b.rows, b.cols, b.labels)}
    assert len(got) == 11 and (7, 7) not in got
    assert [got[p] for p in [(5, 5), (7, 6), (7, 8), (8, 8)]] == [0, 0, 1, 1]
    bg = candidates_method_b(m, valid, region, patch_px=5, background=True)
    assert bg.discarded["unlabelled"] == 0 and np.count_nonzero(bg.labels == 2) == 256 - 25 - 12


def test_method_b_balanced_and_count_limit():
    m, valid, region = _scene()
    b = candidates_method_b(m, valid, region, patch_px=5)
    sel = select_method_b([b], 6, rng=np.random.default_rng(1), class_names=("a", "b"))
    assert (sel.targets == 1).sum(axis=1).tolist() == [1] * 6
    assert (sel.targets[:, 0] == 1).sum() == 3 and (sel.targets[:, 1] == 1).sum() == 3
    with pytest.raises(InputError, match="at most 6 patches are possible"):
        select_method_b([b], 7, rng=np.random.default_rng(1), class_names=("a", "b"))


def test_halves_split_footprints_exact():
    spec = SplitSpec.parse("halves", calibration_share=0.2)
    region = split_regions((20, 20), spec, rng=np.random.default_rng(0))
    assert (region[:8] == TRAIN).all() and (region[8:10] == CALIBRATION).all() and (region[10:] == TEST).all()
    fs = footprint_split(region, 5)
    # train centres rows 2..5, no room for a 5-px patch in the 2-row calibration strip, test centres rows 12..17
    assert (fs[0:4] == TRAIN).all() and (fs[4:10] == -1).all() and (fs[10:] == TEST).all()
    m, valid, _ = _scene()
    a = candidates_method_a(m[:1], valid, region, patch_px=5, min_pixels=4)
    assert a.discarded["split_gap"] == 6 * 16
    lr = split_regions((10, 40), SplitSpec.parse("halves:lr", calibration_share=0), rng=np.random.default_rng(0))
    assert (lr[:, :20] == TRAIN).all() and (lr[:, 20:] == TEST).all()


@pytest.mark.parametrize("text", ["blocks:16", "blocks:7", "halves", "halves:lr"])
def test_footprints_of_different_splits_never_share_a_pixel(text):
    p = 9
    region = split_regions((120, 90), SplitSpec.parse(text), rng=np.random.default_rng(5))
    fs = footprint_split(region, p)
    cover = {s: window_sums(np.pad(fs == s, p - 1), p) > 0 for s in (TRAIN, TEST, CALIBRATION)}  # pixels under
    for s in (TRAIN, TEST, CALIBRATION):                                                         # a footprint of s
        assert cover[s].shape == region.shape and cover[TRAIN].any()
        assert (region[cover[s]] == s).all()
        for o in (TRAIN, TEST, CALIBRATION):
            assert o == s or not (cover[s] & cover[o]).any()


def test_blocks_seeded_and_shares():
    spec = SplitSpec.parse("blocks:10", test_share=0.3, calibration_share=0.15)
    a = split_regions((400, 400), spec, rng=np.random.default_rng(0))
    b = split_regions((400, 400), spec, rng=np.random.default_rng(0))
    c = split_regions((400, 400), spec, rng=np.random.default_rng(1))
    assert (a == b).all() and not (a == c).all()
    share = np.bincount(a[::10, ::10].ravel(), minlength=3) / 1600
    assert abs(share[TEST] - 0.3) < 0.05 and abs(share[CALIBRATION] - 0.7 * 0.15) < 0.04


def test_images_split():
    s2 = assign_image_splits(2, SplitSpec.parse("images"), rng=np.random.default_rng(0))
    assert sorted(s2.tolist()) == [-1, TEST]  # the train image keeps a calibration strip
    s5 = assign_image_splits(5, SplitSpec.parse("images"), rng=np.random.default_rng(0))
    assert (s5 == TEST).sum() == 2 and (s5 == CALIBRATION).sum() == 1 and (s5 == TRAIN).sum() == 2
    region = split_regions((100, 50), SplitSpec.parse("images"), rng=np.random.default_rng(0), image_split=-1)
    assert (region[:85] == TRAIN).all() and (region[85:] == CALIBRATION).all()
    with pytest.raises(InputError, match="two or more"):
        assign_image_splits(1, SplitSpec.parse("images"), rng=np.random.default_rng(0))


def test_balance_method_a_reaches_share_and_keeps_featureless_share():
    m = np.zeros((2, 200, 200), dtype=bool)
    m[0, :, :100] = True            # common class: half the scene
    m[1, 150:170, 150:170] = True   # rare class: a 20x20 square
    a = candidates_method_a(m, np.ones((200, 200), bool), np.zeros((200, 200), np.int8), patch_px=9, min_pixels=20)
    plain = select_method_a([a], 400, rng=np.random.default_rng(0), class_names=("c", "r"))
    bal = select_method_a([a], 400, rng=np.random.default_rng(0), class_names=("c", "r"), balance=0.25)
    assert (plain.targets[:, 1] > 0).mean() < 0.05
    assert (bal.targets[:, 1] > 0).mean() >= 0.25
    featureless_pool = (~a.labels.any(axis=1)).mean()
    assert abs((bal.targets < 0).all(axis=1).mean() - featureless_pool) < 0.01


def test_allocate_and_count_errors():
    assert allocate(10, np.array([5, 3, 2])).tolist() == [5, 3, 2]
    assert allocate(7, np.array([100, 0, 1])).sum() == 7
    m, valid, region = _scene()
    a = candidates_method_a(m[:1], valid, region, patch_px=5, min_pixels=4)
    with pytest.raises(InputError, match="at most 207 patches are possible"):
        select_method_a([a], 1000, rng=np.random.default_rng(0), class_names=("a",))


@pytest.mark.parametrize("p", [4, 3, 28, 0])
def test_bad_patch_px(p):
    with pytest.raises(InputError, match="odd number of pixels >= 5"):
        check_patch_px(p)


def test_image_smaller_than_patch():
    with pytest.raises(InputError, match="smaller than one 29x29 patch"):
        candidates_method_a(np.zeros((1, 20, 40), bool), np.ones((20, 40), bool), np.zeros((20, 40), np.int8))


@pytest.mark.parametrize("shape,p", [((30, 41), 5), ((29, 29), 29), ((50, 17), 1), ((64, 64), 13)])
def test_window_sums_kernel_equals_summed_area_table(shape, p):
    m = np.random.default_rng(p).random(shape) > 0.6
    got = window_sums(m, p)
    assert got.dtype == np.int32 and (got == window_sums_numpy(m, p)).all()
    assert got[0, 0] == m[:p, :p].sum() and got[-1, -1] == m[-p:, -p:].sum()
