"""``lrnav-geo estimate``: time and energy of a route per leg; does the battery suffice?"""
from __future__ import annotations

import click


@click.command(name="estimate")
@click.argument("route", type=click.Path(dir_okay=False))
@click.argument("cost", type=click.Path(dir_okay=False))
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML (speeds, energy per metre, battery, reserve); default: built-in.")
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the route again with these numbers in its properties.")
@click.option("--allow-low-cost", is_flag=True,
              help="Accept a cost raster whose values all lie in 0..1 below the profile's c_min.")
def command(route, cost, profile, output, allow_low_cost):
    """Time, energy per leg and in total for ROUTE (GeoJSON) over COST, and the battery verdict.

    \b
      lrnav-geo estimate route.geojson cost.tif --profile mission.toml

    Exit status 0 either way; the last line says whether the battery (minus the reserve) suffices.
    """
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.route import estimate_route
    from geonav_cli.route import render_route

    refuse_overwrite({"output": output}, {"the route": route, "the cost raster": cost, "the profile": profile})

    summary = estimate_route(route, cost, profile=profile, out=output, allow_low_cost=allow_low_cost)
    render_route(summary, title=f"mission estimate for {route} on {cost}" + (f" (wrote {output})" if output else ""))
