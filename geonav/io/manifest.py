"""The batch manifest (``OUTDIR/manifest.jsonl``) and the fingerprints it records; batch input lists.

The manifest is JSON lines: a header record (``"kind": "batch"``: model fingerprint, mode, dtype, compute
tile) then one record per finished tile (``"kind": "tile"``) and one per run (``"kind": "run"``: when,
where, how it ended). A tile's newest record wins. The file is only ever **appended to**, one flushed
and fsynced line per record the moment its tile is finished, so a run killed at any moment loses at
most the tiles in flight, and a resume over 10^5 finished tiles reads it once. A line cut short by a
kill (the last one) is cut off before the next run appends; a record that cannot be written whole (a
full disk) is cut off at once, so the file always ends with a whole line.

A tile record keeps its input's header and fingerprint with the file's size and modification time,
and its outputs' size, modification time and SHA-256: a rerun over unchanged files opens and hashes
none of them (:func:`output_matches`, :class:`FingerprintCache`).

Tile records hold *names* and checksums; no path read from a manifest is ever used to write.
"""
from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import re
import stat
from typing import Iterable, Sequence

from geonav.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["file_sha256", "file_fingerprint", "read_manifest", "ManifestWriter", "expand_inputs", "RASTER_EXTENSIONS",
           "remove_stale_temporaries", "prepare_outdir", "scratch_folder", "output_matches", "output_record",
           "FingerprintCache", "RealPaths"]

#: file endings taken from folders given as INPUT
RASTER_EXTENSIONS = (".tif", ".tiff")
_HEAD_TAIL_BYTES = 1 << 20
_GLOB_CHARS = set("*?[")


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a whole file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_fingerprint(path: str | os.PathLike) -> str:
    """A cheap identity of an input file: size, modification time and SHA-256 of its first and last MiB.

    Hashing whole inputs of a national mosaic would take as long as reading them; GeoTIFF headers and
    tile offsets sit at the ends, so an edited file changes this fingerprint (as does a copy without
    ``cp -p``, which costs a redo, never a wrong skip).
    """
    st = os.stat(path)
    h = hashlib.sha256(f"{st.st_size}:{st.st_mtime_ns}:".encode())
    with open(path, "rb") as f:
        h.update(f.read(_HEAD_TAIL_BYTES))
        if st.st_size > 2 * _HEAD_TAIL_BYTES:
            f.seek(-_HEAD_TAIL_BYTES, os.SEEK_END)
            h.update(f.read(_HEAD_TAIL_BYTES))
    return h.hexdigest()


class FingerprintCache:
    """Fingerprints of input files, reused while a file's size and modification time are unchanged.

    ``known`` maps a path to ``((size, mtime_ns), fingerprint)`` from earlier records; a file whose
    :func:`geonav.io.headers.stat_key` still matches is not read again.
    """

    def __init__(self, known: dict[str, tuple[tuple[int, int], str]] | None = None) -> None:
        self.known = dict(known or {})
        self.computed = 0
        self._stats: dict[str, tuple[int, int] | None] = {}

    def stat(self, path: str) -> tuple[int, int] | None:
        """:func:`geonav.io.headers.stat_key` of ``path``, taken once per cache (one plan): the files a
        plan reads, e.g. the one source of 10^5 VRT tiles, are stat'ed once."""
        if path in self._stats:
            return self._stats[path]
        from geonav.io.headers import stat_key
        st = self._stats[path] = stat_key(path)
        return st

    def get(self, path: str, stat: tuple[int, int] | None = None) -> str:
        """The fingerprint of ``path`` (``"missing"`` when it cannot be read)."""
        st = stat if stat is not None else self.stat(path)
        if st is None:
            return "missing"
        old = self.known.get(path)
        if old is not None and tuple(old[0]) == tuple(st):
            return old[1]
        try:
            fp = file_fingerprint(path)
        except OSError:
            return "missing"
        self.computed += 1
        self.known[path] = (st, fp)
        return fp

    def stat_of(self, path: str) -> tuple[int, int] | None:
        old = self.known.get(path)
        return None if old is None else tuple(old[0])  # type: ignore[return-value]


def output_record(path: str) -> dict:
    """What a tile record keeps of an output file: its name under ``tiles/``, SHA-256, size and mtime."""
    st = os.stat(path)
    return {"file": os.path.join("tiles", os.path.basename(path)), "sha256": file_sha256(path),
            "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def output_matches(outdir: str, out: dict | None, *, tiles_dir: str | None = None) -> bool:
    """Whether ``OUTDIR/tiles/<name>`` is the file a record describes (``tiles_dir``: that folder, if
    the caller has it joined already).

    Same size and modification time: yes, without reading it (a resume over 10^5 tiles hashes
    nothing); same size, other time (e.g. a folder copied without ``cp -p``): its SHA-256 decides.
    """
    if not out or not isinstance(out.get("file"), str):
        return False
    name = out["file"].rpartition("/")[2]  # a name, never a path from the record (os.path.basename)
    path = (tiles_dir or os.path.join(outdir, "tiles")) + os.sep + name
    try:
        st = os.stat(path)
        if st.st_size != out.get("bytes"):
            return False
        if out.get("mtime_ns") is not None and st.st_mtime_ns == out.get("mtime_ns"):
            return True
        return file_sha256(path) == out.get("sha256")
    except OSError:
        return False


def read_manifest(path: str | os.PathLike, *, runs: list | None = None) -> tuple[dict | None, dict[str, dict]]:
    """``(header, newest record per tile name)`` of a manifest; ``(None, {})`` if there is none.

    Run records (``"kind": "run"``) are appended to ``runs`` when it is given.

    Raises
    ------
    InputError
        The file exists but is not a batch manifest.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return None, {}
    state = {"header": None, "runs": [], "shared": {}}
    tiles: dict[str, dict] = {}

    def take(rec: dict) -> None:
        kind = rec.get("kind")
        if kind == "tile" and isinstance(rec.get("name"), str):
            _share(rec, state["shared"])
            tiles[rec["name"]] = rec
        elif kind == "batch":
            state["header"] = rec
        elif kind == "run":
            state["runs"].append(rec)

    # a few MB of lines at a time, each piece parsed as one JSON array: one parse per piece, the field
    # names shared by its records (10^5 records parsed line by line hold 10^5 copies of each name), the
    # file never in memory whole; a piece with a line that is not a whole record: line by line
    line0 = 0  # lines before the piece
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        rest = b""
        while True:
            block = f.read(_PIECE_BYTES)
            piece = rest + block
            if block:
                cut = piece.rfind(b"\n") + 1
                piece, rest = piece[:cut], piece[cut:]
            else:
                rest = b""
            final = not block or (f.tell() >= size and not rest.strip())  # nothing after this piece
            recs = None
            body = piece.strip()
            if body:
                try:
                    recs = json.loads(b"[" + body.replace(b"\n", b",") + b"]")
                except (json.JSONDecodeError, UnicodeDecodeError):
                    recs = None
                if recs is not None and all(isinstance(r, dict) for r in recs):
                    for rec in recs:
                        take(rec)
                else:
                    _parse_lines(path, piece, line0, final, take)
            del recs
            line0 += piece.count(b"\n")
            if final:
                break
    header = state["header"]
    if header is None and tiles:
        raise InputError(f"{path} has tile records but no batch header; this is not a manifest written by "
                         f"lrnav-geo batch (move it away or use another output folder)")
    if runs is not None:
        runs += state["runs"]
    return header, tiles


def _parse_lines(path: str, piece: bytes, line0: int, final: bool, take) -> None:
    """The records of a piece of a manifest, line by line: a line that is not JSON is an error naming it,
    except the file's last line (cut short by a kill), which is ignored."""
    lines = piece.split(b"\n")
    last = len(lines) - 1
    while last >= 0 and not lines[last].strip():
        last -= 1
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        n = line0 + k + 1
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            if final and k == last:  # the last line, cut short by a kill
                log.warning("%s: ignoring an incomplete last line (an interrupted run)", path)
                continue
            raise InputError(f"{path}: line {n} is not JSON; this is not a batch manifest (move it away or use "
                             f"another output folder)") from None
        if not isinstance(rec, dict):
            raise InputError(f"{path}: line {n} is not a record; this is not a batch manifest")
        take(rec)


#: bytes of manifest lines parsed at once (:func:`read_manifest`)
_PIECE_BYTES = 4 << 20
#: tile record fields whose values repeat from record to record (the model, the profile, ...): one object each
_SHARED_FIELDS = ("action", "dtype", "group", "kind", "mode", "model", "norm", "profile", "status", "precision_ran",
                  "error_kind", "rescale")


def _share(rec: dict, shared: dict) -> None:
    """Let a record's repeated values be the objects earlier records hold (10^5 records in memory)."""
    for k in _SHARED_FIELDS:
        v = rec.get(k)
        if type(v) is str:
            rec[k] = shared.setdefault(v, v)
    norm = rec.get("normalisation")
    if type(norm) is dict:
        key = ("normalisation", rec.get("norm"))
        old = shared.get(key)
        if old is None:
            shared[key] = norm
        elif old == norm:
            rec["normalisation"] = old


class ManifestWriter:
    """Appends records to a manifest, one flushed and fsynced line per record (never rewrites it).

    :meth:`start` writes the header when the file is new (atomically), or checks the file ends with a
    whole line (a line cut short by a killed run is cut off), then opens it for appending. A record that
    cannot be written whole (disk full) is cut off again and raises :class:`~geonav.errors.OutputError`
    naming the folder, so the file stays a valid manifest.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self._f = None

    def start(self, header: dict) -> None:
        from geonav.io.atomic import atomic_path
        from geonav.io.outputs import write_failure
        if not os.path.exists(self.path):
            with atomic_path(self.path) as tmp:
                with open(tmp, "w", encoding="utf-8") as f:
                    f.write(json.dumps(header, sort_keys=True) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
        try:
            self._f = open(self.path, "r+b")
            size = self._f.seek(0, os.SEEK_END)
            if size:
                self._f.seek(max(0, size - 1))
                if self._f.read(1) != b"\n":  # a torn last line (killed mid-write): cut it off
                    keep = _last_newline_end(self._f, size)
                    self._f.truncate(keep)
                    log.warning("%s: removed an incomplete last line left by an interrupted run", self.path)
            self._f.seek(0, os.SEEK_END)
        except OSError as exc:
            self.close()
            raise write_failure(self.path, exc) from None

    def append(self, record: dict) -> None:
        from geonav.io.outputs import write_failure
        data = (json.dumps(record, sort_keys=True) + "\n").encode("utf-8")
        pos = self._f.tell()
        try:
            self._f.write(data)
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as exc:
            try:  # keep the file a whole number of lines
                self._f = _reopen_truncated(self._f, self.path, pos)
            except OSError:
                pass
            raise write_failure(self.path, exc) from None

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None

    def __enter__(self) -> "ManifestWriter":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


def _last_newline_end(f, size: int) -> int:
    """Offset just after the last newline before ``size`` (0 if none)."""
    step = 1 << 16
    end = size
    while end > 0:
        start = max(0, end - step)
        f.seek(start)
        chunk = f.read(end - start)
        k = chunk.rfind(b"\n")
        if k >= 0:
            return start + k + 1
        end = start
    return 0


def _reopen_truncated(f, path: str, pos: int):
    """Drop whatever a failed write left after ``pos`` (the buffer too) and return a file open at ``pos``."""
    try:
        f.close()  # flushing the rest of a failed buffer may fail again: the truncate below fixes it
    except OSError:
        pass
    fd = os.open(path, os.O_RDWR)
    try:
        os.ftruncate(fd, pos)
        os.fsync(fd)
    finally:
        os.close(fd)
    g = open(path, "r+b")
    g.seek(pos)
    return g


class RealPaths:
    """``os.path.realpath`` of many absolute paths in few folders: each folder resolved once, a file itself
    only when it is a link (one ``lstat`` per file instead of one per path component)."""

    #: after this many files of one folder, its links are learnt from one listing instead of an lstat each
    LIST_AFTER = 64

    def __init__(self) -> None:
        self.folders: dict[str, list] = {}  # folder -> [its realpath, files asked for, names of links or None]

    def __call__(self, path: str) -> str:
        folder, name = os.path.split(path)
        if not name or name in (".", ".."):
            return os.path.realpath(path)
        f = self.folders.get(folder)
        if f is None:
            f = self.folders[folder] = [os.path.realpath(folder), 0, None]
        links = f[2]
        if links is None:
            f[1] += 1
            if f[1] > self.LIST_AFTER:
                try:
                    with os.scandir(folder) as it:
                        links = f[2] = {e.name for e in it if e.is_symlink()}
                except OSError:
                    links = f[2] = {}
        if links is None:
            if os.path.islink(path):
                return os.path.realpath(path)
        elif name in links:
            return os.path.realpath(path)
        return f[0] + os.sep + name if f[0] != os.sep else f[0] + name


def expand_inputs(items: Sequence[str]) -> list[str]:
    """Expand batch INPUT arguments into raster file paths (absolute, in order, without duplicates).

    Each item is a file (GeoTIFF or VRT), a folder (its ``.tif``/``.tiff`` files, recursively), a glob
    pattern (quoted on the shell: ``'tiles/**/*.tif'``), or ``@list.txt`` (one item per line; ``#``
    comments; relative lines are relative to the list's folder).

    Raises
    ------
    InputError
        An item matches no file, a list file is missing, or nothing at all was found.
    """
    out: list[str] = []
    seen: set[str] = set()
    real = RealPaths()

    def add(p: str) -> None:
        p = os.path.abspath(p)
        key = real(p)
        if key not in seen:
            seen.add(key)
            out.append(p)

    def expand(item: str, base: str, depth: int) -> None:
        if item.startswith("@"):
            lst = item[1:] if os.path.isabs(item[1:]) else os.path.join(base, item[1:])
            if depth > 4:
                raise InputError(f"{item}: list files nest deeper than 4 levels; flatten them")
            try:
                with open(lst, encoding="utf-8") as f:
                    lines = [ln.strip() for ln in f]
            except OSError as exc:
                raise InputError(f"{item}: cannot read the list file ({exc.strerror}); check the path") from None
            entries = [(n, ln) for n, ln in enumerate(lines, 1) if ln and not ln.startswith("#")]
            if not entries:
                raise InputError(f"{item}: the list file names no input; put one GeoTIFF path per line")
            for n, ln in entries:
                try:
                    expand(ln, os.path.dirname(os.path.abspath(lst)), depth + 1)
                except InputError as exc:
                    if str(exc).startswith(f"{lst} line "):
                        raise
                    raise InputError(f"{lst} line {n}: {exc}") from None
            return
        path = item if os.path.isabs(item) else os.path.join(base, item)
        try:
            mode = os.stat(path).st_mode
        except (OSError, ValueError):
            mode = 0
        if stat.S_ISREG(mode):  # the common case first (a list of 10^5 files): one stat per file
            add(path)
        elif stat.S_ISDIR(mode):
            found = sorted(p for p in glob.glob(os.path.join(glob.escape(path), "**", "*"), recursive=True)
                           if p.lower().endswith(RASTER_EXTENSIONS) and os.path.isfile(p))
            if not found:
                raise InputError(f"{item}: the folder holds no .tif/.tiff file; point INPUT at the tiles")
            for p in found:
                add(p)
        elif _GLOB_CHARS & set(item):
            found = sorted(p for p in glob.glob(path, recursive=True) if os.path.isfile(p))
            if not found:
                raise InputError(f"{item}: the pattern matches no file; check it (quote it so the shell leaves it to us)")
            for p in found:
                add(p)
        else:
            raise InputError(f"{item}: no such file, folder or pattern; check the path")

    for item in items:
        expand(item, os.getcwd(), 0)
    if not out:
        raise InputError("INPUT names no raster; give GeoTIFF files, folders, 'globs', @list.txt or a VRT")
    return out


_TEMPORARY = re.compile(r"^\..+\.(?:\d+-[0-9a-f]{6}|[0-9a-f]{8})\.tmp\.tif"
                        r"(\.cog\.tif|\.aux\.xml|\.ovr|\.ovr\d+\.tif|\.vrt)?$")


def remove_stale_temporaries(folder: str | os.PathLike, *, dead_only: bool = False) -> int:
    """Remove the temporaries a killed run left in a tiles folder (``.<name>.<pid>-<hex>.tmp.tif`` and
    their side files, see :func:`geonav.io.atomic.atomic_path`); never a final name. The caller holds
    the folder's run lock, so no other run is writing them. ``dead_only``: only those whose writing
    process (the pid in the name) no longer runs on this host (a worker killed mid-tile, at the end of
    a run). Returns how many were removed."""
    from geonav.io.outputs import pid_alive
    n = 0
    for name in os.listdir(folder):
        m = _TEMPORARY.match(name)
        if m:
            if dead_only:
                pid = re.search(r"\.(\d+)-[0-9a-f]{6}\.tmp\.tif", name)
                if pid is None or pid_alive(int(pid.group(1))):
                    continue
            try:
                os.remove(os.path.join(folder, name))
                n += 1
            except OSError:
                pass
    return n


def prepare_outdir(outdir: str | os.PathLike) -> tuple[str, str]:
    """Create ``OUTDIR/tiles`` and ``OUTDIR/.batch``; returns their paths.

    Raises
    ------
    InputError
        ``tiles`` resolves outside ``outdir`` (a link), or a folder cannot be created.
    """
    outdir = os.fspath(outdir)
    tiles, work = os.path.join(outdir, "tiles"), os.path.join(outdir, ".batch")
    try:
        os.makedirs(tiles, exist_ok=True)
        os.makedirs(work, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{outdir}: cannot create the output folders ({exc.strerror}); pick a writable `outdir`",
                         param="outdir") from None
    if not os.path.realpath(tiles).startswith(os.path.realpath(outdir) + os.sep):
        raise InputError(f"{tiles} points outside {outdir} (a link?); remove it", param="outdir")
    return tiles, work


def scratch_folder():
    """A temporary folder (context manager yielding its path), removed afterwards."""
    import tempfile
    return tempfile.TemporaryDirectory(prefix="lrnav-batch-")
