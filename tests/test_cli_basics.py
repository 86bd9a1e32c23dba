"""The command group itself: help is fast (no heavy imports), version, error rendering."""
import subprocess
import sys

import pytest

from geonav import __version__


def _run_py(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout


def test_help_does_not_import_heavy_modules():
    out = _run_py(
        "import sys; from geonav_cli.main import cli\n"
        "try:\n    cli(['--help'])\nexcept SystemExit:\n    pass\n"
        "print('HEAVY', sorted(m for m in ('torch', 'rasterio', 'dask', 'numba', 'geopandas') if m in sys.modules))")
    assert "rasterize" in out and "route" in out
    assert "HEAVY []" in out


def test_version(run_cli):
    code, out, _ = run_cli("--version")
    assert code == 0 and __version__ in out


def test_unknown_command_is_usage_error(run_cli):
    code, _, err = run_cli("no-such-command")
    assert code == 1 and "no-such-command" in err  # usage errors: exit 1, one line (README "Exit status")
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: ")


def test_geonav_error_is_one_line_exit_1(monkeypatch, run_cli):
    import click
    from geonav.errors import InputError
    from geonav_cli import main

    @click.command()
    def boom():
        raise InputError("x.tif has no CRS; pass --crs EPSG:xxxx")

    monkeypatch.setitem(main.COMMANDS, "boom", ("boom", "test"))
    monkeypatch.setattr(main.LazyGroup, "get_command", lambda self, ctx, name: boom if name == "boom" else None)
    code, out, err = run_cli("boom")
    assert code == 1
    assert err.strip() == "error: x.tif has no CRS; pass --crs EPSG:xxxx"
    with pytest.raises(InputError):
        run_cli("-v", "boom")


LAYERS = {
    "geonav.core": {"torch", "dask", "distributed", "click", "rasterio", "geopandas", "pyogrio", "tqdm"},
    "geonav.grid": {"torch", "dask", "click", "rasterio", "geopandas"},
    "geonav.config": {"torch", "dask", "click", "rasterio", "geopandas"},
}


def test_core_layer_is_pure():
    """geonav.core never imports torch, dask, click or file-I/O libraries (STYLE.md layering)."""
    import pkgutil
    import geonav.core
    mods = ["geonav.core." + m.name for m in pkgutil.iter_modules(geonav.core.__path__)] + ["geonav.grid", "geonav.config"]
    code = ("import sys\n"
            f"for m in {mods!r}: __import__(m)\n"
            "print(sorted(k.split('.')[0] for k in sys.modules))")
    loaded = set(eval(_run_py(code).strip().splitlines()[-1]))
    forbidden = set().union(*LAYERS.values())
    assert not (loaded & forbidden), f"core imports {loaded & forbidden}"
