"""The CPU's feature flags, read from ``/proc/cpuinfo`` (Linux; empty elsewhere): detect, never assume."""
from __future__ import annotations

import functools

__all__ = ["cpu_flags", "cpu_name"]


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


@functools.lru_cache(maxsize=None)
def cpu_name() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (e.g. ``AMD EPYC 7763 64-Core Processor``), else what
    :func:`platform.processor` says, else ``"unknown CPU"``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = " ".join(line.split(":", 1)[1].split())
                    if name:
                        return name
    except OSError:
        pass
    import platform
    return platform.processor() or "unknown CPU"
