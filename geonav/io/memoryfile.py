"""The pattern-memory file of ``update`` / ``simulate``: one ``.npz`` without pickle.

Members: ``patches`` uint8 (G, S+L, C, P, P), ``targets`` float32 (G, S+L, K), ``filled`` bool
(G, S+L), ``cycle`` int32 (G, S+L), ``head`` int64 (G,), ``evicted`` int64 (G,) (see
:class:`geonav.core.memory.PatternMemory`) and ``meta``, a JSON text: ``format`` =
``"lrnav-geo-memory"``, ``version`` = 1, ``class_names``, ``method``, ``fingerprint`` (of the model
lineage, :func:`geonav.core.memory.model_fingerprint`), ``short_per_class``, ``long_per_class`` and
free ``meta``. Loaded with ``allow_pickle=False``; written atomically.
"""
from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from geonav.core.memory import PatternMemory
from geonav.errors import MemoryFileError

__all__ = ["save_memory", "load_memory", "FORMAT", "VERSION"]

FORMAT = "lrnav-geo-memory"
VERSION = 1
_ARRAYS = {"patches": ("uint8", 5), "targets": ("float32", 3), "filled": ("bool", 2), "cycle": ("int32", 2),
           "head": ("int64", 1), "evicted": ("int64", 1)}


def save_memory(path: str | os.PathLike, memory: PatternMemory) -> None:
    """Write ``memory`` to ``path`` atomically."""
    from geonav.io.atomic import atomic_path
    meta = {"format": FORMAT, "version": VERSION, "class_names": list(memory.class_names), "method": memory.method,
            "fingerprint": memory.fingerprint, "short_per_class": memory.short_per_class,
            "long_per_class": memory.long_per_class, "meta": memory.meta}
    arrays = {k: np.ascontiguousarray(getattr(memory, k)) for k in _ARRAYS}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, meta=np.array(json.dumps(meta, allow_nan=False)))


def load_memory(path: str | os.PathLike, *, fingerprint: str | None = None, model: str = "the model") -> PatternMemory:
    """Read a memory file; with ``fingerprint``, refuse one that belongs to another model.

    Raises
    ------
    MemoryFileError
        Missing, not a memory file, damaged, or of another model (the message says which).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise MemoryFileError(f"{path}: no such memory file; leave it out to start an empty memory")
    with open(path, "rb") as fh:
        if fh.read(4) != b"PK\x03\x04":
            raise MemoryFileError(f"{path} is not a memory file (not an .npz archive); pass one written by "
                                  "'lrnav-geo update' or 'simulate'")
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in list(_ARRAYS) + ["meta"] if k not in f.files]
            if missing:
                raise MemoryFileError(f"{path} is not a memory file: member(s) {missing} missing")
            arrays = {k: f[k] for k in _ARRAYS}
            meta = json.loads(str(f["meta"]))
    except MemoryFileError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise MemoryFileError(f"{path} is not a readable memory file ({type(exc).__name__}: {exc}); it may be "
                              "truncated: start a new one") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise MemoryFileError(f"{path} is not a memory file (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("version") != VERSION:
        raise MemoryFileError(f"{path} is memory format version {meta.get('version')!r}; this lrnav-geo reads "
                              f"version {VERSION}")
    for k, (dtype, ndim) in _ARRAYS.items():
        if arrays[k].dtype != np.dtype(dtype) or arrays[k].ndim != ndim:
            raise MemoryFileError(f"{path}: member {k!r} is {arrays[k].dtype}/{arrays[k].ndim}-D, expected {dtype}/{ndim}-D")
    G, n = arrays["filled"].shape
    K = len(meta["class_names"])
    S, L = int(meta["short_per_class"]), int(meta["long_per_class"])
    shapes_ok = (arrays["patches"].shape[:2] == (G, n) and arrays["targets"].shape == (G, n, K)
                 and arrays["cycle"].shape == (G, n) and arrays["head"].shape == (G,)
                 and arrays["evicted"].shape == (G,) and n == S + L
                 and G == K + (1 if meta["method"] == "A" else 0))
    if not shapes_ok:
        raise MemoryFileError(f"{path}: its arrays do not agree with each other or with its metadata; start a new memory")
    if fingerprint is not None and meta["fingerprint"] != fingerprint:
        raise MemoryFileError(f"{path} belongs to another model (classes {meta['class_names']}, method "
                              f"{meta['method']}, fingerprint {meta['fingerprint']}; {model} has fingerprint "
                              f"{fingerprint}); use the memory file kept with {model}, or leave it out to start a new one")
    return PatternMemory(tuple(meta["class_names"]), str(meta["method"]), str(meta["fingerprint"]), S, L,
                         **arrays, meta=dict(meta.get("meta") or {}))
