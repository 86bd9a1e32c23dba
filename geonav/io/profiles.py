"""Mission profile files: TOML in, a frozen :class:`~geonav.config.MissionProfile` out."""
from __future__ import annotations

import os
import tomllib

from geonav.config import MissionProfile
from geonav.errors import ConfigError

__all__ = ["load_profile"]


def load_profile(path: str | os.PathLike | None) -> MissionProfile:
    """Read a mission profile TOML file (``None``: the documented defaults).

    Parameters
    ----------
    path : path-like or None
        A TOML file with ``[cost]``, ``[cost.weights]`` and ``[mobility]`` tables (docs/profiles.md);
        unknown keys are refused.

    Returns
    -------
    MissionProfile
        ``.cost`` (weights, ``c_unknown``, ``c_min``) and ``.mobility`` (speeds, energy, battery).

    Raises
    ------
    ConfigError
        No such file, invalid TOML, unknown keys or invalid values (``param="profile"``).

    Examples
    --------
    >>> from geonav import load_profile
    >>> load_profile(None).cost.c_unknown
    30.0
    >>> sorted(load_profile(None).cost.weights)
    ['building', 'debris', 'grass', 'road']
    """
    if path is None:
        return MissionProfile()
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such profile; check the path or omit `profile` for the defaults",
                          param="profile") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a folder, not a profile TOML file", param="profile") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        why = "not text (a binary file?)" if isinstance(exc, UnicodeDecodeError) else f"not valid TOML ({exc})"
        raise ConfigError(f"{path}: {why}; give a mission profile TOML (see docs/profiles.md)", param="profile") from None
    return MissionProfile.from_dict(data, source=path)
