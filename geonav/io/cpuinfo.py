"""The CPU's feature flags, read from ``/proc/cpuinfo`` (Linux; empty elsewhere): detect, never assume."""
from __future__ import annotations

import functools

__all__ = ["cpu_flags"]


@functools.lru_cache(maxsize=None)
def cpu_flags() -> frozenset[str]:
    """The ``flags`` of the first CPU in ``/proc/cpuinfo`` (e.g. ``avx512_bf16``, ``amx_bf16``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()
