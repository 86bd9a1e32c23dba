"""``lrnav-geo``: the command group.

Commands live one per module and are imported only when invoked, so ``lrnav-geo --help`` stays
instant (no torch, no rasterio import). A :class:`~geonav.errors.GeonavError` becomes a one-line
message and exit 1, its parameter names (```labels_crs```) shown as options (``--labels-crs``,
:func:`geonav_cli.options.flag_for`); so is bad usage (click's usage errors, one line too); a traceback is
shown only with ``-v``.
"""
from __future__ import annotations

import importlib
import logging
import sys

import click

from geonav import __version__

#: command name -> (module under geonav_cli, one-line help shown by --help without importing it)
COMMANDS: dict[str, tuple[str, str]] = {
    "rasterize": ("rasterize", "Burn vector labels into per-class masks on an image's grid."),
    "stack": ("stack", "Stack single-band files (R, G, B, NIR) into one VRT image."),
    "dataset": ("dataset", "Build a Method A / Method B training set with disjoint splits."),
    "train": ("train", "Train the reference CNN and calibrate it."),
    "evaluate": ("evaluate", "Evaluate a model on a dataset split (thesis metrics)."),
    "calibrate": ("calibrate", "Redo the Bayesian calibration of a model."),
    "classify": ("classify", "Write probability (and cost) GeoTIFFs, block by block."),
    "costmap": ("costmap", "Recompute a cost GeoTIFF from a probability GeoTIFF."),
    "batch": ("batch", "Classify many tiles on Dask into seamless tiles, VRT mosaics and a manifest."),
    "route": ("route", "Plan a least-cost route through waypoints."),
    "estimate": ("estimate", "Time and energy of a route; does the battery suffice?"),
    "export": ("export", "Export a cost map and route: ROS 2 Nav2 map and waypoints, GPX, KML."),
    "demo": ("demo", "Run the whole pipeline on the bundled sample tiles."),
    "update": ("update", "Fine-tune a model from new labels, with a pattern memory."),
    "simulate": ("simulate", "Simulate a robot that perceives, learns, re-costs and replans."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS, key=list(COMMANDS).index)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module_name, _ = COMMANDS[name]
        try:
            module = importlib.import_module(f"geonav_cli.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"geonav_cli.{module_name}":
                return _unavailable(name)
            raise
        return module.command

    def format_commands(self, ctx, formatter):
        rows = [(name, help_) for name, (_, help_) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


def _unavailable(name: str) -> click.Command:
    @click.command(name=name, help=COMMANDS[name][1] + " (not available in this build)")
    def _cmd():
        raise click.ClickException(f"'{name}' is not available in this build of lrnav-geo")
    return _cmd


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="lrnav-geo")
@click.option("-v", "--verbose", count=True, help="More logging; show tracebacks on errors.")
@click.option("--progress", "progress_mode", type=click.Choice(["bar", "json", "none"]), default="bar",
              show_default=True, envvar="LRNAV_PROGRESS",
              help="bar: progress bars; json: one JSON event per line on stderr (progress, error) for "
                   "programs such as the QGIS plugin; none: quiet.")
@click.pass_context
def group(ctx: click.Context, verbose: int, progress_mode: str) -> None:
    """lrnav-geo: overhead imagery to navigation cost maps and robot routes.

    Typical run: rasterize -> dataset -> train -> classify -> route. See docs/ for a user guide.
    """
    from geonav_cli.options import reset_command_state, set_progress_mode

    reset_command_state()
    ctx.ensure_object(dict)
    ctx.obj["verbose"] = verbose
    set_progress_mode(progress_mode)
    level = logging.WARNING if verbose == 0 else (logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:  # library log text names parameters; show them as options
        if type(handler) is logging.StreamHandler and not isinstance(handler.formatter, _OptionFormatter):
            handler.setFormatter(_OptionFormatter("%(levelname)s %(name)s: %(message)s"))
    logging.getLogger("geonav").setLevel(level)


class _OptionFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        from geonav_cli.options import as_options
        return as_options(super().format(record))


def cli(argv=None) -> None:
    """Console-script entry point: run the group, turning library errors into one line + exit 1."""
    args = sys.argv[1:] if argv is None else list(argv)
    verbose = any(a in ("-v", "-vv", "--verbose") for a in args[:1]) or any(
        a.startswith("-v") and set(a[1:]) == {"v"} for a in args[:1])
    from geonav_cli.options import emit_event

    interrupted = ("interrupted: no half-written output was left; finished outputs (and, with --cache, "
                   "finished blocks) are kept")
    try:
        group.main(args=args, prog_name="lrnav-geo", standalone_mode=False)
    except (click.exceptions.Abort, KeyboardInterrupt):
        emit_event("error", message=interrupted, exit_code=130)
        click.echo(interrupted, err=True)
        sys.exit(130)
    except click.ClickException as exc:
        # every user mistake, click's usage errors included, is one line and exit 1 (README, "Exit status")
        message = _one_line(exc)
        emit_event("error", message=message, exit_code=1)
        click.echo(f"error: {message}", err=True)
        sys.exit(1)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into messages
        from geonav.errors import GeonavError
        if verbose:
            raise
        if isinstance(exc, GeonavError):
            from geonav_cli.options import flag_for
            message = exc.render(flag_for)
            emit_event("error", message=message, exit_code=1)
            click.echo(f"error: {message}", err=True)
            sys.exit(1)
        message = f"internal error: {type(exc).__name__}: {exc} (rerun with -v for the traceback, and report it)"
        emit_event("error", message=message, exit_code=3)
        click.echo(message, err=True)
        sys.exit(3)


def _one_line(exc: click.ClickException) -> str:
    """A click error as one line, with the command to ask for help on a usage error."""
    msg = " ".join(exc.format_message().split())
    ctx = getattr(exc, "ctx", None)
    if isinstance(exc, click.UsageError) and ctx is not None:
        msg += f" (see: {ctx.command_path} --help)"
    return msg


if __name__ == "__main__":
    cli()
