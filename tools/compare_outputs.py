"""Compare two output folders written by tools/output_hashes.sh: every file byte for byte.

GeoPackages embed their creation time, so a ``.gpkg`` that differs in bytes is compared by content
(every feature's geometry WKB and attributes, via pyogrio) instead. ``*.stdout.masked`` is compared as
text with wall-clock figures masked. Exit status 0 when everything matches.

    .venv/bin/python tools/compare_outputs.py /tmp/before_out /tmp/after_out
"""
from __future__ import annotations

import hashlib
import sys
from pathlib import Path


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _gpkg_content(p: Path):
    import pyogrio
    df = pyogrio.read_dataframe(p)
    return [tuple(r) for r in df.drop(columns="geometry").itertuples(index=False)], [g.wkb for g in df.geometry]


def main(a: str, b: str) -> int:
    A, B = Path(a), Path(b)
    skip = (".stdout", ".stderr")
    fa = {p.relative_to(A) for p in A.rglob("*") if p.is_file() and not p.name.endswith(skip)}
    fb = {p.relative_to(B) for p in B.rglob("*") if p.is_file() and not p.name.endswith(skip)}
    bad = 0
    for rel in sorted(fa | fb):
        if rel not in fa or rel not in fb:
            print(f"ONLY IN {'first' if rel in fa else 'second'}: {rel}")
            bad += 1
            continue
        if _sha(A / rel) == _sha(B / rel):
            print(f"same bytes   {rel}")
        elif rel.suffix == ".gpkg" and _gpkg_content(A / rel) == _gpkg_content(B / rel):
            print(f"same content {rel} (GeoPackage; bytes differ by its timestamps)")
        else:
            print(f"DIFFERENT    {rel}")
            bad += 1
    print(f"{len(fa | fb) - bad} of {len(fa | fb)} outputs identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
