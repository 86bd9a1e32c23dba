"""The batch manifest (``OUTDIR/manifest.jsonl``) and the fingerprints it records; batch input lists.

The manifest is JSON lines: a header record (``"kind": "batch"``: model fingerprint, mode, dtype, compute
tile) then one record per tile (``"kind": "tile"``). A tile's newest record wins, so a record is appended
(and flushed to disk) the moment its tile is finished: a run killed at any moment loses at most the
tiles in flight. A line cut short by a kill is ignored on reading. At the start of each run the file is
rewritten (atomically) with only the newest record per tile.

Tile records hold *names* and checksums; no path read from a manifest is ever used to write.
"""
from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import re
from typing import Iterable, Sequence

from geonav.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["file_sha256", "file_fingerprint", "read_manifest", "ManifestWriter", "expand_inputs", "RASTER_EXTENSIONS",
           "remove_stale_temporaries", "prepare_outdir", "scratch_folder"]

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


def read_manifest(path: str | os.PathLike) -> tuple[dict | None, dict[str, dict]]:
    """``(header, newest record per tile name)`` of a manifest; ``(None, {})`` if there is none.

    Raises
    ------
    InputError
        The file exists but is not a batch manifest.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return None, {}
    header, tiles = None, {}
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        lines = f.read().split("\n")
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if n >= len(lines) - 1:  # the last line, cut short by a kill
                log.warning("%s: ignoring an incomplete last line (an interrupted run)", path)
                continue
            raise InputError(f"{path}: line {n} is not JSON; this is not a batch manifest (move it away or use "
                             f"another output folder)") from None
        if not isinstance(rec, dict):
            raise InputError(f"{path}: line {n} is not a record; this is not a batch manifest")
        if rec.get("kind") == "batch":
            header = rec
        elif rec.get("kind") == "tile" and isinstance(rec.get("name"), str):
            tiles[rec["name"]] = rec
    if header is None and tiles:
        raise InputError(f"{path} has tile records but no batch header; this is not a manifest written by "
                         f"lrnav-geo batch (move it away or use another output folder)")
    return header, tiles


class ManifestWriter:
    """Appends records to a manifest, one flushed and fsynced line per record.

    :meth:`start` rewrites the file with the header and the records kept from earlier runs (atomically).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = os.fspath(path)
        self._f = None

    def start(self, header: dict, kept: Iterable[dict]) -> None:
        from geonav.io.atomic import atomic_path
        with atomic_path(self.path) as tmp:
            with open(tmp, "w", encoding="utf-8") as f:
                for rec in [header, *kept]:
                    f.write(json.dumps(rec, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
        self._f = open(self.path, "a", encoding="utf-8")

    def append(self, record: dict) -> None:
        self._f.write(json.dumps(record, sort_keys=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "ManifestWriter":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False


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

    def add(p: str) -> None:
        p = os.path.abspath(p)
        key = os.path.realpath(p)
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
            entries = [ln for ln in lines if ln and not ln.startswith("#")]
            if not entries:
                raise InputError(f"{item}: the list file names no input; put one GeoTIFF path per line")
            for ln in entries:
                expand(ln, os.path.dirname(os.path.abspath(lst)), depth + 1)
            return
        path = item if os.path.isabs(item) else os.path.join(base, item)
        if os.path.isdir(path):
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
        elif os.path.isfile(path):
            add(path)
        else:
            raise InputError(f"{item}: no such file, folder or pattern; check the path")

    for item in items:
        expand(item, os.getcwd(), 0)
    if not out:
        raise InputError("INPUT names no raster; give GeoTIFF files, folders, 'globs', @list.txt or a VRT")
    return out


_TEMPORARY = re.compile(r"^\..+\.[0-9a-f]{8}\.tmp\.tif(\.cog\.tif|\.aux\.xml|\.ovr)?$")


def remove_stale_temporaries(folder: str | os.PathLike) -> int:
    """Remove the temporaries a killed run left in a tiles folder (``.<name>.<8 hex>.tmp.tif``, see
    :func:`geonav.io.atomic.atomic_path`); never a final name. Returns how many were removed."""
    n = 0
    for name in os.listdir(folder):
        if _TEMPORARY.match(name):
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
