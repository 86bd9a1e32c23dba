"""Options and rendering shared by the commands (click decorators, progress bars, tables)."""
from __future__ import annotations

import contextlib
import json
import sys
import time
from typing import Callable, Iterator, Sequence

import click

#: how progress is rendered: "bar" (tqdm, default), "json" (JSON lines on stderr, for the QGIS plugin and
#: other programs) or "none"; set once by the ``--progress`` option of the command group
PROGRESS_MODES = ("bar", "json", "none")
_progress_mode = "bar"


def set_progress_mode(mode: str) -> None:
    """Choose how :class:`Progress` renders (see :data:`PROGRESS_MODES`)."""
    global _progress_mode
    if mode not in PROGRESS_MODES:
        raise ValueError(f"progress mode {mode!r} is not one of {PROGRESS_MODES}")
    _progress_mode = mode


def progress_mode() -> str:
    return _progress_mode


def emit_event(event: str, **fields) -> None:
    """Write one JSON-lines event to stderr when ``--progress json`` is on (else nothing).

    Events: ``{"event": "progress", "step": ..., "done": ..., "total": ..., "unit": ...}``,
    ``{"event": "error", "message": ..., "exit_code": ...}``; one object per line, flushed at once.
    """
    if _progress_mode != "json":
        return
    sys.stderr.write(json.dumps({"event": event, **fields}, allow_nan=False, default=str) + "\n")
    sys.stderr.flush()


def class_options(f):
    """--class-field/--classes/--label/--buffer-m/--all-touched, shared by rasterize and dataset."""
    f = click.option("--all-touched", is_flag=True, help="Burn every pixel a polygon touches (default: pixel centres).")(f)
    f = click.option("--buffer-field", default=None, help="Attribute holding a buffer width in metres for lines/points.")(f)
    f = click.option("--buffer-m", type=float, default=None, help="Buffer width in metres for line and point labels (total width).")(f)
    f = click.option("--label", "label_files", multiple=True, metavar="NAME=FILE",
                     help="One vector file per class, e.g. --label building=buildings.gpkg (repeatable).")(f)
    f = click.option("--classes", default=None, metavar="V=NAME,...",
                     help="Value-to-name map for --class-field, in output order, e.g. 1=forest,2=water.")(f)
    f = click.option("--class-field", default=None, help="Attribute field holding the class value.")(f)
    f = click.option("--labels-crs", default=None, help="CRS to assume for a label layer that has none.")(f)
    return f


def raster_options(f):
    f = click.option("--crs", "raster_crs", default=None, help="CRS to assume for a raster with none (e.g. EPSG:32633).")(f)
    f = click.option("--bands", default=None, help="1-based bands to read, e.g. 1,2,3 or 1,2,3,4 for RGB+NIR.")(f)
    return f


class Progress:
    """A tqdm bar (or JSON-lines events, see :func:`set_progress_mode`) behind the library's
    ``progress(done, total)`` callback protocol.

    JSON events are thinned to at most one per :attr:`JSON_INTERVAL_S` seconds, plus the first and the
    last (``done == total``), so a fast loop does not flood the reader.
    """

    JSON_INTERVAL_S = 0.2

    def __init__(self, desc: str, unit: str = "it", scale: float = 1.0, unit_fmt: str | None = None) -> None:
        self.desc = desc
        self.unit = unit
        self.scale = scale
        self._bar = None
        self._last_emit = None

    def __call__(self, done: float, total: float) -> None:
        if _progress_mode == "none":
            return
        if _progress_mode == "json":
            now = time.monotonic()
            if self._last_emit is None or done >= total or now - self._last_emit >= self.JSON_INTERVAL_S:
                self._last_emit = now
                emit_event("progress", step=self.desc, done=_finite(done * self.scale),
                           total=_finite(total * self.scale), unit=self.unit)
            return
        from tqdm import tqdm
        if self._bar is None:
            self._bar = tqdm(total=total * self.scale, desc=self.desc, unit=self.unit, unit_scale=False,
                             dynamic_ncols=True, leave=False, disable=None,
                             bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} {unit} [{elapsed}<{remaining}, {rate_fmt}]")
        self._bar.n = done * self.scale
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


@contextlib.contextmanager
def progress(desc: str, unit: str = "it", scale: float = 1.0) -> Iterator[Callable[[float, float], None]]:
    p = Progress(desc, unit, scale)
    try:
        yield p
    finally:
        p.close()


def _finite(v: float):
    v = float(v)
    return v if v == v and abs(v) != float("inf") else None


def echo_table(headers: Sequence[str], rows: Sequence[Sequence], *, title: str | None = None) -> None:
    """Print a plain aligned table to stdout."""
    cells = [[str(h) for h in headers]] + [[_fmt(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    if title:
        click.echo(title)
    for n, r in enumerate(cells):
        click.echo("  ".join(c.rjust(w) if n and _numeric(c) else c.ljust(w) for c, w in zip(r, widths)).rstrip())
        if n == 0:
            click.echo("  ".join("-" * w for w in widths))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def _numeric(s: str) -> bool:
    try:
        float(s.replace(",", "").rstrip("%"))
        return True
    except ValueError:
        return False
