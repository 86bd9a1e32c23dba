"""Package the QGIS plugin: ``python qgis_plugin/package.py dist/lrnav_geo_qgis.zip``.

The ZIP holds one top folder ``lrnav_geo/`` (what QGIS's "Install from ZIP" expects); caches and
editor files are left out, and entries are written in sorted order with a fixed timestamp so the
same sources give the same bytes.
"""
import os
import sys
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
PLUGIN = "lrnav_geo"
SKIP_DIRS = {"__pycache__", ".pytest_cache"}
SKIP_SUFFIXES = (".pyc", ".pyo", "~", ".swp")


def package(target: str) -> str:
    root = os.path.join(HERE, PLUGIN)
    os.makedirs(os.path.dirname(os.path.abspath(target)), exist_ok=True)
    files = []
    for folder, dirs, names in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS)
        files += [os.path.join(folder, n) for n in names if not n.endswith(SKIP_SUFFIXES)]
    tmp = target + ".tmp"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(files):
            arc = os.path.join(PLUGIN, os.path.relpath(path, root)).replace(os.sep, "/")
            info = zipfile.ZipInfo(arc, date_time=(2024, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            with open(path, "rb") as f:
                zf.writestr(info, f.read())
    os.replace(tmp, target)
    return target


if __name__ == "__main__":
    print(package(sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "..", "dist", "lrnav_geo_qgis.zip")))
