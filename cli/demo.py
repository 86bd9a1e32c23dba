"""``lrnav-geo demo``: the whole pipeline on the bundled sample tiles."""
from __future__ import annotations

import click

from geonav_cli.options import echo_table, progress as progress_bar


@click.command(name="demo")
@click.option("--out", "out_dir", default="demo_out", show_default=True, type=click.Path(file_okay=False),
              help="Folder for every output.")
@click.option("--samples", "samples_dir", default=None, type=click.Path(file_okay=False, exists=True),
              help="The sample_tiles/ folder (default: the sample tiles installed with lrnav-geo).")
@click.option("--force", is_flag=True, help="Redo steps whose outputs already exist (default: resume).")
@click.option("--epochs", type=int, default=None, help="Most training epochs (default 25 of 40 steps; early stop on "
                                                       "the validation chips).")
@click.option("--minutes", type=float, default=None, help="Training time budget in minutes (default 1.5).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def command(out_dir, samples_dir, force, epochs, minutes, device):
    """Run rasterize -> dataset -> train -> classify -> cost -> route -> estimate on sample_tiles/.

    Uses the Massachusetts tile (buildings from a GIS layer), writes every output into OUT, a figure
    OUT/demo.png and prints a summary. A rerun skips finished steps; --force redoes them.
    """
    import dataclasses

    from geonav.pipeline.demo import DemoPlan, run_demo

    plan = DemoPlan()
    if epochs is not None:
        plan = dataclasses.replace(plan, epochs=epochs)
    if minutes is not None:
        plan = dataclasses.replace(plan, minutes=minutes)
    bars = []

    def progress(name):
        ctx = progress_bar(name)
        bar = ctx.__enter__()
        bars.append(ctx)
        return bar

    def on_step(name, what):
        for ctx in bars:
            ctx.__exit__(None, None, None)
        bars.clear()
        click.echo(f"[{name}] {'already done, kept (use --force to redo)' if what == 'skip' else 'running'}", err=True)

    try:
        res = run_demo(out_dir, samples_dir=samples_dir, plan=plan, force=force, device=device,
                       progress=progress, on_step=on_step)
    finally:
        for ctx in bars:
            ctx.__exit__(None, None, None)
    render_demo(res)


def render_demo(res) -> None:
    """The demo's summary: steps, the classifier's rates, the route table, the battery and the outputs."""
    from geonav_cli import units

    click.echo("")
    echo_table(["step", "time s"], [(k, units.seconds(v)) for k, v in res.seconds.items()]
               + [(k, "kept") for k in res.skipped], title="steps")
    m = res.metrics
    if m:
        click.echo("")
        rates = m.get("per_class", m)
        click.echo(f"classifier on the test half: combined rate {_pct(m.get('combined_rate'))}, "
                   f"balanced accuracy {_pct(m.get('balanced_accuracy'))}, ECE after calibration "
                   f"{_fmt_list(m.get('ece_after'))}")
    click.echo("")
    echo_table(units.ROUTE_HEADERS,
               [units.route_row(lg["name"], lg["length_m"], lg["cost"], lg["time_s"], lg["energy_kj"],
                                lg["share_low_confidence"], lg["share_high_cost"]) for lg in res.legs + [res.route]],
               title="route")
    r = res.route
    click.echo(units.battery_line(r["energy_kj"], r["usable_kj"], r["battery_kj"], r["battery_ok"]))
    click.echo("")
    echo_table(["output", "file"], sorted(res.files.items()), title=f"outputs in {res.out_dir}")


def _pct(v):
    from geonav_cli.units import percent
    return percent(v)


def _fmt_list(v):
    if v is None:
        return "n/a"
    if isinstance(v, (list, tuple)):
        return ", ".join(f"{float(x):.3f}" for x in v)
    return f"{float(v):.3f}"
