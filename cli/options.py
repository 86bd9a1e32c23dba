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


#: Library parameter -> command-line option, where the option is not ``--`` + the parameter with dashes.
#: The library names parameters in its messages (```labels_crs```); :func:`flag_for` turns them into
#: the options a terminal user types.
PARAM_FLAGS: dict[str, str] = {
    "output": "-o", "probs_path": "-o", "out_path": "-o", "masks_path": "-o",
    "cost_path": "--cost", "cost_profile": "--profile", "raster_crs": "--crs", "json_file": "--json",
    "block_px": "--block", "label_files": "--label", "samples_dir": "--samples", "out_dir": "--out",
    "init_model": "--init", "cache_dir": "--cache", "split_text": "--split",
    "outdir": "-o", "tls": "--tls-ca-file/--tls-cert/--tls-key",
    "gsd_m": "--gsd", "resample": "--no-resample", "normalisation": "--normalise", "band_files": "BAND_FILES",
    "list_file": "--list", "max_patterns": "--max-patterns", "area": "--area",
}


#: this command's own options for library parameters, where they differ from :data:`PARAM_FLAGS` (route and
#: simulate: the waypoints' ``crs`` is ``--waypoints-crs``); set by :func:`use_flags`, cleared per command
_command_flags: dict[str, str] = {}


def use_flags(mapping: dict[str, str]) -> None:
    """Name this command's options for the library parameters in ``mapping`` (e.g. ``{"crs": "--waypoints-crs"}``)."""
    _command_flags.update(mapping)


def reset_command_state() -> None:
    """Forget the previous command's :func:`use_flags` and deprecation notes (one command = one run)."""
    _command_flags.clear()
    _said_deprecated.clear()


def flag_for(param: str) -> str:
    """The option of a library parameter: ``labels_crs`` -> ``--labels-crs`` (see :data:`PARAM_FLAGS`)."""
    if param in _command_flags:
        return _command_flags[param]
    return PARAM_FLAGS.get(param, "--" + param.replace("_", "-"))


def as_options(text: str) -> str:
    """Library text (a warning, a note) with its ```param``` references shown as options."""
    from geonav.errors import PARAM_REF
    return PARAM_REF.sub(lambda m: flag_for(m.group(1)), str(text))


_said_deprecated: set[str] = set()


def deprecated_alias(old: str, new: str, why: str = "") -> None:
    """Say once per run that option ``old`` is now ``new`` (old spellings work for one release)."""
    if old not in _said_deprecated:
        _said_deprecated.add(old)
        click.echo(f"note: {old} is now {new}{' (' + why + ')' if why else ''}; {old} still works in this release "
                   "and will be removed in the next", err=True)


def renamed(new_value, old_value, old: str, new: str, *, why: str = "", unset=None):
    """The value of option ``new`` given either as ``new`` or as its deprecated spelling ``old``.

    Says once that ``old`` is now ``new`` when ``old`` was used; refuses both with different values.
    ``unset`` is the value an option has when not given (``None``, or ``()`` for a repeatable one).
    """
    from geonav.errors import InputError

    if old_value == unset or old_value is None:
        return new_value
    if new_value != unset and new_value is not None and new_value != old_value:
        raise InputError(f"{old} {_show(old_value)} and {new} {_show(new_value)} disagree; give {new} only")
    deprecated_alias(old, new, why)
    return old_value


def _show(v) -> str:
    return " ".join(map(str, v)) if isinstance(v, (tuple, list)) else str(v)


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


_UNIT_SYMBOL = {"metre": "m", "meter": "m", "degree": "°", "foot": "ft", "US survey foot": "US ft",
                "foot (international)": "ft"}


def format_resolution(grid) -> str:
    """A grid's pixel size in the unit of its CRS, with the ground size in metres beside it when that
    unit is not the metre: ``0.5 m``, ``2.7e-06° (0.3 m x 0.3 m)``, ``1 US ft (0.305 m)``."""
    xres, yres = grid.res
    axes = grid.crs.axis_info
    unit = axes[0].unit_name if axes else "metre"
    symbol = _UNIT_SYMBOL.get(unit, unit)
    size = f"{xres:g}" if f"{xres:g}" == f"{yres:g}" else f"{xres:g} x {yres:g}"  # as printed, not to 1e-13
    if symbol == "m":
        return f"{size} m"
    dx, dy = grid.step_lengths_m()
    mid = len(dx) // 2
    mx, my = float(dx[mid]), float(dy[mid])
    ground = f"{mx:.3g} m" if abs(mx - my) <= 1e-3 * max(mx, my) else f"{mx:.3g} m x {my:.3g} m"
    return f"{size}{symbol} ({ground})" if symbol == "°" else f"{size} {symbol} ({ground})"


def precision_option(default: str = "auto"):
    """--precision fp32|bf16|auto for the commands that run the CNN (classify, batch, route --model)."""
    return click.option("--precision", type=click.Choice(["auto", "fp32", "bf16"]), default=default,
                        show_default=True,
                        help="CNN arithmetic: bf16 on CPUs with AMX/AVX512-BF16 or on CUDA (2-3x faster, "
                             "probabilities within 0.02 of fp32); fp32 is the exact reference; auto picks "
                             "bf16 where the hardware has it, else fp32.")


def rescale_option():
    """--rescale auto|FACTOR|LO,HI for the commands that classify imagery (classify, batch)."""
    return click.option("--rescale", default=None, metavar="auto|FACTOR|LO,HI",
                        help="Map the image's values linearly into the model's training range: auto (match the "
                             "image's 0.5-99.5 percentiles to the model's), a factor (e.g. 0.0625 for 12-bit data "
                             "given to an 8-bit model) or LO,HI (image values mapped to 0..255 for an 8-bit model, "
                             "else to the model's training range). batch decides it once per mosaic of tiles.")


def no_resample_option():
    """--no-resample for the commands that classify imagery (classify, batch)."""
    return click.option("--no-resample", is_flag=True,
                        help="Refuse an image whose GSD differs from the model's instead of resampling it to the "
                             "model's GSD.")


def echo_precision(precision: str, reason: str, requested: str) -> None:
    """One line saying which precision ran and why. A bf16 request that fell back to fp32 was already
    reported by the library's warning (once per process), so it is not repeated."""
    if not (requested == "bf16" and precision == "fp32"):
        click.echo(f"precision: {precision} ({reason})")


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
        if self._bar is None:
            self._bar = _bar_class()(total=total * self.scale, desc=self.desc, unit=self.unit, unit_scale=False,
                             dynamic_ncols=True, leave=False, disable=None,
                             bar_format=BAR_FORMAT)
        self._bar.n = done * self.scale
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


#: the progress bar: counts by geonav_cli.units.progress_number, then elapsed, time left and rate
BAR_FORMAT = "{l_bar}{bar}| {done_fmt}/{total_count_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}]"


def _bar_class():
    """tqdm with the counts formatted by :func:`geonav_cli.units.progress_number` (no exponents)."""
    from tqdm import tqdm

    from geonav_cli.units import progress_number

    class _Bar(tqdm):
        @property
        def format_dict(self):
            d = super().format_dict
            d["done_fmt"] = progress_number(d["n"], d["total"])
            d["total_count_fmt"] = "?" if d["total"] is None else progress_number(d["total"], d["total"])
            return d

    return _Bar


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


def echo_pricing(risk: float, hazards: dict, hazard_px: int, grid) -> None:
    """One line on a cost raster's risk λ and hazard pixels (nothing for a plain expected cost)."""
    parts = []
    if risk > 0:
        parts.append(f"risk-averse: expected cost + {risk:g} standard deviation{'' if risk == 1 else 's'} of the cost")
    if hazards:
        area = hazard_px * grid.pixel_area_m2()
        limits = ", ".join(f"{n} p >= {v:g}" for n, v in hazards.items())
        parts.append(f"{hazard_px:,} pixels ({area:,.0f} m²) impassable as hazards ({limits})")
    if parts:
        click.echo("; ".join(parts))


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
    # numbers with a unit are formatted by the caller (geonav_cli.units); a bare float keeps 4 decimals
    # (shares and rates 0..1), thousands grouped, the same in every row of a column
    if isinstance(v, float):
        from geonav_cli.units import fixed
        return fixed(v, 4)
    return str(v)


def _numeric(s: str) -> bool:
    try:
        float(s.replace(",", "").rstrip("%"))
        return True
    except ValueError:
        return False
