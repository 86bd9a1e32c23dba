"""Image/label pairs from a list file or a folder (for ``dataset``): the only place that reads them.

**List file**: one pair per line, ``IMAGE LABELS [AREA] [field=NAME] [classes=VALUE=NAME,...]``, separated
by spaces or tabs; paths relative to the list's own folder; empty lines and ``#`` comments are skipped. A
path with spaces can be quoted (``"my image.tif"``). ``field=`` and ``classes=`` give this pair's own class
field and value map, for labels of another schema than the others (``classes=255=building`` for a label
raster). Paths are only read, never written to.

**Folder**: every raster (``.tif``, ``.tiff``, ``.vrt``, ``.jp2``, ``.img``) whose name does not say it is a
label (``mask``, ``label``) is paired with exactly one file beside it: ``NAME.gpkg``, ``NAME.geojson``,
``NAME.shp``, ``NAME_*.gpkg`` / ``.geojson`` / ``.shp``, or a label raster ``NAME_*mask*.tif`` /
``NAME_*label*.tif``. The area of each pair is its image's file name (give areas with a list file).
"""
from __future__ import annotations

import os
import re
import shlex

from geonav.errors import InputError

__all__ = ["read_pair_list", "scan_pair_folder"]

_RASTER = (".tif", ".tiff", ".vrt", ".jp2", ".img")
_VECTOR = (".gpkg", ".geojson", ".shp", ".json")
_LABEL_WORD = re.compile(r"(mask|label)", re.IGNORECASE)


def read_pair_list(path: str | os.PathLike) -> list[tuple[str, str, str | None, str | None, str | None]]:
    """``[(image, labels, area, class field, value map), ...]`` (None where not given) from a list file (see
    the module docstring).

    Raises
    ------
    InputError
        A missing file, a line that is not ``IMAGE LABELS [AREA]``, or a path that does not exist.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such list file; give a text file of IMAGE LABELS [AREA] lines",
                         param="list_file")
    base = os.path.dirname(os.path.abspath(path))
    out = []
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            try:
                parts = shlex.split(text.replace("\t", " "))
            except ValueError as exc:
                raise InputError(f"{path} line {n}: {exc}; quote paths with spaces") from None
            extra = {}
            while parts and parts[-1].split("=", 1)[0] in ("field", "classes") and "=" in parts[-1]:
                key, value = parts.pop().split("=", 1)
                extra[key] = value
            if len(parts) not in (2, 3):
                raise InputError(f"{path} line {n}: {text!r} is not IMAGE LABELS [AREA] [field=NAME] "
                                 f"[classes=VALUE=NAME,...]", param="list_file")
            image, labels = (p if os.path.isabs(p) else os.path.join(base, p) for p in parts[:2])
            for what, p in (("image", image), ("labels", labels)):
                if not os.path.exists(p):
                    raise InputError(f"{path} line {n}: the {what} {p} does not exist; fix the path (relative "
                                     f"paths are relative to the list's folder)", param="list_file")
            out.append((image, labels, parts[2] if len(parts) == 3 else None, extra.get("field"),
                        extra.get("classes")))
    if not out:
        raise InputError(f"{path} lists no pair; write one IMAGE LABELS [AREA] per line", param="list_file")
    return out


def scan_pair_folder(folder: str | os.PathLike) -> list[tuple[str, str]]:
    """``[(image, labels), ...]`` of a folder, sorted by image name (see the module docstring).

    Raises
    ------
    InputError
        No image in the folder, or an image with no or several label files.
    """
    folder = os.fspath(folder)
    names = sorted(os.listdir(folder))
    images = [n for n in names if n.lower().endswith(_RASTER) and not _LABEL_WORD.search(n)
              and not n.startswith(".")]
    if not images:
        raise InputError(f"{folder} holds no image (.tif, .vrt, ...); give IMAGE LABELS or a folder of images with "
                         f"their labels beside them")
    out = []
    for img in images:
        stem = os.path.splitext(img)[0]
        found = [n for n in names if n != img and (
            (os.path.splitext(n)[0] == stem and n.lower().endswith(_VECTOR))
            or (n.startswith(stem + "_") and n.lower().endswith(_VECTOR))
            or (n.startswith(stem + "_") and n.lower().endswith(_RASTER) and _LABEL_WORD.search(n[len(stem):])))]
        if len(found) != 1:
            what = "no label file" if not found else f"several label files ({', '.join(found)})"
            raise InputError(f"{os.path.join(folder, img)}: {what} beside it (looked for {stem}.gpkg, {stem}_*.gpkg, "
                             f"{stem}_*mask*.tif, ...); use a list file (`list_file`) to pair images and labels explicitly")
        out.append((os.path.join(folder, img), os.path.join(folder, found[0])))
    return out
