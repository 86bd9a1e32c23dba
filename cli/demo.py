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
    click.echo("")
    echo_table(["step", "seconds"], [(k, round(v, 1)) for k, v in res.seconds.items()]
               + [(k, "kept") for k in res.skipped], title="steps")
    m = res.metrics
    if m:
        click.echo("")
        rates = m.get("per_class", m)
        click.echo(f"classifier on the test half: combined rate {_pct(m.get('combined_rate'))}, "
                   f"balanced accuracy {_pct(m.get('balanced_accuracy'))}, ECE after calibration "
                   f"{_fmt_list(m.get('ece_after'))}")
    click.echo("")
    echo_table(["leg", "length_m", "cost", "time_s", "energy_kj", "low-confidence", "high-cost"],
               [(lg["name"], lg["length_m"], lg["cost"], lg["time_s"], lg["energy_kj"],
                 f"{100 * lg['share_low_confidence']:.1f}%", f"{100 * lg['share_high_cost']:.1f}%")
                for lg in res.legs + [res.route]], title="route")
    r = res.route
    click.echo(f"battery: needs {r['energy_kj']:.0f} kJ of {r['usable_kj']:.0f} kJ usable -> "
               f"{'OK' if r['battery_ok'] else 'NOT ENOUGH'}")
    click.echo("")
    echo_table(["output", "file"], sorted(res.files.items()), title=f"outputs in {res.out_dir}")


def _pct(v):
    return "n/a" if v is None else f"{100 * float(v):.1f}%"


def _fmt_list(v):
    if v is None:
        return "n/a"
    if isinstance(v, (list, tuple)):
        return ", ".join(f"{float(x):.3f}" for x in v)
    return f"{float(v):.3f}"
