"""Atomic outputs: every file is written under a temporary name beside its target and renamed when complete.

An interrupted run (exception, Ctrl-C, SIGTERM from ``kill`` or a scheduler) never leaves a half-written
file at the target path, and never leaves the temporary behind. :func:`refuse_overwrite` checks, before
any work, that no output would replace an input or another output.
"""
from __future__ import annotations

import contextlib
import os
import signal
import threading
import uuid
from typing import Iterator, Mapping, Sequence

from geonav.errors import InputError

__all__ = ["atomic_path", "refuse_overwrite", "write_bytes_atomic", "ensure_folder"]


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` only if the block succeeds.

    The temporary name ends in ``.tmp.<ext>`` so GDAL still picks the right driver, and is removed on
    any failure (including KeyboardInterrupt).
    """
    target = os.fspath(target)
    parent = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(parent):
        raise InputError(f"{target}: output folder {parent} does not exist; create it first")
    base, ext = os.path.splitext(os.path.basename(target))
    tmp = os.path.join(parent, f".{base}.{uuid.uuid4().hex[:8]}.tmp{ext}")
    previous = _raise_on_sigterm()
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        for leftover in (tmp, tmp + ".aux.xml", tmp + ".ovr"):
            if os.path.exists(leftover):
                os.remove(leftover)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    aux = target + ".aux.xml"
    if os.path.exists(aux) and os.path.getmtime(aux) < os.path.getmtime(target):
        os.remove(aux)  # a stale sidecar from an earlier file would override the new metadata


def _sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through atomic_path, which removes its temporary


def _raise_on_sigterm():
    """Turn SIGTERM (``kill``, a scheduler's time limit) into ``SystemExit`` while a temporary exists.

    Returns the handler to restore, or ``None`` when nothing was installed (not the main thread, or
    someone else already handles SIGTERM).
    """
    if threading.current_thread() is not threading.main_thread():
        return None
    try:
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return None
        return signal.signal(signal.SIGTERM, _sigterm)
    except (ValueError, OSError):
        return None


def refuse_overwrite(outputs: Mapping[str, str | os.PathLike | None],
                     inputs: Mapping[str, str | os.PathLike | Sequence[str | os.PathLike] | None]) -> None:
    """Refuse outputs that would replace an input file, two outputs naming one file, or a missing folder.

    Checked before any work, so a run never writes its first output and then fails on the second.

    Parameters
    ----------
    outputs : mapping parameter name -> output path (``None`` entries are ignored), e.g.
        ``{"probs_path": "x.tif"}``; messages name the parameter as ```probs_path``` (the CLI shows its option).
    inputs : mapping description -> input path or paths, e.g. ``{"the input image": "ortho.tif"}``;
        a shapefile input protects its ``.shx``/``.dbf``/``.prj``/``.cpg`` sidecars too.

    Raises
    ------
    InputError
        Naming the parameter (``param``), the file and what to do.
    """
    def paths(v):
        if v is None:
            return []
        return [os.fspath(x) for x in ([v] if isinstance(v, (str, os.PathLike)) else v) if x is not None]

    def same(a: str, b: str) -> bool:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
        return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))

    protected = []
    for what, value in inputs.items():
        for p in paths(value):
            protected.append((what, p, p))
            stem, ext = os.path.splitext(p)
            if ext.lower() == ".shp":
                protected += [(what, p, stem + e) for e in (".shx", ".dbf", ".prj", ".cpg")]
    seen: list[tuple[str, str]] = []
    for option, value in outputs.items():
        for out in paths(value):
            parent = os.path.dirname(os.path.abspath(out))
            if not os.path.isdir(parent):
                raise InputError(f"{out}: output folder {parent} does not exist; create it first")
            for what, shown, p in protected:
                if same(out, p):
                    raise InputError(f"`{option}` {out} would overwrite {what} {shown}; choose another output name",
                                     param=option)
            for other_opt, other in seen:
                if same(out, other):
                    raise InputError(f"`{other_opt}` and `{option}` both name {out}; give each output its own name",
                                     param=option)
            seen.append((option, out))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def ensure_folder(path: str | os.PathLike) -> None:
    """Create an output folder (and its parents) if missing.

    Raises
    ------
    InputError
        If it cannot be created (a file of that name, no permission).
    """
    try:
        os.makedirs(os.fspath(path), exist_ok=True)
    except OSError as exc:
        raise InputError(f"{os.fspath(path)}: cannot create the output folder ({exc.strerror}); "
                         f"pick a writable folder") from None
