"""Drawing the training patches from the eligible candidates, with balancing.

The eligible candidates come from :func:`geonav.core.sampling.candidates_method_a` /
:func:`~geonav.core.sampling.candidates_method_b`. ``count`` patches are shared among the train,
test and calibration splits in proportion to what each split can give, so the sampling density is
the same everywhere. All randomness goes through the :class:`numpy.random.Generator` passed in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geonav.core.sampling import Candidates
from geonav.errors import InputError

__all__ = ["Selection", "allocate", "select_method_a", "select_method_b"]

@dataclass
class Selection:
    """The sampled patches, before cutting pixels.

    Attributes
    ----------
    image_id, rows, cols : ndarray of int32, shape (N,)
        Source image and centre pixel of each patch, sorted by (split, image, row, col).
    split : ndarray of int8, shape (N,)
    targets : ndarray of float32, shape (N, K)
        +1 / -1 per class.
    possible : dict of str to int
        Most patches each split could have given (``"total"`` too).
    notes : list of str
        Warnings for the user (balance not reached, classes missing from a split, ...).
    """

    image_id: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    split: np.ndarray
    targets: np.ndarray
    possible: dict[str, int]
    notes: list[str] = field(default_factory=list)


_SPLITS = ("train", "test", "calibration")


def _pool(cands: list[Candidates]) -> tuple[np.ndarray, ...]:
    image_id = np.concatenate([np.full(c.n_eligible, c.image_id, dtype=np.int32) for c in cands])
    rows = np.concatenate([c.rows for c in cands])
    cols = np.concatenate([c.cols for c in cands])
    split = np.concatenate([c.split for c in cands])
    labels = np.concatenate([c.labels for c in cands])
    return image_id, rows, cols, split, labels


def allocate(count: int, caps: np.ndarray) -> np.ndarray:
    """Share ``count`` among bins in proportion to ``caps`` (largest remainder; never above a cap).

    Parameters
    ----------
    count : int
    caps : ndarray of int, shape (S,)

    Returns
    -------
    ndarray of int64, shape (S,), summing to ``min(count, caps.sum())``.
    """
    caps = np.asarray(caps, dtype=np.int64)
    total = int(caps.sum())
    count = min(int(count), total)
    if total == 0:
        return np.zeros_like(caps)
    exact = caps * (count / total)
    out = np.minimum(np.floor(exact).astype(np.int64), caps)
    short = count - int(out.sum())
    order = np.argsort(-(exact - out), kind="stable")
    for i in order:  # at most S iterations
        if short == 0:
            break
        if out[i] < caps[i]:
            out[i] += 1
            short -= 1
    return out


def _too_many(count: int, possible: dict[str, int], why: str = "") -> InputError:
    parts = ", ".join(f"{s} {possible[s]}" for s in _SPLITS)
    return InputError(f"`count` {count} is more than the data can give: at most {possible['total']} patches are possible "
                      f"({parts}){why}; lower `count`, relax the rules (`min_pixels`, `max_nodata`, `unlabelled`) or add images")


def _choose(rng: np.random.Generator, pool: np.ndarray, n: int) -> np.ndarray:
    if n >= pool.size:
        return pool
    return np.sort(rng.choice(pool, size=n, replace=False))


def _balanced_a(rng: np.random.Generator, pool: np.ndarray, present: np.ndarray, n: int, share: float,
                class_names: tuple[str, ...], split_name: str, notes: list[str]) -> np.ndarray:
    """Draw ``n`` of ``pool`` so each class is present on >= ``share`` of them where the pool allows;
    featureless patches keep their share of the pool."""
    p = present[pool]
    featureless = ~p.any(axis=1)
    n_free = int(round(n * featureless.mean())) if pool.size else 0
    chosen = np.zeros(pool.size, dtype=bool)
    need = int(np.ceil(share * n))
    n_feat = n - n_free
    for k in np.argsort(p.sum(axis=0), kind="stable"):  # rarest class first
        have = int(np.count_nonzero(chosen & p[:, k]))
        room = n_feat - int(np.count_nonzero(chosen & ~featureless))
        want = min(need - have, room)
        if want <= 0:
            continue
        free = np.flatnonzero(p[:, k] & ~chosen)
        take = free if want >= free.size else rng.choice(free, size=want, replace=False)
        chosen[take] = True
        if have + take.size < need:
            notes.append(f"{split_name}: '{class_names[k]}' present on {have + take.size} of {n} patches, "
                         f"below the `balance` share {share:g} (not enough patches show it)")
    rest_feat = np.flatnonzero(~featureless & ~chosen)
    k_feat = n_feat - int(np.count_nonzero(chosen))
    if k_feat > 0:
        chosen[rest_feat if k_feat >= rest_feat.size else rng.choice(rest_feat, size=k_feat, replace=False)] = True
    for rest in (featureless & ~chosen, ~chosen):  # featureless first, then whatever is left if those ran short
        k_rest = n - int(np.count_nonzero(chosen))
        rest = np.flatnonzero(rest)
        if k_rest > 0 and rest.size:
            chosen[rest if k_rest >= rest.size else rng.choice(rest, size=k_rest, replace=False)] = True
    return pool[np.flatnonzero(chosen)]


def select_method_a(cands: list[Candidates], count: int, *, rng: np.random.Generator,
                    class_names: tuple[str, ...], balance: float | None = None) -> Selection:
    """Draw ``count`` Method A patches, shared among splits in proportion to their eligible patches.

    Parameters
    ----------
    cands : list of Candidates
        From :func:`candidates_method_a`, one per image.
    count : int
        Total patches wanted (all splits).
    rng : numpy.random.Generator
    class_names : tuple of str, length K
    balance : float or None
        If given, each class is present on at least this share of each split's patches where the
        eligible patches allow it; featureless patches keep their share of the eligible pool.

    Raises
    ------
    InputError
        ``count`` larger than the eligible patches (the message says how many were possible), or no
        eligible training patch.
    """
    if balance is not None and not 0.0 < balance < 1.0:
        raise InputError(f"`balance` {balance} must lie strictly between 0 and 1, e.g. 0.2")
    image_id, rows, cols, split, present = _pool(cands)
    caps = np.bincount(split, minlength=3).astype(np.int64)
    possible = {s: int(c) for s, c in zip(_SPLITS, caps)} | {"total": int(caps.sum())}
    if count > possible["total"]:
        raise _too_many(count, possible)
    if caps[0] == 0:
        raise InputError("no eligible training patch: every candidate in the train region was discarded; "
                         "see the discard reasons with -v, relax the rules or choose another `split`")
    notes: list[str] = []
    picked = []
    for s, n in enumerate(allocate(count, caps)):
        pool = np.flatnonzero(split == s)
        if balance is None:
            picked.append(_choose(rng, pool, int(n)))
        else:
            picked.append(_balanced_a(rng, pool, present, int(n), balance, class_names, _SPLITS[s], notes))
    idx = np.concatenate(picked)
    targets = np.where(present[idx], 1.0, -1.0).astype(np.float32)
    return Selection(image_id[idx], rows[idx], cols[idx], split[idx], targets, possible, notes)


def select_method_b(cands: list[Candidates], count: int, *, rng: np.random.Generator,
                    class_names: tuple[str, ...]) -> Selection:
    """Draw a balanced Method B set: the same number of patches per class in each split.

    Each split gets ``count`` patches in proportion to what it can give (its rarest class's eligible
    centres times its number of classes), as the same number per class. The train split must hold
    every class; a test or calibration split that lacks a class entirely gets the others only (a note
    says so). Rounding to equal class counts may give a few patches less than ``count``.

    Parameters
    ----------
    cands : list of Candidates
        From :func:`candidates_method_b`.
    count : int
        Total patches wanted (all splits, all classes).
    rng : numpy.random.Generator
    class_names : tuple of str, length K
        Including the background class, if any, last.

    Raises
    ------
    InputError
        ``count`` larger than possible (the message says how many and which class limits it), or a
        class with no eligible centre in the train split.
    """
    k = len(class_names)
    image_id, rows, cols, split, cls = _pool(cands)
    per = np.zeros((3, k), dtype=np.int64)
    np.add.at(per, (split.astype(np.int64), cls.astype(np.int64)), 1)
    # a split can give `cap` patches of each class it holds (its rarest one), `k_in` classes in all
    k_in = (per > 0).sum(axis=1)
    cap = np.array([row[row > 0].min() if (row > 0).any() else 0 for row in per], dtype=np.int64)
    possible = {s: int(n * c) for s, n, c in zip(_SPLITS, k_in, cap)}
    possible["total"] = int(sum(possible.values()))
    notes: list[str] = []
    if (per[0] == 0).any():
        missing = [class_names[j] for j in range(k) if per[0, j] == 0]
        raise InputError(f"class(es) {', '.join(missing)} have no eligible centre pixel in the train split, so a balanced "
                         "Method B set is impossible; drop them from `classes`, add images or choose another `split`")
    if count > possible["total"]:
        j = int(np.argmin(per.sum(axis=0)))
        raise _too_many(count, possible, f"; the rarest class '{class_names[j]}' has {int(per[:, j].sum())} eligible centres")
    picked = []
    for s, n_s in enumerate(allocate(count, k_in * cap)):
        if k_in[s] == 0:
            continue
        quota = int(n_s) // int(k_in[s])
        in_split = [_choose(rng, np.flatnonzero((split == s) & (cls == j)), quota) if per[s, j] else
                    np.empty(0, np.int64) for j in range(k)]
        if k_in[s] < k:
            short = [class_names[j] for j in range(k) if per[s, j] == 0]
            notes.append(f"{_SPLITS[s]}: no patch of {', '.join(short)}, which have no eligible centre there "
                         f"(the other classes have {quota} each)")
        picked.append(np.sort(np.concatenate(in_split)))
    idx = np.concatenate(picked)
    if idx.size < count:
        notes.append(f"`count` {count}: {idx.size} patches drawn, to keep the classes of each split equal in number")
    targets = np.full((idx.size, k), -1.0, dtype=np.float32)
    targets[np.arange(idx.size), cls[idx]] = 1.0
    return Selection(image_id[idx], rows[idx], cols[idx], split[idx], targets, possible, notes)
