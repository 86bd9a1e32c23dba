"""Run ``lrnav-geo ARGS`` with a fault injected (used by tests/test_faults.py in a subprocess).

    python fault_driver.py POINT N SIGNAL -- ARGS...

POINT ``progress``: the signal arrives at the N-th progress update (mid-computation);
POINT ``rename``: just before the N-th rename of a finished temporary onto its output (the temporary
is complete, the output not yet there). SIGNAL is ``SIGKILL`` (no clean-up possible) or ``SIGTERM``.
The hooks are test code: the library has no fault-injection points.
"""
from __future__ import annotations

import os
import signal
import sys
import time


def _in_cache(dst) -> bool:
    """Block-cache entries are renamed too; they are not outputs."""
    return os.fspath(dst).endswith(".npy") or os.fspath(dst).endswith(".blk")


def main() -> None:
    point, n, sig = sys.argv[1], int(sys.argv[2]), getattr(signal, sys.argv[3])
    args = sys.argv[sys.argv.index("--") + 1:]
    seen = [0]

    def fire() -> None:
        seen[0] += 1
        if seen[0] == n:
            sys.stderr.write(f"fault: {sys.argv[3]} at {point} {n}\n")
            sys.stderr.flush()
            os.kill(os.getpid(), sig)
            time.sleep(0.5)  # let the Python-level SIGTERM handler run before anything else happens

    if point == "progress":
        from geonav_cli import options
        orig = options.Progress.__call__

        def call(self, done, total):
            orig(self, done, total)
            fire()
        options.Progress.__call__ = call
    elif point == "rename":
        orig_replace = os.replace

        def replace(src, dst, *a, **k):
            if ".tmp" in os.path.basename(os.fspath(src)) and not _in_cache(dst):
                fire()
            return orig_replace(src, dst, *a, **k)
        os.replace = replace
    else:
        raise SystemExit(f"unknown fault point {point!r}")
    from geonav_cli.main import cli
    cli(args)


if __name__ == "__main__":
    main()
