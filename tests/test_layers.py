"""The layers of docs/architecture.md, read from the source with ast (no import needed).

* only ``geonav/io`` opens files (rasters, vectors, TOML, JSON, .npy, the block cache, ...);
* only ``geonav/ml`` imports torch, and ``geonav/io`` never does (model files hold numpy arrays);
* ``geonav/core`` is pure: no torch, dask, click, rasterio, and nothing above it;
* the CLI calls the public API and ``geonav.pipeline`` only, never io/core/ml directly;
* the library names parameters, never command-line options (no ``--option`` text in ``geonav/``).

Each rule is also run against a small bad module, so the check itself is shown to fail.
"""
from __future__ import annotations

import ast
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
GEONAV = ROOT / "geonav"
CLI = ROOT / "cli"

#: modules whose import means reading or writing files
FILE_MODULES = {"rasterio", "pyogrio", "fiona", "safetensors", "tomllib", "PIL", "shutil", "tempfile", "h5py",
                "geopandas", "sqlite3"}
#: the only file-free part of those that may be imported outside io (a pixel-window value type)
FILE_MODULE_ALLOWED = {"rasterio.windows"}
#: calls that open, write, move or delete files: (object, attribute) or bare name
FILE_CALLS = {("", "open"), ("io", "open"), ("os", "open"), ("os", "replace"), ("os", "rename"), ("os", "remove"),
              ("os", "unlink"), ("os", "makedirs"), ("os", "mkdir"), ("os", "rmdir"), ("os", "scandir"),
              ("os", "listdir"), ("os", "utime"), ("os", "fdopen"), ("np", "load"), ("np", "save"),
              ("np", "savez"), ("np", "savez_compressed"), ("np", "fromfile"), ("np", "memmap"), ("np", "loadtxt"),
              ("np", "savetxt"), ("json", "load"), ("json", "dump"), ("tomllib", "load"), ("rasterio", "open"),
              ("pathlib", "Path")}
FILE_METHODS = {"read_text", "write_text", "read_bytes", "write_bytes", "tofile", "mkdir", "unlink", "rmdir", "touch"}


def _imports(tree: ast.AST) -> list[str]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
            out += [f"{node.module}.{a.name}" for a in node.names]
    return out


def _file_calls(tree: ast.AST) -> list[str]:
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and ("", f.id) in FILE_CALLS:
            found.append(f"{f.id}() line {node.lineno}")
        elif isinstance(f, ast.Attribute):
            obj = f.value.id if isinstance(f.value, ast.Name) else ""
            if (obj, f.attr) in FILE_CALLS or (obj == "numpy" and ("np", f.attr) in FILE_CALLS):
                found.append(f"{obj}.{f.attr}() line {node.lineno}")
            elif f.attr in FILE_METHODS:
                found.append(f".{f.attr}() line {node.lineno}")
    return found


def _top(name: str) -> str:
    return name.split(".")[0]


def violations(path: pathlib.Path, source: str | None = None) -> list[str]:
    """Layering violations of one module (``source`` overrides the file's text, for the self-tests)."""
    rel = path.relative_to(ROOT).as_posix()
    tree = ast.parse(source if source is not None else path.read_text(encoding="utf-8"))
    imports = _imports(tree)
    bad = []
    in_io, in_ml, in_core = rel.startswith("geonav/io/"), rel.startswith("geonav/ml/"), rel.startswith("geonav/core/")
    for name in imports:
        top = _top(name)
        if top == "torch" and not in_ml:
            bad.append(f"{rel} imports {name}: only geonav/ml imports torch")
        if rel.startswith("geonav/") and not in_io and top in FILE_MODULES and name not in FILE_MODULE_ALLOWED \
                and not any(name.startswith(a + ".") or name == a for a in FILE_MODULE_ALLOWED):
            bad.append(f"{rel} imports {name}: only geonav/io opens files")
        if in_io and (name.startswith("geonav.ml") or name.startswith("geonav.pipeline")):
            bad.append(f"{rel} imports {name}: io sits below ml and pipeline")
        if in_core and (top in {"dask", "click", "torch"} or name.startswith(("geonav.io", "geonav.ml",
                                                                               "geonav.pipeline"))):
            bad.append(f"{rel} imports {name}: core is pure")
        if rel.startswith("geonav/") and top in {"click", "tqdm", "geonav_cli"}:
            bad.append(f"{rel} imports {name}: only the CLI renders")
        if rel.startswith("cli/") and top == "geonav" and name not in ("geonav", "geonav.__version__") and not (
                name.startswith("geonav.pipeline") or name.startswith("geonav.errors")
                or (name.count(".") == 1 and name.split(".")[1] in _public_names())):
            bad.append(f"{rel} imports {name}: the CLI calls the public API and geonav.pipeline only")
    if rel.startswith("geonav/") and not in_io:
        bad += [f"{rel} opens a file: {c}" for c in _file_calls(tree)]
    return bad


def _public_names() -> set[str]:
    tree = ast.parse((GEONAV / "__init__.py").read_text(encoding="utf-8"))
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "_API":
            return {k.value for k in node.value.keys}
    raise AssertionError("geonav/__init__.py has no _API table")


def _modules():
    return sorted(list(GEONAV.rglob("*.py")) + list(CLI.rglob("*.py")))


@pytest.mark.parametrize("path", _modules(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_module_respects_the_layers(path):
    assert violations(path) == []


@pytest.mark.parametrize("rel, source, why", [
    ("geonav/io/modelfile.py", "import torch\n", "only geonav/ml imports torch"),
    ("geonav/io/modelfile.py", "from geonav.ml.bundle import ModelBundle\n", "io sits below"),
    ("geonav/pipeline/cache.py", "def f(p):\n    with open(p, 'rb') as f:\n        return f.read()\n", "opens a file"),
    ("geonav/pipeline/classify.py", "import rasterio\n", "only geonav/io opens files"),
    ("geonav/pipeline/classify.py", "import rasterio\nds = rasterio.open('x.tif')\n", "opens a file"),
    ("geonav/config.py", "import numpy as np\nnp.load('x.npy')\n", "opens a file"),
    ("geonav/core/cost.py", "from geonav.io.rasters import open_raster\n", "core is pure"),
    ("geonav/core/cost.py", "import pathlib\npathlib.Path('x').read_text()\n", "opens a file"),
    ("cli/classify.py", "from geonav.io.modelfile import read_model_file\n", "the CLI calls the public API"),
    ("cli/classify.py", "from geonav.core.cost import cost_from_probability\n", "the CLI calls the public API"),
])
def test_the_layering_check_catches_a_violation(rel, source, why):
    found = violations(ROOT / rel, source)
    assert any(why in v for v in found), found


def test_the_cli_may_use_the_public_api_and_pipeline():
    ok = "from geonav import load_model\nfrom geonav.pipeline.classify import classify_image\n"
    assert violations(ROOT / "cli/classify.py", ok) == []


OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]+")


def test_the_library_names_no_command_line_option():
    """Messages and docs inside geonav/ name parameters (```labels_crs```); only cli/ knows ``--labels-crs``."""
    found = []
    for path in sorted(GEONAV.rglob("*.py")):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for m in OPTION.finditer(line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {m.group(0)}")
    assert found == []
    assert OPTION.search('raise InputError("pass --labels-crs EPSG:xxxx")')  # the check itself bites
