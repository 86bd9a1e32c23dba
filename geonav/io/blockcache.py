"""The block cache's files: finished processing blocks survive a crash and are reused.

An entry holds one block's calibrated probabilities ``(K, h, w)`` float32 under a key (hex SHA-256)
that :func:`geonav.pipeline.cache.block_key` computes (model, input pixels, window, mode, tile size).
This module only stores and retrieves entries. Entries are written to a temporary name and renamed (atomic), and carry a SHA-256 of their
payload: a truncated or corrupted entry is detected, deleted and recomputed, never used. The cache
keeps under a size limit by evicting the least recently used entries (modification time is touched
on every hit).

File layout: ``DIR/ab/abcdef....blk`` = ``MAGIC`` + 32-byte SHA-256 of the payload + payload, where
the payload is the ``.npy`` serialisation of the array (no pickle).
"""
from __future__ import annotations

import hashlib
import io
import logging
import os
import uuid
from dataclasses import dataclass

import numpy as np

from geonav.errors import CacheError

log = logging.getLogger(__name__)

__all__ = ["BlockCache", "CacheStats", "DEFAULT_CACHE_LIMIT_BYTES"]

MAGIC = b"LRNBLK1\n"
DEFAULT_CACHE_LIMIT_BYTES = 4 * 1024 ** 3
_SUFFIX = ".blk"


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    corrupt: int = 0
    evicted: int = 0


class BlockCache:
    """A directory of checksummed block entries with an LRU size limit.

    Parameters
    ----------
    directory : path-like
        Created if missing.
    limit_bytes : int
        Total size above which least recently used entries are evicted.

    Raises
    ------
    CacheError
        If the directory cannot be created or written.
    """

    def __init__(self, directory: str | os.PathLike, *, limit_bytes: int = DEFAULT_CACHE_LIMIT_BYTES) -> None:
        self.directory = os.fspath(directory)
        self.limit_bytes = int(limit_bytes)
        self.stats = CacheStats()
        try:
            os.makedirs(self.directory, exist_ok=True)
        except OSError as exc:
            raise CacheError(f"`cache_dir` {self.directory}: cannot create the folder ({exc.strerror}); "
                             f"pick a writable folder") from None
        if not os.access(self.directory, os.W_OK):
            raise CacheError(f"`cache_dir` {self.directory}: folder is not writable; pick a writable folder",
                             param="cache_dir")
        self._remove_stale_temporaries()
        self._size = sum(os.path.getsize(p) for p in self._entries())

    def _remove_stale_temporaries(self, *, older_than_s: float = 3600.0) -> None:
        """Delete ``*.tmp`` left by a killed run: those whose process (named in them) is gone, and any
        older than an hour (a live run renames within seconds)."""
        import re
        import time

        from geonav.io.outputs import pid_alive
        now = time.time()
        pid_of = re.compile(r"\.(\d+)-[0-9a-f]{6}\.tmp$")
        for sub in os.scandir(self.directory):
            if not sub.is_dir():
                continue
            for e in os.scandir(sub.path):
                try:
                    if not e.name.endswith(".tmp"):
                        continue
                    m = pid_of.search(e.name)
                    if (m and not pid_alive(int(m.group(1)))) or now - e.stat().st_mtime > older_than_s:
                        os.remove(e.path)
                except OSError:
                    pass

    def _path(self, key: str) -> str:
        return os.path.join(self.directory, key[:2], key + _SUFFIX)

    def _entries(self) -> list[str]:
        out = []
        for sub in os.scandir(self.directory):
            if sub.is_dir():
                out.extend(e.path for e in os.scandir(sub.path) if e.name.endswith(_SUFFIX))
        return out

    def get(self, key: str, *, shape: tuple[int, ...]) -> np.ndarray | None:
        """The cached array for ``key``, or None if absent or corrupt (a corrupt entry is deleted)."""
        path = self._path(key)
        try:
            with open(path, "rb") as f:
                blob = f.read()
        except FileNotFoundError:
            self.stats.misses += 1
            return None
        arr = _decode(blob)
        if arr is None or arr.shape != tuple(shape) or arr.dtype != np.float32:
            log.warning("cache entry %s is corrupt; recomputing the block", path)
            self.stats.corrupt += 1
            self.stats.misses += 1
            self._remove(path)
            return None
        try:
            os.utime(path)
        except OSError:
            pass
        self.stats.hits += 1
        return arr

    def put(self, key: str, array: np.ndarray) -> None:
        """Store ``array`` under ``key`` atomically, then evict down to the size limit."""
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
        payload = buf.getvalue()
        blob = MAGIC + hashlib.sha256(payload).digest() + payload
        path = self._path(key)
        tmp = f"{path}.{os.getpid()}-{uuid.uuid4().hex[:6]}.tmp"  # the pid tells a killed run's leftovers apart
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            old = os.path.getsize(path) if os.path.exists(path) else 0
            with open(tmp, "wb") as f:
                f.write(blob)
            os.replace(tmp, path)
        except OSError as exc:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise CacheError(f"`cache_dir` {self.directory}: cannot write an entry ({exc.strerror}); "
                             f"free space or pick another folder") from None
        self._size += len(blob) - old
        if self._size > self.limit_bytes:
            self._evict(keep=path)

    def _remove(self, path: str) -> None:
        try:
            size = os.path.getsize(path)
            os.remove(path)
            self._size -= size
        except OSError:
            pass

    def _evict(self, *, keep: str) -> None:
        entries = []
        for p in self._entries():
            try:
                st = os.stat(p)
            except OSError:
                continue
            entries.append((st.st_mtime_ns, p, st.st_size))
        entries.sort()
        self._size = sum(e[2] for e in entries)
        for _, p, _ in entries:
            if self._size <= self.limit_bytes:
                break
            if p == keep:
                continue
            self._remove(p)
            self.stats.evicted += 1

    @property
    def size_bytes(self) -> int:
        return self._size


def _decode(blob: bytes) -> np.ndarray | None:
    head = len(MAGIC) + 32
    if len(blob) < head or not blob.startswith(MAGIC):
        return None
    payload = blob[head:]
    if hashlib.sha256(payload).digest() != blob[len(MAGIC):head]:
        return None
    try:
        return np.load(io.BytesIO(payload), allow_pickle=False)
    except (ValueError, OSError, EOFError):
        return None
