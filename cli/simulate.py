"""``lrnav-geo simulate``: a robot that perceives, learns, re-costs and replans, against static and oracle maps."""
from __future__ import annotations

import click

from geonav_cli.options import class_options, echo_table, progress


@click.command(name="simulate")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("image", type=click.Path(dir_okay=False))
@click.argument("truth", required=False, type=click.Path(dir_okay=False))
@class_options
@click.option("--background", default=None, metavar="NAME",
              help="Truth class of pixels no label covers (as in 'dataset'), e.g. other.")
@click.option("--profile", required=True, type=click.Path(dir_okay=False),
              help="Mission profile (TOML): weights (true and believed cost), c_unknown, c_min, high_cost_per_m (hazards).")
@click.option("--start", required=True, metavar="X,Y", help="Start point in --waypoints-crs (lon,lat by default).")
@click.option("--goal", required=True, metavar="X,Y", help="Goal point in --waypoints-crs.")
@click.option("--via", multiple=True, metavar="X,Y", help="Via point, in visiting order (repeatable).")
@click.option("--waypoints-crs", "crs", default=None,
              help="CRS of --start/--via/--goal (default lon/lat, EPSG:4326).")
@click.option("--crs", "old_crs", default=None, hidden=True, help="Deprecated spelling of --waypoints-crs.")
@click.option("--image-crs", default=None,
              help="CRS to assume for IMAGE when it has none (e.g. EPSG:32633; classify's --crs).")
@click.option("--sensor-m", type=float, default=30.0, show_default=True, help="Sensor range in metres.")
@click.option("--cycle-m", type=float, default=100.0, show_default=True,
              help="Metres driven between learning cycles (fine-tune, recalibrate, re-cost, replan).")
@click.option("--perceive-every-m", type=float, default=None,
              help="Metres between perceptions (incremental replans) inside a cycle (default: sensor range / 3).")
@click.option("--window-margin-m", "margin_m", type=float, default=None,
              help="Metres of ground around the robot and the remaining waypoints that each replan searches "
                   "(default 60; route's --margin-m is another thing: a soft margin around exclusion zones).")
@click.option("--margin-m", "old_margin_m", type=float, default=None, hidden=True,
              help="Deprecated spelling of --window-margin-m.")
@click.option("--epochs", type=int, default=2, show_default=True, help="Fine-tuning epochs per cycle.")
@click.option("--patterns-per-class", type=int, default=150, show_default=True,
              help="Most new patterns per class taken from each cycle's perceived ground.")
@click.option("--per-class", type=int, default=150, show_default=True,
              help="Memory patterns per class drawn for each fine-tuning (balanced).")
@click.option("--max-cycles", type=int, default=200, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created): track.geojson, cycles.csv/.json, mission.png, summary.json, memory.npz, model_final.lrnav.")
def command(model, image, truth, labels_crs, class_field, classes, label_files, buffer_m, buffer_field, all_touched,
            background, profile, start, goal, via, crs, old_crs, image_crs, sensor_m, cycle_m, perceive_every_m, margin_m,
            old_margin_m, epochs,
            patterns_per_class, per_class, max_cycles, seed, device, out_dir):
    """Simulate a robot driving MODEL's map of IMAGE, with TRUTH labels as the ground it perceives.

    \b
      lrnav-geo simulate ma.lrnav 22978945_15.tif buildings_22978945_15.gpkg --class-field class \\
        --classes 1=building --background other --profile mission.toml --waypoints-crs EPSG:26986 \\
        --start 229118.8,894540.3 --goal 229318.8,894470.3 -o sim/

    Prints the regret of each drive (update, perceive-only, static, oracle) and the per-cycle table.
    """
    from geonav.errors import InputError
    from geonav.pipeline.train import TrainConfig
    from geonav.pipeline.dataset import ClassOptions
    from geonav.pipeline.route import parse_xy
    from geonav.pipeline.simulate import SimulateConfig, simulate_mission
    from geonav_cli.options import renamed, use_flags
    from geonav_cli.route import WAYPOINT_FLAGS, WAYPOINTS_WHY

    use_flags({**WAYPOINT_FLAGS, "margin_m": "--window-margin-m", "raster_crs": "--image-crs"})
    crs = renamed(crs, old_crs, "--crs", "--waypoints-crs", why=WAYPOINTS_WHY) or "EPSG:4326"
    margin_m = renamed(margin_m, old_margin_m, "--margin-m", "--window-margin-m",
                       why="the search window of each replan; route's --margin-m is a soft margin around zones")
    margin_m = 60.0 if margin_m is None else margin_m

    if truth is None and not label_files:
        raise InputError("no truth labels: pass TRUTH (a vector file) or --label NAME=FILE")
    opts = ClassOptions(class_field=class_field, classes=classes, label_files=tuple(label_files), buffer_m=buffer_m,
                        buffer_field=buffer_field, labels_crs=labels_crs, all_touched=all_touched)
    cfg = SimulateConfig(sensor_m=sensor_m, cycle_m=cycle_m, perceive_every_m=perceive_every_m, margin_m=margin_m,
                         max_cycles=max_cycles, patterns_per_class=patterns_per_class, per_class=per_class, seed=seed,
                         train=TrainConfig(epochs=epochs, optimizer="adam", patience=1, seed=seed, device=device,
                                                           photometric=0.0))
    with progress("driving", unit="m") as cb:
        res = simulate_mission(model, image, truth, opts, profile=profile, start=parse_xy(start, "start"),
                               goal=parse_xy(goal, "goal"), via=[parse_xy(v, "via") for v in via], crs=crs,
                               out_dir=out_dir, background=background, config=cfg, progress=cb,
                               raster_crs=image_crs)
    from geonav_cli import units

    s = res.summary
    rows = [[m, units.cost(s["true_cost"][m]), units.percent(s["regret"][m]), units.count(s["hazard_pixels"][m]),
             units.metres(s["length_m"][m]), "yes" if s["reached"][m] else "no"]
            for m in ("update", "perceive_only", "static", "oracle")]
    echo_table(["drive", "true cost", "regret", "hazard px", "length m", "reached"], rows,
               title=f"mission: {s['cycles']} cycle(s), optimal true cost {units.cost(s['optimal_true_cost'])}")
    cyc = [[c["cycle"], units.metres(c["distance_m"]), units.cost(c["true_cost_so_far"]), units.seconds(c["replan_s"]),
            units.count(c.get("blocks_reclassified", 0)),
            "-" if not c.get("rate_before") else units.percent(c["rate_before"]["rate"]),
            "-" if not c.get("rate_after") else units.percent(c["rate_after"]["rate"])] for c in res.drives["update"].cycles]
    echo_table(["cycle", "distance m", "true cost", "replan s", "blocks", "rate before", "rate after"], cyc,
               title="per cycle (update drive; rates of the map on the ground perceived in the cycle)")
    click.echo(f"wrote {res.outputs['summary']}, {res.outputs['track']}, {res.outputs['cycles_csv']}, "
               f"{res.outputs['figure']}")
