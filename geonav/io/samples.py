"""The bundled sample tiles: found as package data (an installed wheel) or in a source checkout.

The wheel ships ``sample_tiles/`` as the data package ``geonav.sample_tiles`` (``pyproject.toml``), so
``lrnav-geo demo`` and the examples find it through :mod:`importlib.resources` wherever lrnav-geo is
installed; a source checkout (or an editable install) finds the folder beside the package.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

from geonav.errors import InputError

__all__ = ["sample_tiles_dir", "sample_path"]

#: the data package that holds the sample tiles in an installed wheel
PACKAGE = "geonav.sample_tiles"


def sample_tiles_dir() -> Path:
    """The folder of the sample tiles (``massachusetts-buildings/``, ``nb-aerial/``, ``demo/``).

    Returns
    -------
    Path
        The package data of an installed lrnav-geo, else the ``sample_tiles/`` folder of the checkout.

    Raises
    ------
    InputError
        Neither is present (``param="samples_dir"``: give the folder explicitly).

    Examples
    --------
    >>> (sample_tiles_dir() / "demo" / "mission.toml").is_file()
    True
    """
    candidates = []
    try:
        candidates.append(Path(str(importlib.resources.files(PACKAGE))))
    except (ModuleNotFoundError, TypeError):
        pass
    candidates.append(Path(__file__).resolve().parents[2] / "sample_tiles")
    for c in candidates:
        if (c / "demo" / "mission.toml").is_file():
            return c
    raise InputError(f"the sample tiles are not installed (looked in {', '.join(map(str, candidates))}); "
                     f"pass `samples_dir` DIR (the sample_tiles/ folder of a checkout)", param="samples_dir")


def sample_path(*parts: str) -> Path:
    """A file of the sample tiles, e.g. ``sample_path("massachusetts-buildings", "22978945_15.tif")``.

    Raises
    ------
    InputError
        The file is not among the sample tiles.

    Examples
    --------
    >>> sample_path("massachusetts-buildings", "22978945_15.tif").name
    '22978945_15.tif'
    """
    p = sample_tiles_dir().joinpath(*parts)
    if not p.exists():
        raise InputError(f"{p} is not among the sample tiles; see sample_tiles/README.md")
    return p
