"""The robot's pattern memory: a balanced short-term ring buffer plus a long-term reservoir (pure numpy).

Patterns (a patch and its +1/-1 targets, as in a training set) are kept per *group*, so that no class
can crowd out another: the group of a pattern is its centre class (Method B: the one +1), or for
Method A (presence) the first class present, with one more group, ``"(none)"``, for patterns where no
class is present.

Per group ``k`` (Hadsell et al.'s short- and long-term memory):

* **short-term**: a ring buffer of the ``short_per_class`` most recent patterns. A new pattern takes
  the slot of the oldest one when the ring is full.
* **long-term**: a reservoir of ``long_per_class`` patterns drawn uniformly from everything that has
  left the ring (reservoir sampling, Vitter's algorithm R): the ``n``-th pattern evicted from the ring
  is kept with probability ``long_per_class / n`` in a uniformly chosen slot. After any number of
  periods every evicted pattern is equally likely to be in the reservoir, so old periods stay
  represented while their share shrinks as ``1/n``.

Training draws :meth:`PatternMemory.balanced_sample`: the same number of patterns from each group
that holds any (with replacement where a group holds fewer). All randomness comes from a
``numpy.random.Generator`` passed in.

The memory belongs to one model lineage: it records the model's *fingerprint*
(:func:`model_fingerprint`: classes, method, bands, patch size, normalisation, which fine-tuning keeps)
and is refused by a model with another fingerprint. The file format is in :mod:`geonav.io.memoryfile`.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from geonav.errors import InputError

__all__ = ["PatternMemory", "model_fingerprint", "pattern_groups", "NONE_GROUP"]

#: name of the Method A group of patterns in which no class is present
NONE_GROUP = "(none)"


def model_fingerprint(*, class_names: Sequence[str], method: str, bands: Sequence[int], patch_px: int,
                      mean: Sequence[float], std: Sequence[float]) -> str:
    """A short hex digest of what a fine-tuned model shares with its parent (not its weights).

    Two models with the same fingerprint read pixels the same way and name the same classes, so a
    memory of one can train the other.
    """
    doc = {"classes": list(map(str, class_names)), "method": str(method).upper(),
           "bands": [int(b) for b in bands], "patch_px": int(patch_px),
           "mean": [round(float(v), 6) for v in np.ravel(mean)], "std": [round(float(v), 6) for v in np.ravel(std)]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def pattern_groups(targets: np.ndarray, method: str) -> np.ndarray:
    """Group index per pattern (see the module docstring): shape (N,), int64 in ``0..K`` (``K`` = none).

    Raises
    ------
    InputError
        Targets not of shape (N, K), or a Method B row without exactly one +1.
    """
    t = np.asarray(targets)
    if t.ndim != 2:
        raise InputError(f"targets must be (N, K), got shape {t.shape}")
    pos = t > 0
    K = t.shape[1]
    if str(method).upper() == "B":
        if t.shape[0] and not np.all(pos.sum(axis=1) == 1):
            raise InputError("Method B targets must hold exactly one +1 per pattern")
        return np.argmax(pos, axis=1).astype(np.int64)
    return np.where(pos.any(axis=1), np.argmax(pos, axis=1), K).astype(np.int64)


@dataclass
class PatternMemory:
    """Per-group short-term ring buffers and long-term reservoirs of patterns.

    Attributes
    ----------
    class_names : tuple of str
        The model's classes, in target order (K).
    method : {"A", "B"}
    fingerprint : str
        :func:`model_fingerprint` of the model lineage this memory belongs to.
    short_per_class, long_per_class : int
        Capacities per group.
    patches : uint8 (G, S + L, C, P, P) ; targets : float32 (G, S + L, K)
        Slots ``0..S-1`` are the ring, ``S..S+L-1`` the reservoir; ``G`` groups.
    filled : bool (G, S + L) ; cycle : int32 (G, S + L)
        Whether a slot holds a pattern, and the cycle in which that pattern was perceived.
    head : int64 (G,)
        Next ring slot to write per group. ``evicted`` int64 (G,): patterns that left the ring so far.
    """

    class_names: tuple[str, ...]
    method: str
    fingerprint: str
    short_per_class: int
    long_per_class: int
    patches: np.ndarray
    targets: np.ndarray
    filled: np.ndarray
    cycle: np.ndarray
    head: np.ndarray
    evicted: np.ndarray
    meta: dict = field(default_factory=dict)

    @classmethod
    def empty(cls, *, class_names: Sequence[str], method: str, fingerprint: str, channels: int, patch_px: int,
              short_per_class: int = 500, long_per_class: int = 500) -> "PatternMemory":
        """A new, empty memory.

        Raises
        ------
        InputError
            Non-positive capacities, no classes.
        """
        if int(short_per_class) < 1 or int(long_per_class) < 0:
            raise InputError(f"memory sizes must be short_per_class >= 1 and long_per_class >= 0, got "
                             f"{short_per_class} and {long_per_class}")
        if not class_names:
            raise InputError("a memory needs at least one class")
        method = str(method).upper()
        K = len(class_names)
        G = K + (1 if method == "A" else 0)
        n = int(short_per_class) + int(long_per_class)
        return cls(tuple(map(str, class_names)), method, str(fingerprint), int(short_per_class), int(long_per_class),
                   np.zeros((G, n, channels, patch_px, patch_px), np.uint8), np.zeros((G, n, K), np.float32),
                   np.zeros((G, n), bool), np.zeros((G, n), np.int32), np.zeros(G, np.int64), np.zeros(G, np.int64))

    # --- views -------------------------------------------------------------------------------------
    @property
    def group_names(self) -> tuple[str, ...]:
        return self.class_names + ((NONE_GROUP,) if self.method == "A" else ())

    @property
    def patch_px(self) -> int:
        return int(self.patches.shape[-1])

    @property
    def channels(self) -> int:
        return int(self.patches.shape[2])

    def counts(self) -> dict[str, dict[str, int]]:
        """Patterns held per group: ``{group: {"short": n, "long": n, "evicted": n}}``."""
        S = self.short_per_class
        return {g: {"short": int(self.filled[i, :S].sum()), "long": int(self.filled[i, S:].sum()),
                    "evicted": int(self.evicted[i])} for i, g in enumerate(self.group_names)}

    def __len__(self) -> int:
        return int(self.filled.sum())

    def contents(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every held pattern: ``(patches (N, C, P, P), targets (N, K), group (N,))``, group-major order."""
        g, s = np.nonzero(self.filled)
        return self.patches[g, s], self.targets[g, s], g.astype(np.int64)

    # --- updates -----------------------------------------------------------------------------------
    def add(self, patches: np.ndarray, targets: np.ndarray, *, cycle: int, rng: np.random.Generator) -> None:
        """Add patterns (in order) to their groups' rings; what the rings push out goes to the reservoirs.

        Raises
        ------
        InputError
            Shapes that do not match the memory (channels, patch size, classes).
        """
        patches = np.asarray(patches)
        targets = np.asarray(targets, dtype=np.float32)
        n = patches.shape[0] if patches.ndim == 4 else -1
        if patches.ndim != 4 or patches.shape[1:] != self.patches.shape[2:] or targets.shape != (n, len(self.class_names)):
            raise InputError(f"patterns of shape {patches.shape} / targets {targets.shape} do not fit a memory of "
                             f"{self.channels}-band {self.patch_px}-px patches and {len(self.class_names)} classes")
        groups = pattern_groups(targets, self.method)
        S, L = self.short_per_class, self.long_per_class
        for i in range(n):  # per pattern: at most a few thousand per cycle, and each step is O(1)
            k = int(groups[i])
            slot = int(self.head[k])
            if self.filled[k, slot]:
                self._to_reservoir(k, slot, rng, S, L)
            self.patches[k, slot] = patches[i]
            self.targets[k, slot] = targets[i]
            self.cycle[k, slot] = cycle
            self.filled[k, slot] = True
            self.head[k] = (slot + 1) % S

    def _to_reservoir(self, k: int, slot: int, rng: np.random.Generator, S: int, L: int) -> None:
        self.evicted[k] += 1
        if L == 0:
            return
        n = int(self.evicted[k])
        if n <= L:
            j = S + n - 1
        else:
            r = int(rng.integers(0, n))
            if r >= L:
                return
            j = S + r
        self.patches[k, j] = self.patches[k, slot]
        self.targets[k, j] = self.targets[k, slot]
        self.cycle[k, j] = self.cycle[k, slot]
        self.filled[k, j] = True

    def balanced_sample(self, per_group: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``per_group`` patterns from each non-empty group (with replacement where it holds fewer).

        Returns ``(patches (N, C, P, P) uint8, targets (N, K) float32)``, shuffled.
        """
        idx_g, idx_s = [], []
        for k in range(self.filled.shape[0]):
            slots = np.flatnonzero(self.filled[k])
            if slots.size == 0:
                continue
            pick = rng.choice(slots, size=per_group, replace=slots.size < per_group)
            idx_g.append(np.full(per_group, k))
            idx_s.append(pick)
        if not idx_g:
            K = len(self.class_names)
            return np.zeros((0, *self.patches.shape[2:]), np.uint8), np.zeros((0, K), np.float32)
        g, s = np.concatenate(idx_g), np.concatenate(idx_s)
        order = rng.permutation(g.size)
        return self.patches[g[order], s[order]], self.targets[g[order], s[order]]

    def with_classes(self, class_names: Sequence[str], fingerprint: str) -> "PatternMemory":
        """The memory for a model with more classes (old ones first, in order): targets of the new
        classes are -1 (absent) for every pattern held.

        Raises
        ------
        InputError
            ``class_names`` does not start with this memory's classes.
        """
        class_names = tuple(map(str, class_names))
        K = len(self.class_names)
        if class_names[:K] != self.class_names:
            raise InputError(f"new classes {list(class_names)} must start with the memory's classes "
                             f"{list(self.class_names)}")
        new = PatternMemory.empty(class_names=class_names, method=self.method, fingerprint=fingerprint,
                                  channels=self.channels, patch_px=self.patch_px,
                                  short_per_class=self.short_per_class, long_per_class=self.long_per_class)
        Gold = self.filled.shape[0]
        old_groups = list(range(K)) + ([Gold - 1] if self.method == "A" else [])
        new_index = list(range(K)) + ([len(class_names)] if self.method == "A" else [])
        for go, gn in zip(old_groups, new_index):
            new.patches[gn] = self.patches[go]
            new.targets[gn, :, :K] = self.targets[go]
            new.targets[gn, :, K:] = -1.0
            new.filled[gn] = self.filled[go]
            new.cycle[gn] = self.cycle[go]
            new.head[gn] = self.head[go]
            new.evicted[gn] = self.evicted[go]
        new.meta = dict(self.meta)
        return new
