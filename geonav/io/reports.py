"""JSON reports (evaluation and training summaries), written atomically."""
from __future__ import annotations

import json
import math
import os

from geonav.io.atomic import atomic_path

__all__ = ["write_json", "json_safe"]


def json_safe(v):
    """Copy of ``v`` with NaN/inf floats replaced by None and tuples by lists (strict JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):  # numpy arrays and scalars
        return json_safe(v.tolist())
    return v


def write_json(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented, strict JSON to ``path`` (atomic).

    Raises
    ------
    InputError
        If the output folder does not exist.
    """
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text + "\n")
