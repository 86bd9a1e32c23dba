"""Checks around every output: folders, side files, write failures, verification, stale temporaries.

* :func:`check_output_folder` — the folder exists and accepts a new file (a probe file is created and
  removed: permission bits say nothing to root, and a read-only mount says nothing to ``os.access``).
* :func:`side_files` / :func:`input_side_files` — the files an output implies (a GeoTIFF's ``.aux.xml``
  and ``.ovr``; a cost raster's ``.qml`` and ``.png`` quicklook; a PNG's world file and ``.aux.xml``;
  a GeoPackage's ``-wal``/``-shm``) and the files an input is made of (a shapefile's parts, a PNG's world
  file, ``.aux.xml``, ``.ovr``, ``.prj``), so that no output or side file replaces any input.
* :func:`write_failure` — a failed write (``ENOSPC``, ``EFBIG``, ``EROFS``, GDAL's ``_tiffWriteProc`` /
  ``CPLE_FileIO`` messages) as one :class:`~geonav.errors.OutputError` line naming the folder and cause.
* :class:`GdalErrors` — collects the errors GDAL signals while a file is written (some write errors,
  e.g. during the block-cache flush at close, are only logged by rasterio, never raised).
* :func:`verify_raster` — reopen a finished temporary and read its first and last block of every band
  (cheap), so a file that did not close cleanly never replaces a good one.
* :func:`temp_name` / :func:`remove_stale_temporaries` — temporaries are named
  ``.<name>.<pid>-<hex>.tmp<ext>``; a temporary whose process is gone is removed by the next run.
"""
from __future__ import annotations

import errno
import logging
import os
import re
import time
import uuid
from typing import Iterable

from geonav.errors import InputError, OutputError

log = logging.getLogger(__name__)

__all__ = ["BrokenOutput", "quiet_libtiff", "check_output_folder", "side_files", "input_side_files", "write_failure", "GdalErrors",
           "verify_raster", "temp_name", "remove_stale_temporaries", "is_write_failure", "pid_alive"]

class BrokenOutput(OSError):
    """A written temporary that GDAL reported errors for, or that does not read back (internal: turned
    into an :class:`~geonav.errors.OutputError` naming the target by :func:`write_failure`)."""


_WORLD_EXT = {".png": (".pgw", ".pngw"), ".jpg": (".jgw", ".jpgw"), ".jpeg": (".jgw", ".jpegw"),
              ".tif": (".tfw", ".tifw"), ".tiff": (".tfw", ".tiffw"), ".gif": (".gfw",), ".bmp": (".bpw",)}


def check_output_folder(path: str | os.PathLike, *, param: str | None = None) -> str:
    """Refuse an output whose folder is missing, not a folder, or does not accept new files.

    Returns the folder's absolute path.

    Raises
    ------
    InputError
        The folder does not exist.
    OutputError
        The folder is read-only, not writable for this user, or full.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"{path}: output folder {folder} does not exist; create it first", param=param)
    if os.path.isdir(path):
        raise InputError(f"{path} is a folder; give a file name for the output", param=param)
    probe = os.path.join(folder, f".lrnav-probe.{os.getpid()}-{uuid.uuid4().hex[:6]}.tmp")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.close(fd)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {_cause(exc.errno, str(exc))} (output folder {folder}); "
                          f"{_fix(exc.errno)}", param=param) from None
    finally:
        try:
            os.remove(probe)
        except OSError:
            pass
    try:  # a disk with (next to) no space left: say so now, not after the work
        st = os.statvfs(folder)
        free = st.f_bavail * st.f_frsize
    except (OSError, AttributeError):
        free = None
    if free is not None and free < _MIN_FREE_BYTES:
        kept = " (the existing file is left as it is)" if os.path.exists(path) else ""
        raise OutputError(f"cannot write {path}: the disk is full ({free} bytes free in {folder}); "
                          f"free some space or write to another folder{kept}", param=param)
    return folder


#: a folder with less free space than this is refused as full before any work
_MIN_FREE_BYTES = 16 * 1024


def side_files(path: str | os.PathLike, *, cost: bool = False) -> list[str]:
    """Files written (or replaced) beside output ``path``; with ``cost``, the cost raster's style and quicklook."""
    path = os.fspath(path)
    stem, ext = os.path.splitext(path)
    ext = ext.lower()
    out = [path + ".aux.xml"]
    if ext in (".tif", ".tiff"):
        out.append(path + ".ovr")
    if ext == ".png":
        out += [stem + w for w in _WORLD_EXT[".png"]] + [stem + ".wld"]
    if ext == ".gpkg":
        out += [path + "-wal", path + "-shm", path + "-journal"]
    if cost:
        png = stem + ".png"
        out += [stem + ".qml", png, png + ".aux.xml"]
    return out


def input_side_files(path: str | os.PathLike) -> list[str]:
    """The files an input is made of besides ``path`` itself (shapefile parts, world files, sidecars)."""
    path = os.fspath(path)
    stem, ext = os.path.splitext(path)
    e = ext.lower()
    out = [path + ".aux.xml", path + ".ovr", path + ".msk"]
    if e == ".shp":
        out += [stem + x for x in (".shx", ".dbf", ".prj", ".cpg", ".qix", ".sbn", ".sbx", ".qml")]
    if e in _WORLD_EXT:
        out += [stem + w for w in _WORLD_EXT[e]] + [stem + ".wld", stem + ".prj"]
    if e == ".gpkg":
        out += [path + "-wal", path + "-shm"]
    return out


def _cause(err: int | None, text: str = "") -> str:
    t = text.lower()
    if err == errno.ENOSPC or "no space left" in t or "disk full" in t or "free disk space" in t:
        return "the disk is full"
    if err == getattr(errno, "EDQUOT", -1) or "quota" in t:
        return "the disk quota is exceeded"
    if err == errno.EFBIG or "file too large" in t:
        return "the file is too large (file-size limit: ulimit -f, or the file system's maximum)"
    if err == errno.EROFS or "read-only file system" in t:
        return "the folder is on a read-only file system"
    if err in (errno.EACCES, errno.EPERM) or "permission denied" in t:
        return "permission denied (the folder is read-only for this user)"
    if err is not None and err in errno.errorcode:
        return os.strerror(err).lower()
    return text.strip().splitlines()[0] if text.strip() else "write error"


def _fix(err: int | None, text: str = "") -> str:
    c = _cause(err, text)
    if "full" in c or "quota" in c:
        return "free some space or write to another folder"
    if "too large" in c:
        return "raise the limit or write to another file system"
    if "read-only" in c or "permission" in c:
        return "choose a writable folder"
    return "check the folder, or write to another one"


_WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO,
                 getattr(errno, "EDQUOT", errno.ENOSPC)}
_WRITE_TEXT = re.compile(r"no space left|disk full|free disk space|file too large|read-only file system|"
                         r"_tiffwriteproc|_tiffseekproc|write error|i/o error|io error|write failed|"
                         r"permission denied|seek error|quota", re.I)


def is_write_failure(exc: BaseException) -> bool:
    """True for an exception that is a failed write (not a bug, not a user's bad input)."""
    if isinstance(exc, (OutputError, BrokenOutput)):
        return True
    if isinstance(exc, OSError) and not type(exc).__module__.startswith("rasterio") and exc.errno in _WRITE_ERRNOS:
        return True
    return bool(isinstance(exc, (OSError, RuntimeError, ValueError)) and _WRITE_TEXT.search(str(exc)))


_SPECIFIC = re.compile(r"no space left|disk full|free disk space|file too large|read-only file system|"
                       r"permission denied|quota", re.I)
_GDAL_MSG = re.compile(r"msg='([^']*)'")


def write_failure(target: str | os.PathLike, exc: BaseException | None = None, *, messages: Iterable[str] = (),
                  tmp: str | None = None, param: str | None = None) -> OutputError:
    """One-line :class:`OutputError` for a failed write of ``target`` (to raise ``from None``).

    The cause is taken from the error number, else from GDAL's messages, else found out: a folder with
    no space left is full; a temporary that reached the process's file-size limit (``ulimit -f``) is too large.
    """
    target = os.fspath(target)
    folder = os.path.dirname(os.path.abspath(target))
    msgs = [m for m in [str(exc) if exc is not None else "", *messages] if m]
    text = " ".join(msgs)
    # only a real OSError's errno is a POSIX error number (GDAL's exceptions carry a CPLE class number)
    err = exc.errno if isinstance(exc, OSError) and not type(exc).__module__.startswith("rasterio") else None
    cause_exc = getattr(exc, "__cause__", None) or getattr(exc, "__context__", None)
    if err is None and isinstance(cause_exc, OSError) and not type(cause_exc).__module__.startswith("rasterio"):
        err = cause_exc.errno
    if err is None and not _SPECIFIC.search(text):
        err = _found_out(folder, tmp)
    if err is None and not _SPECIFIC.search(text):
        first = _GDAL_MSG.findall(text) or [m.strip().splitlines()[0] for m in msgs if m.strip()] or ["write error"]
        cause, fix = f"write error ({first[0]})", "check the folder, or write to another one"
    else:
        cause, fix = _cause(err, text), _fix(err, text)
    kept = " (the existing file was left as it was)" if os.path.exists(target) else ""
    return OutputError(f"could not write {target}: {cause} in {folder}; {fix}{kept}", param=param)


def _found_out(folder: str, tmp: str | None) -> int | None:
    try:
        st = os.statvfs(folder)
        if st.f_bavail * st.f_frsize < 1 << 20:
            return errno.ENOSPC
    except OSError:
        pass
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
        if soft != resource.RLIM_INFINITY and tmp and os.path.exists(tmp) and os.path.getsize(tmp) >= soft * 0.5:
            return errno.EFBIG
    except (ImportError, OSError, ValueError):
        pass
    return None


_LIBTIFF_QUIET = False


def quiet_libtiff() -> None:
    """Stop libtiff printing its own errors on stderr (``_tiffWriteProc: No space left on device.``).

    GDAL receives them anyway (and rasterio logs them, where :class:`GdalErrors` sees them); libtiff's
    default handler prints them a second time straight to the terminal, bypassing Python, so a failed
    write would print several lines before our one-line message. Best effort: without ctypes or a
    loaded libtiff nothing changes.
    """
    global _LIBTIFF_QUIET
    if _LIBTIFF_QUIET:
        return
    _LIBTIFF_QUIET = True
    try:
        import ctypes
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            libs = {ln.split()[-1] for ln in f if "libtiff" in os.path.basename(ln.split()[-1])}
        for path in libs:
            lib = ctypes.CDLL(path)
            lib.TIFFSetErrorHandler.restype = ctypes.c_void_p
            lib.TIFFSetErrorHandler.argtypes = [ctypes.c_void_p]
            lib.TIFFSetErrorHandler(None)
    except Exception:  # noqa: BLE001 - cosmetic only
        log.debug("could not quieten libtiff's stderr handler", exc_info=True)


class GdalErrors(logging.Handler):
    """Context manager collecting the errors GDAL signals (rasterio logs them) while a file is written."""

    _LOGGERS = ("rasterio._err", "rasterio._env", "rasterio._io", "rasterio._base")

    def __init__(self) -> None:
        super().__init__(level=logging.DEBUG)
        self.messages: list[str] = []
        self._saved: list[tuple[logging.Logger, int, bool]] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if _WRITE_TEXT.search(msg):
            self.messages.append(msg)

    def __enter__(self) -> "GdalErrors":
        for name in self._LOGGERS:
            lg = logging.getLogger(name)
            self._saved.append((lg, lg.level, lg.propagate))
            if lg.getEffectiveLevel() > logging.INFO:
                lg.setLevel(logging.INFO)
                lg.propagate = False  # what we lowered the level for is ours, not the user's log
            lg.addHandler(self)
        return self

    def __exit__(self, *exc) -> None:
        for lg, level, prop in self._saved:
            lg.removeHandler(self)
            lg.setLevel(level)
            lg.propagate = prop
        self._saved.clear()

    @property
    def failed(self) -> bool:
        return bool(self.messages)


def verify_raster(path: str, *, height: int, width: int, count: int) -> None:
    """Reopen a finished raster and decode its first and last block of every band (and of the smallest
    overview); raise :class:`BrokenOutput` if it does not read back. Costs two blocks per band."""
    import rasterio
    from rasterio.windows import Window as RioWindow

    try:
        with GdalErrors() as errs, rasterio.open(path) as ds:
            if (ds.height, ds.width, ds.count) != (height, width, count):
                raise BrokenOutput(f"{path} reads back as {ds.count}x{ds.height}x{ds.width}, "
                                  f"not {count}x{height}x{width}")
            bh, bw = ds.block_shapes[0]
            bh, bw = min(bh, height), min(bw, width)
            last_r = (height - 1) // bh * bh
            last_c = (width - 1) // bw * bw
            for r, c in {(0, 0), (last_r, last_c)}:
                ds.read(window=RioWindow(c, r, min(bw, width - c), min(bh, height - r)))
            ovr = ds.overviews(1)
            if ovr:
                f = ovr[-1]
                ds.read(out_shape=(count, max(1, height // f), max(1, width // f)))
        if errs.failed:
            raise BrokenOutput("; ".join(errs.messages[:2]))
    except BrokenOutput:
        raise
    except Exception as exc:  # noqa: BLE001 - anything that stops it reading back means a broken file
        raise BrokenOutput(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None


_TEMP = re.compile(r"^\.(?P<base>.+)\.(?:(?P<pid>\d+)-)?[0-9a-f]{6,8}\.tmp(?P<ext>(?:\.[^.]+)?)"
                   r"(?P<side>(?:\.aux\.xml|\.ovr|\.ovr\d+\.tif|\.vrt|\.cog\.tif|-wal|-shm|-journal)?)$")


def temp_name(target: str | os.PathLike) -> str:
    """The temporary path for ``target``: ``.<stem>.<pid>-<hex6>.tmp<ext>`` in the same folder."""
    target = os.fspath(target)
    parent = os.path.dirname(os.path.abspath(target))
    base, ext = os.path.splitext(os.path.basename(target))
    return os.path.join(parent, f".{base}.{os.getpid()}-{uuid.uuid4().hex[:6]}.tmp{ext}")


def pid_alive(pid: int) -> bool:
    """True if process ``pid`` exists (or cannot be checked): its temporaries are not stale."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return True
    try:  # a killed process its parent has not reaped yet (a zombie) writes nothing more
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


def remove_stale_temporaries(target: str | os.PathLike, *, legacy_age_s: float = 60.0) -> list[str]:
    """Remove temporaries of ``target`` (our naming pattern) left by a killed run; returns the paths removed.

    A temporary is stale when the process named in it is gone (temporaries of a run still going are
    kept); a temporary without a process id (older versions) when it is older than ``legacy_age_s``.
    """
    target = os.fspath(target)
    parent = os.path.dirname(os.path.abspath(target))
    base, ext = os.path.splitext(os.path.basename(target))
    removed = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    now = time.time()
    for name in names:
        m = _TEMP.match(name)
        if not m or m.group("base") != base or m.group("ext").lower() != ext.lower():
            continue
        p = os.path.join(parent, name)
        try:
            if m.group("pid") is not None:
                if pid_alive(int(m.group("pid"))):
                    continue
            elif now - os.path.getmtime(p) < legacy_age_s:
                continue
            os.remove(p)
            removed.append(p)
        except OSError:
            continue
    if removed:
        log.info("removed %d temporary file(s) left by an interrupted run beside %s", len(removed), target)
    return removed
