"""``lrnav-geo export nav2 | gpx | kml``: a cost map and a route for a robot (ROS 2 Nav2), a handheld GPS
(GPX) and Google Earth (KML)."""
from __future__ import annotations

import click

from geonav_cli.options import as_options, progress


@click.group(name="export", context_settings={"help_option_names": ["-h", "--help"]})
def command() -> None:
    """Export a cost map and a route: nav2 (ROS 2 map, keepout mask, waypoints), gpx, kml.

    \b
      lrnav-geo export nav2 cost.tif --route route.geojson --exclude pond.geojson -o nav2/
      lrnav-geo export gpx route.geojson -o route.gpx
      lrnav-geo export kml route.geojson --zones pond.geojson --cost cost.tif -o plan.kmz

    The rules (cost to occupancy, the map frame, yaw): docs/guide-export.md.
    """


def _notes(notes) -> None:
    for n in notes:
        click.echo(f"note: {as_options(n)}")


@command.command(name="nav2", short_help="ROS 2 Nav2 map, keepout mask and waypoint poses of a cost raster.")
@click.argument("cost", type=click.Path(dir_okay=False))
@click.option("--route", type=click.Path(dir_okay=False), default=None,
              help="Route GeoJSON (lrnav-geo route): its waypoints and path as poses in waypoints.yaml.")
@click.option("--exclude", multiple=True, type=click.Path(dir_okay=False),
              help="Exclusion zones, any vector format and CRS (repeatable): occupied, and in keepout.pgm.")
@click.option("--safety", multiple=True, type=click.Path(dir_okay=False),
              help="Safety zones (repeatable): their outside is occupied, and in keepout.pgm.")
@click.option("--zones-crs", default=None, help="CRS to assume for zone files without one.")
@click.option("--mode", type=click.Choice(["trinary", "scale"]), default="trinary", show_default=True,
              help="trinary: free / occupied / unknown (map.pgm); scale: graded occupancy 0..98 between "
                   "--free-cost and --occupied-cost (map.png, transparent = unknown).")
@click.option("--free-cost", type=float, default=None,
              help="Cost per metre below which a cell is free (default: trinary, the occupied cost; scale, the "
                   "cheapest cost of the profile's weights).")
@click.option("--occupied-cost", type=float, default=None,
              help="Cost per metre from which a cell is occupied (default: the profile's high_cost_per_m, 45).")
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML (its high_cost_per_m and weights give the default costs).")
@click.option("--map-crs", "crs", default=None,
              help="Map frame CRS: auto (default: the cost raster's own if projected in metres, else the UTM zone "
                   "of its centre), utm, or a projected CRS in metres (e.g. EPSG:32619).")
@click.option("--crs", "old_crs", default=None, hidden=True, help="Deprecated spelling of --map-crs.")
@click.option("--resolution-m", type=float, default=None,
              help="Cell size in metres (default: the cost raster's; coarser cells take the most severe pixel).")
@click.option("--spacing-m", type=float, default=5.0, show_default=True,
              help="Distance between the path's poses along the route, metres.")
@click.option("--max-cells", type=int, default=100_000_000, show_default=True,
              help="Refuse larger maps (Nav2 loads the whole map into memory).")
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False),
              help="Folder for map.yaml, map.pgm, keepout.*, waypoints.yaml, frame.json (created if missing).")
def nav2(cost, route, exclude, safety, zones_crs, mode, free_cost, occupied_cost, profile, crs, old_crs, resolution_m,
         spacing_m, max_cells, outdir):
    """A ROS 2 Nav2 map of COST (cost per metre): map.yaml + map.pgm, keepout mask, waypoint poses.

    \b
      lrnav-geo export nav2 cost.tif --route route.geojson --exclude pond.geojson \\
          --profile mission.toml -o nav2/

    Cells cheaper than --free-cost are free, those from --occupied-cost on occupied, nodata unknown;
    exclusion zones and the outside of safety zones are occupied. The map is in a local metric frame
    whose origin (its lower-left corner) frame.json gives in the frame's CRS.
    """
    from geonav.pipeline.export import check_nav2_outputs, export_nav2
    from geonav_cli.options import renamed, use_flags

    use_flags({"crs": "--map-crs"})
    crs = renamed(crs, old_crs, "--crs", "--map-crs", why="the CRS of the map written; --crs names an input "
                                                           "image's CRS in the other commands") or "auto"
    check_nav2_outputs(outdir, {"the cost raster": cost, "the route": route, "an exclusion zone file": list(exclude),
                                "a safety zone file": list(safety), "the profile": profile}, mode=mode)
    with progress("nav2 map", unit="row") as cb:
        res = export_nav2(cost, outdir, route=route, exclude=exclude, safety=safety, zones_crs=zones_crs, mode=mode,
                          free_cost=free_cost, occupied_cost=occupied_cost, profile=profile, crs=crs,
                          resolution_m=resolution_m, spacing_m=spacing_m, max_cells=max_cells, progress=cb)
    f, c = res.frame, res.counts
    total = max(1, sum(c.values()))
    image = res.files["map_image"].rsplit("/", 1)[-1]
    epsg = f.crs.to_epsg()
    crs_text = f"EPSG:{epsg}" if epsg else f.crs.name
    click.echo(f"wrote {res.outdir}: map.yaml + {image}, {f.width} x {f.height} cells of {f.resolution_m:g} m "
               f"({f.width * f.height / 1e6:.2f} million), {res.rule.mode}, frame {crs_text} ({res.crs_reason}"
               f"{', resampled' if res.resampled else ', no resampling'})")
    shares = [f"free {c['free'] / total:.1%}", f"occupied {c['occupied'] / total:.1%}",
              f"unknown {c['unknown'] / total:.1%}"] + ([f"graded {c['graded'] / total:.1%}"] if c["graded"] else [])
    click.echo(f"  cells: {', '.join(shares)}; {res.rule.describe()}")
    if "keepout_yaml" in res.files:
        click.echo("  keepout.yaml + keepout.pgm: keepout filter mask of the zones, same grid")
    if "waypoints" in res.files:
        rv = res.route_vertices
        where = "free cells" if res.rule.mode == "trinary" else "free or graded cells"
        ok = rv.get("free", 0) + (rv.get("graded", 0) if res.rule.mode == "scale" else 0)
        click.echo(f"  waypoints.yaml: {res.n_waypoints} waypoints and {res.n_poses} poses every {spacing_m:g} m; "
                   f"route vertices on {where}: {ok} of {sum(rv.values())}")
    d = f.as_dict()
    click.echo(f"  frame.json: map origin (0, 0) = ({f.origin_x:.3f}, {f.origin_y:.3f}) m in {crs_text} "
               f"= lon {d['origin_lon']:.7f}, lat {d['origin_lat']:.7f}; grid convergence "
               f"{round(d['grid_convergence_deg'], 3) + 0.0:.3f}°")
    _notes(res.notes)


@command.command(name="gpx", short_help="A route and its waypoints as GPX for a handheld GPS.")
@click.argument("route", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="GPX file to write.")
def gpx(route, output):
    """ROUTE (GeoJSON) as GPX 1.1 for a handheld GPS: the waypoints and the route, lengths in the descriptions.

    \b
      lrnav-geo export gpx route.geojson -o route.gpx
    """
    from geonav.pipeline.export import export_gpx
    from geonav.pipeline.outputs import refuse_overwrite

    refuse_overwrite({"output": output}, {"the route": route})
    res = export_gpx(route, output)
    legs = ", ".join(f"leg {k + 1} {v:.1f} m" for k, v in enumerate(res.leg_lengths_m))
    click.echo(f"wrote {res.out_path}: {len(res.waypoints)} waypoints ({', '.join(res.waypoints)}) and a route of "
               f"{res.n_points} points, {res.length_m:.1f} m ({legs}); no elevation")


@command.command(name="kml", short_help="Route, zones and a cost overlay as KML/KMZ for Google Earth.")
@click.argument("route", type=click.Path(dir_okay=False))
@click.option("--zones", multiple=True, type=click.Path(dir_okay=False),
              help="Exclusion zones to draw (any vector format and CRS; repeatable).")
@click.option("--safety", multiple=True, type=click.Path(dir_okay=False), help="Safety zones to draw (repeatable).")
@click.option("--zones-crs", default=None, help="CRS to assume for zone files without one.")
@click.option("--cost", type=click.Path(dir_okay=False), default=None,
              help="Cost raster to lay under the plan as a ground overlay (black cheap .. white expensive).")
@click.option("--overlay-px", type=int, default=2048, show_default=True,
              help="Longest side of the overlay image, pixels.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="plan.kml (overlay image plan.cost.png beside it) or plan.kmz (one file).")
def kml(route, zones, safety, zones_crs, cost, overlay_px, output):
    """ROUTE, its waypoints, zones and the cost map as KML/KMZ for Google Earth.

    \b
      lrnav-geo export kml route.geojson --zones pond.geojson --cost cost.tif -o plan.kmz
    """
    import os

    from geonav.pipeline.export import export_kml
    from geonav.pipeline.outputs import refuse_overwrite

    outs = [output]
    if cost is not None and not output.lower().endswith(".kmz"):
        stem = os.path.splitext(output)[0]
        outs.append(stem + ".cost.png")
    refuse_overwrite({"output": outs}, {"the route": route, "an exclusion zone file": list(zones),
                                        "a safety zone file": list(safety), "the cost raster": cost})
    res = export_kml(route, output, zones=zones, safety=safety, zones_crs=zones_crs, cost=cost, overlay_px=overlay_px)
    extra = [p for p in res.files[1:]]
    click.echo(f"wrote {res.out_path}" + (f" and {', '.join(extra)}" if extra else "")
               + f": route {res.length_m:.1f} m, {len(res.waypoints)} waypoints, {res.n_zones} zone polygon(s)"
               + (", cost overlay" if res.overlay else ""))
