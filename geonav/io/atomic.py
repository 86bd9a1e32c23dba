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
from typing import Iterator, Mapping, Sequence

from geonav.errors import InputError, OutputError

__all__ = ["atomic_path", "refuse_overwrite", "write_bytes_atomic", "ensure_folder"]


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, *, verify=None) -> Iterator[str]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` only if the block succeeds.

    The temporary name is ``.<stem>.<pid>-<hex>.tmp<ext>`` (GDAL still picks the driver from the
    extension); it is removed on any failure (including KeyboardInterrupt and SIGTERM), and temporaries
    of ``target`` left by a killed run are removed first (:func:`geonav.io.outputs.remove_stale_temporaries`).
    ``verify(tmp)``, if given, runs before the rename and raises if the file does not read back. A failed
    write (disk full, file too large, read-only folder) raises :class:`~geonav.errors.OutputError`
    naming the folder; an existing ``target`` is then left as it was.
    """
    from geonav.io.outputs import check_output_folder, is_write_failure, remove_stale_temporaries, temp_name, \
        write_failure

    target = os.fspath(target)
    check_output_folder(target)
    remove_stale_temporaries(target)
    tmp = temp_name(target)
    previous = _raise_on_sigterm()
    try:
        try:
            yield tmp
            if verify is not None:
                verify(tmp)
            os.replace(tmp, target)
        except Exception as exc:
            if is_write_failure(exc) and not isinstance(exc, OutputError):
                raise write_failure(target, exc) from None
            raise
    finally:
        for leftover in (tmp, tmp + ".aux.xml", tmp + ".ovr", tmp + "-wal", tmp + "-shm", tmp + "-journal"):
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
                     inputs: Mapping[str, str | os.PathLike | Sequence[str | os.PathLike] | None], *,
                     styled: Sequence[str] = ()) -> None:
    """Refuse outputs that would replace an input file, two outputs naming one file, or a folder that is
    missing, read-only or full.

    Checked before any work, so a run never writes its first output and then fails on the second. Every
    output's side files count too (a GeoTIFF's ``.aux.xml``/``.ovr``, a GeoPackage's ``-wal``; for the
    outputs named in ``styled``, a cost raster's ``.qml`` and ``.png`` quicklook), and so do an input's
    own files (a shapefile's parts, an image's world file and ``.aux.xml``). Paths are compared resolved
    (``..``, symbolic links) and with :func:`os.path.samefile` (hard links).

    Parameters
    ----------
    outputs : mapping parameter name -> output path (``None`` entries are ignored), e.g.
        ``{"probs_path": "x.tif"}``; messages name the parameter as ```probs_path``` (the CLI shows its option).
    inputs : mapping description -> input path or paths, e.g. ``{"the input image": "ortho.tif"}``
    styled : parameter names (keys of ``outputs``) of cost rasters, with a style and quicklook beside them

    Raises
    ------
    InputError
        Naming the parameter (``param``), the file and what to do.
    OutputError
        An output folder is read-only or full.
    """
    from geonav.io.outputs import check_output_folder, input_side_files, side_files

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
            if ext.lower() == ".shp":  # a shapefile's parts, present or not
                protected += [(what, p, stem + e) for e in (".shx", ".dbf", ".prj", ".cpg")]
            protected += [(what, p, side) for side in input_side_files(p) if os.path.exists(side)]
    seen: list[tuple[str, str]] = []
    for option, value in outputs.items():
        for out in paths(value):
            check_output_folder(out, param=option)
            written = [(out, None)] + [(s, s) for s in side_files(out, cost=option in styled)]
            for what, shown, p in protected:
                for w, side in written:
                    if same(w, p):
                        how = "" if side is None else f" ({os.path.basename(side)} is written beside it)"
                        target = f"{what} {shown}" + ("" if p == shown else f" (its {os.path.basename(p)})")
                        raise InputError(f"`{option}` {out} would overwrite {target}{how}; choose another output name",
                                         param=option)
            for other_opt, other in seen:
                if any(same(w, other) for w, _ in written):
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
