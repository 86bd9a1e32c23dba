"""``lrnav-geo route``: least-cost route through waypoints on a cost GeoTIFF (or straight from imagery
with ``--model``/``--image``, classifying only the blocks the route needs), as GeoJSON."""
from __future__ import annotations

import click

from geonav_cli.options import (echo_precision, echo_table, no_resample_option, precision_option, progress,
                                rescale_option)


#: route's and simulate's option for the library's waypoint ``crs`` (``--crs`` names an image's CRS elsewhere)
WAYPOINT_FLAGS = {"crs": "--waypoints-crs"}
WAYPOINTS_WHY = "the CRS of --start/--via/--goal; --crs names an image's CRS in the other commands"


@click.command(name="route")
@click.argument("cost", type=click.Path(dir_okay=False), required=False)
@click.option("--model", default=None, type=click.Path(dir_okay=False),
              help="Plan from imagery: the trained model (with --image; instead of COST).")
@click.option("--image", default=None, type=click.Path(dir_okay=False),
              help="Image (GeoTIFF or VRT) to classify on demand, with --model.")
@click.option("--mode", type=click.Choice(["dense", "fast"]), default="dense", show_default=True,
              help="With --model: cost grid of classify in this mode (fast: stride 4, 4x coarser).")
@click.option("--block", "block_px", type=int, default=128, show_default=True,
              help="With --model: processing block side in pixels (whole compute tiles).")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="With --model: block cache shared with classify (use classify --block of the same size).")
@click.option("--coverage", default=None, type=click.Path(dir_okay=False),
              help="With --model: write a GeoTIFF (and .png) of the blocks that were classified.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="With --model: where the CNN runs.")
@precision_option()
@rescale_option()
@no_resample_option()
@click.option("--start", default=None, metavar="X,Y", help="Start point in --waypoints-crs (lon,lat by default).")
@click.option("--via", multiple=True, metavar="X,Y", help="Via point, in visiting order (repeatable).")
@click.option("--goal", default=None, metavar="X,Y", help="Goal point in --waypoints-crs.")
@click.option("--waypoints-crs", "crs", default=None,
              help="CRS of --start/--via/--goal (default lon/lat, EPSG:4326).")
@click.option("--crs", "old_crs", default=None, hidden=True, help="Deprecated spelling of --waypoints-crs.")
@click.option("--image-crs", default=None,
              help="With --model: CRS to assume for an image with none (e.g. EPSG:32633; classify's --crs).")
@click.option("--points", type=click.Path(dir_okay=False), default=None,
              help="Point file with the waypoints instead of --start/--via/--goal.")
@click.option("--order-field", default=None, help="Field of --points giving the visiting order.")
@click.option("--exclude", multiple=True, type=click.Path(dir_okay=False),
              help="Vector file of exclusion zones, any CRS (repeatable); never entered.")
@click.option("--safety", multiple=True, type=click.Path(dir_okay=False),
              help="Vector file of safety zones (repeatable); travel only inside their union.")
@click.option("--zones-crs", default=None, help="CRS to assume for zone/point files without one.")
@click.option("--margin-m", type=float, default=0.0, show_default=True,
              help="Soft margin around exclusion zones, metres: cost up to x2 near them.")
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML (c_unknown, speeds, energy, battery; with --model also [cost.weights], default: by class name, see docs/profiles.md).")
@click.option("--connectivity", type=click.Choice(["8", "16"]), default="8", show_default=True,
              help="8 neighbours, or 16 (adds knight moves: less grid bias).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Route GeoJSON to write (EPSG:4326).")
@click.option("--gpkg", type=click.Path(dir_okay=False), default=None,
              help="Also write the route as a GeoPackage in the raster CRS.")
@click.option("--allow-low-cost", is_flag=True,
              help="Accept a cost raster whose values all lie in 0..1 below the profile's c_min (refused by "
                   "default: it looks like a probability raster).")
@click.option("--probs", type=click.Path(dir_okay=False), default=None,
              help="The probability GeoTIFF COST was made from, for the risk report (default: the one COST "
                   "records, written by classify).")
@click.option("--risk", type=float, default=None, metavar="LAMBDA",
              help="Risk-averse cost: expected cost + LAMBDA standard deviations (default: the profile's risk; "
                   "with COST: re-priced from the probabilities behind it).")
@click.option("--risk-points", type=int, default=0, show_default=True, metavar="N",
              help="Also write the N riskiest spots of the route (highest hazard probability, >= 20 m apart) "
                   "to OUTPUT_risk.geojson with a QGIS style.")
def command(cost, model, image, mode, block_px, cache_dir, coverage, device, precision, rescale, no_resample, start, via, goal, crs,
            old_crs, image_crs, points,
            order_field, exclude, safety, zones_crs, margin_m, profile, connectivity, output, gpkg, allow_low_cost,
            probs, risk, risk_points):
    """Plan the least-cost route on COST (cost per metre) through the waypoints.

    \b
      lrnav-geo route cost.tif --start -66.651,45.951 --goal -66.648,45.949 \\
          --exclude lake.gpkg --margin-m 20 --profile mission.toml -o route.geojson
      lrnav-geo route --model model.lrnav --image ortho.tif --profile mission.toml \\
          --start -71.146,42.296 --goal -71.134,42.300 --cache blocks/ --coverage cov.tif -o route.geojson

    With --model/--image the image is classified only where the search needs it; the route and its
    cost are exactly those of classify --cost on the whole image followed by route.

    Nodata, inf/NaN pixels (hazards among them) and exclusion zones are never entered. The route is
    exact (the least cost under the step-length x mean-cost metric). One LineString per leg plus the
    whole route, with length_m, cost, time_s, energy_kj, the shares over low-confidence and high-cost
    ground, and a risk report (expected metres per class, hazard probabilities met) when the
    probabilities behind the cost are at hand.
    """
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.route import parse_xy, route_on_raster
    from geonav_cli.options import renamed, use_flags

    use_flags(WAYPOINT_FLAGS)
    crs = renamed(crs, old_crs, "--crs", "--waypoints-crs", why=WAYPOINTS_WHY) or "EPSG:4326"
    lazy = model is not None or image is not None
    if lazy and cost is not None:
        raise click.UsageError("give either COST or --model MODEL --image IMAGE, not both")
    if lazy and (model is None or image is None):
        raise click.UsageError("planning from imagery needs both --model MODEL and --image IMAGE")
    if not lazy and cost is None:
        raise click.UsageError("give a cost raster COST, or --model MODEL --image IMAGE")
    if not lazy and (cache_dir or coverage or rescale is not None or no_resample or image_crs):
        raise click.UsageError("--cache, --coverage, --rescale, --no-resample and --image-crs work with "
                               "--model/--image only")
    if lazy and probs:
        raise click.UsageError("--probs goes with a cost raster COST; --model/--image classify their own")
    from geonav.pipeline.route import risk_points_path
    points_out = risk_points_path(output) if risk_points and risk_points > 0 else None
    refuse_overwrite({"output": output, "gpkg": gpkg, "coverage": coverage, "risk_points": points_out},
                     {"the cost raster": cost, "the model": model, "the image": image, "the points file": points,
                      "an exclusion zone file": list(exclude), "a safety zone file": list(safety),
                      "the profile": profile, "the probabilities": probs}, styled=("risk_points",))

    s = parse_xy(start, "start") if start is not None else None
    g = parse_xy(goal, "goal") if goal is not None else None
    v = [parse_xy(x, "via") for x in via]
    if lazy:
        from geonav.pipeline.lazy_route import route_from_image
        with progress("routing from imagery", unit="leg") as cb:
            summary = route_from_image(model, image, start=s, goal=g, via=v, crs=crs, points=points,
                                       order_field=order_field, exclude=exclude, safety=safety,
                                       zones_crs=zones_crs, margin_m=margin_m, profile=profile,
                                       connectivity=int(connectivity), mode=mode, block_px=block_px,
                                       cache_dir=cache_dir, device=device, precision=precision, image_crs=image_crs,
                                       out=output, gpkg=gpkg,
                                       coverage=coverage, progress=cb, rescale=rescale,
                                       resample=not no_resample, risk=risk, risk_points=risk_points)
        extra = [p for p in (summary.gpkg_path, summary.coverage_path, summary.risk_points_path) if p]
        render_route(summary, title=f"wrote {summary.out_path}" + "".join(f" and {p}" for p in extra))
        echo_precision(summary.precision, summary.precision_reason, precision)
        rep = summary.report()
        render_lazy_report(rep)
        return
    with progress("routing", unit="leg") as cb:
        summary = route_on_raster(cost, start=s, goal=g, via=v, crs=crs, points=points, order_field=order_field,
                                  exclude=exclude, safety=safety, zones_crs=zones_crs, margin_m=margin_m,
                                  profile=profile, connectivity=int(connectivity), out=output, gpkg=gpkg,
                                  allow_low_cost=allow_low_cost, progress=cb, probs=probs, risk=risk,
                                  risk_points=risk_points)
    extra = [p for p in (summary.gpkg_path, summary.risk_points_path) if p]
    render_route(summary, title=f"wrote {summary.out_path}" + "".join(f" and {p}" for p in extra))


def render_lazy_report(rep: dict) -> None:
    """Per-round table, the classified share and the time against classifying everything first."""
    rows = [[r["round"], r["leg"], r["blocks"], f"{r['classify_s']:.2f}", f"{r['search_s']:.2f}"] for r in rep["per_round"]]
    if len(rows) > 1:
        echo_table(["round", "leg", "blocks classified after it", "classify_s", "search_s"], rows,
                   title="search rounds (each round's route crossed these unclassified blocks; the last crosses none)")
    click.echo(f"classified {rep['classified_share']:.1%} of the image: {rep['blocks_classified']} of "
               f"{rep['blocks_total']} blocks of {rep['block_px']} px now, {rep['blocks_from_cache']} from the "
               f"cache, in {rep['seconds']:.1f} s ({rep['classify_s']:.1f} s classifying, {rep['search_s']:.1f} s "
               f"searching, {rep['rounds']} rounds)")
    if rep.get("classify_all_estimate_s"):
        est = rep["classify_all_estimate_s"]
        click.echo(f"classifying all {rep['blocks_total']} blocks at this run's rate ({rep['classify_s_per_block']:.3f} s "
                   f"per block) would take about {est:.1f} s before routing: this run took {rep['seconds'] / est:.2f}x that")
        if rep["seconds"] > est and rep["classified_share"] > 0.2:
            click.echo("note: classifying everything first would have been faster here: this route's search had to look "
                       "at much of the image; for routes that cross most of an image, run classify --cost once and "
                       "route on the cost raster (route --model pays off when the image is much larger than the "
                       "route's surroundings)")


def render_route(summary, *, title: str) -> None:
    from geonav_cli import units

    r = summary.route
    rows = [units.route_row(lg.index, lg.length_m, lg.cost, lg.time_s, lg.energy_kj, lg.share_low_confidence,
                            lg.share_high_cost) for lg in r.legs]
    rows.append(units.route_row("all", r.total("length_m"), r.total("cost"), r.total("time_s"), r.total("energy_kj"),
                                r.share("share_low_confidence"), r.share("share_high_cost")))
    echo_table(units.ROUTE_HEADERS, rows, title=title)
    click.echo(units.battery_line(r.total("energy_kj"), r.usable_kj, r.battery_kj, r.battery_ok))
    render_risk(summary)


def render_risk(summary) -> None:
    """The risk table: expected metres per class, hazard probabilities met, per leg and in all."""
    rep = getattr(summary, "risk", None)
    if rep is None:
        note = getattr(summary, "risk_note", "")
        if note:
            click.echo(f"no risk report: {note} (pass --probs PROBS.tif)")
        return
    classes = list(rep.route.expected_m)
    hz = rep.hazard_classes
    headers = ["leg"] + [f"{c}_m" for c in classes] + (["hazard_p_max", "m_p>=0.1", "m_p>=0.25", "m_p>=0.5"] if hz else []) \
        + ["low_conf"]
    rows = []
    for lr in list(rep.legs) + [rep.route]:
        row = ["all" if lr.leg == 0 else lr.leg] + [f"{lr.expected_m[c]:.1f}" for c in classes]
        if hz:
            row += [f"{lr.hazard_p_max:.3f}"] + [f"{lr.hazard_m[t]:.1f}" for t in (0.1, 0.25, 0.5)]
        rows.append(row + [f"{lr.share_low_confidence:.1%}"])
    title = ("risk: expected metres on each class" + (f"; hazard probability = that of {', '.join(hz)}" if hz else
                                                        "; no hazard classes (none in the profile, no positive weight)"))
    echo_table(headers, rows, title=title)
    for p in rep.points:
        click.echo(f"  risk point {p.rank}: {p.class_name} p = {p.probability:.2f} at {p.along_m:.0f} m along the "
                   f"route (leg {p.leg})")
