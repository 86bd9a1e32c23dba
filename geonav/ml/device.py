"""Which torch device computes: the one place that turns a ``device`` parameter into a ``torch.device``,
and the CPU threads that run the CNN's compute tiles.

**Why tiles run on single-threaded kernels.** oneDNN picks its convolution algorithm, and how it
splits a reduction, from the shapes *and the number of threads* it is given. On an AMD EPYC
(AVX-512, AVX512-BF16, no AMX) the reference network's output layer (a 1 x 1 convolution over 100
maps, batch 1) gives other float32 bits with 2 threads than with 1 (benchmarks/threads_determinism.py
shows it layer by layer), so a classification with one torch thread and one with two, or a Dask worker with one
thread and the in-process classify with two, wrote outputs a few ULP apart. :func:`tile_pool` gives
threads that each run torch with exactly **one intra-op thread**: the CNN is parallel over compute
tiles, never inside one, and a tile's bytes depend only on its pixels, the model and the precision
(and the CPU's instruction set), never on the thread count, the worker layout or the block size.
Measured on the 2-core AMD machine: as fast as or faster than 2-thread kernels (whole blocks, dense
and fast, fp32 and bf16; docs/benchmarks.md).

**Freed memory is kept.** Tiles computed in several threads allocate their intermediates (4-8 MB
each) from per-thread malloc arenas, which glibc hands back to the operating system after each tile
and then faults in again: the system time of a dense classify tripled (0.9 -> 2.7 s on 2500^2 px).
:func:`tile_pool` therefore raises glibc's mmap and trim thresholds to 32 and 64 MB (``mallopt``,
once per process, Linux/glibc only), which brings it back (0.9 s; peak memory +4 %).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

from geonav.errors import InputError

__all__ = ["resolve_device", "set_cpu_threads", "tile_pool", "default_tile_workers"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """The torch device for a ``device`` parameter.

    Parameters
    ----------
    device : {"auto", "cpu", "cuda", "cuda:N"} or torch.device
        ``"auto"``: CUDA when torch sees a GPU, else the CPU.

    Returns
    -------
    torch.device
        On CUDA, cuDNN autotuning and TF32 are switched off and deterministic kernels chosen, so the
        bytes of a classification do not depend on the block size on the GPU either.

    Raises
    ------
    InputError
        If the device is unknown, or CUDA is asked for and absent (``param="device"``).

    Examples
    --------
    >>> resolve_device("cpu")
    device(type='cpu')
    """
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError):
            dev = None
        if dev is None or dev.type not in ("cpu", "cuda"):
            raise InputError(f"`device` {device!r} is unknown; use auto, cpu or cuda", param="device") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"`device` {device}: no CUDA GPU is available to torch; use `device` cpu or auto",
                             param="device")
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    return dev


def set_cpu_threads(threads: int | None) -> None:
    """Use ``threads`` torch CPU threads (None: leave torch's default, all cores).

    Raises
    ------
    InputError
        If ``threads`` < 1 (``param="threads"``).
    """
    if threads is None:
        return
    if int(threads) < 1:
        raise InputError(f"`threads` {threads} must be >= 1", param="threads")
    torch.set_num_threads(int(threads))


_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def default_tile_workers() -> int:
    """How many compute tiles run at once on the CPU by default: torch's CPU thread count (set by
    :func:`set_cpu_threads`; all cores unless changed)."""
    return max(1, int(torch.get_num_threads()))


def tile_pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads, each running torch's CPU kernels on one intra-op thread.

    Every compute tile of the CNN runs in one of these threads, so its bytes never depend on how many
    threads the process (or a Dask worker) has: see the module docstring. The pool is made once per
    size and process; the calling thread's own torch thread count is left as it was.

    Raises
    ------
    InputError
        If ``workers`` < 1 (``param="threads"``).

    Examples
    --------
    >>> pool = tile_pool(2)
    >>> sorted(set(pool.map(lambda _: torch.get_num_threads(), range(8))))
    [1]
    """
    workers = int(workers)
    _keep_freed_memory()
    if workers < 1:
        raise InputError(f"`threads` {workers} must be >= 1", param="threads")
    key = (os.getpid(), workers)  # a forked child gets pools of its own (threads do not survive a fork)
    pool = _POOLS.get(key)
    if pool is not None:
        return pool
    with _POOLS_LOCK:
        pool = _POOLS.get(key)
        if pool is None:
            pool = ThreadPoolExecutor(workers, thread_name_prefix=f"lrnav-cnn{workers}")
            ready = threading.Barrier(workers)
            keep = torch.get_num_threads()

            def one_thread() -> None:
                # torch sets a thread's OpenMP thread count lazily, from the process-wide value, on its first
                # parallel call: make that call first, then set this thread's count to 1 (and keep it)
                torch.get_num_threads()
                torch.set_num_threads(1)
                ready.wait()  # holds each thread until all have started: one initialisation per thread

            for f in [pool.submit(one_thread) for _ in range(workers)]:
                f.result()
            torch.set_num_threads(keep)  # the process-wide value (and this thread's) as they were
            _POOLS[key] = pool
    return pool


_MALLOPT_DONE: list[bool] = []


def _keep_freed_memory() -> None:
    """glibc: serve allocations below 32 MB from the heap and keep up to 64 MB of freed memory (see the
    module docstring); elsewhere nothing."""
    if _MALLOPT_DONE:
        return
    _MALLOPT_DONE.append(True)
    import ctypes
    import sys
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024)
    mallopt(M_TRIM_THRESHOLD, 64 * 1024 * 1024)
