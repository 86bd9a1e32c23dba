"""One writer per output folder: the batch run lock (``OUTDIR/.batch/lock``).

A run holds an exclusive ``flock`` on the lock file for its whole life and writes its process id, host
name, start time and command into it. A second run on the same folder finds the lock held and is
refused, naming the first run's pid and host. The kernel releases a ``flock`` when its process ends,
however it ends (``kill -9`` included), so a lock left by a dead run is simply taken over (said once,
naming the dead run). A lock file that names *another host* whose lock is not held is not taken over
(some network file systems do not share ``flock`` between machines, so that run may still be going):
the message says to delete the file if that run is over.
"""
from __future__ import annotations

import json
import logging
import os
import socket
import sys
import time

from geonav.errors import InputError, OutputError

log = logging.getLogger(__name__)

__all__ = ["RunLock", "LockHeld"]


class LockHeld(InputError):
    """Another run holds the output folder's lock."""


class RunLock:
    """The exclusive lock of one batch run on its output folder (a context manager).

    Parameters
    ----------
    path : str
        The lock file (its folder must exist).
    what : str
        How messages call the folder (the output folder).

    Attributes
    ----------
    took_over : dict or None
        The record of a dead run whose lock was taken over (its ``pid``, ``host``, ``started``).
    """

    def __init__(self, path: str, *, what: str) -> None:
        self.path = path
        self.what = what
        self.took_over: dict | None = None
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        import fcntl

        try:
            os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError(f"cannot create the lock file {self.path} ({exc.strerror}); the output folder "
                              f"{self.what} must be writable") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = _read(fd)
            os.close(fd)
            raise self._held(other) from None
        if not _same_file(fd, self.path):  # the holder removed it between our open and our flock: try again
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            return self.acquire()
        other = _read(fd)
        host = socket.gethostname()
        if other and other.get("pid") != os.getpid():
            if other.get("host") not in (None, host):
                fcntl.flock(fd, fcntl.LOCK_UN)
                os.close(fd)
                raise LockHeld(f"{self.what} was locked by a batch run on another machine ({_describe(other)}, "
                               f"lock file {self.path}); if that run is over, delete the lock file and rerun",
                               param="outdir")
            self.took_over = other
            log.info("%s: took over the lock of an earlier batch run that is no longer running (%s)",
                     self.what, _describe(other))
        rec = {"pid": os.getpid(), "host": host, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:500]}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(rec) + "\n").encode(), 0)
        except OSError as exc:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise OutputError(f"cannot write the lock file {self.path} ({exc.strerror}); free some space in "
                              f"{self.what} or choose another output folder") from None
        self._fd = fd
        return self

    def _held(self, other: dict | None) -> LockHeld:
        return LockHeld(f"{self.what} is being written by another lrnav-geo batch run ({_describe(other)}, "
                        f"lock file {self.path}); wait for it to finish, or choose another output folder "
                        f"(`outdir`)", param="outdir")

    def release(self) -> None:
        """Remove the lock file and release the lock (the file is removed first, while still held)."""
        import fcntl

        if self._fd is None:
            return
        try:
            os.remove(self.path)
        except OSError:
            pass
        try:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False


def _same_file(fd: int, path: str) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _read(fd: int) -> dict | None:
    try:
        data = os.pread(fd, 4096, 0)
        rec = json.loads(data.decode("utf-8", "replace")) if data.strip() else None
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def _describe(rec: dict | None) -> str:
    if not rec:
        return "pid and host unknown"
    started = f", started {rec['started']}" if rec.get("started") else ""
    return f"pid {rec.get('pid')} on host {rec.get('host')}{started}"
