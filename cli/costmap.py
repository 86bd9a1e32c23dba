"""``lrnav-geo costmap``: recompute a cost GeoTIFF from a probability GeoTIFF (no CNN)."""
from __future__ import annotations

import click

from geonav_cli.options import echo_pricing, progress


@click.command(name="costmap")
@click.argument("probs", type=click.Path(dir_okay=False))
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML with [cost.weights] per class (default: each class's default weight by name, e.g. building 30, other -25; see docs/profiles.md).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Cost GeoTIFF to write (float32 cost per metre, NaN nodata), .qml and .png beside it.")
@click.option("--block", "block_px", type=int, default=512, show_default=True, help="Block side in pixels.")
@click.option("--compress", type=click.Choice(["zstd", "deflate"]), default="zstd", show_default=True,
              help="GeoTIFF compression (uint8 outputs with a predictor, float32 COGs without); deflate for readers with GDAL older than 2.3.")
@click.option("--no-quicklook", is_flag=True, help="Do not write the quicklook PNG.")
@click.option("--risk", type=float, default=None, metavar="LAMBDA",
              help="Risk-averse cost: expected cost + LAMBDA standard deviations of the cost (default: the "
                   "profile's [cost] risk, 0).")
def command(probs, profile, output, block_px, compress, no_quicklook, risk):
    """Recompute the cost of PROBS (written by 'lrnav-geo classify') with a mission profile.

    \b
      lrnav-geo costmap probs.tif --profile mission.toml -o cost.tif

    Class names come from the band descriptions; changing weights does not re-run the classifier.
    """
    from geonav.errors import ConfigError
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.costmap import recompute_cost

    refuse_overwrite({"output": output}, {"the probability GeoTIFF": probs, "the profile": profile}, styled=("output",))

    try:
        with progress("cost", unit="km²") as cb:
            res = recompute_cost(probs, output, profile, block_px=block_px, quicklook=not no_quicklook,
                                 compress=compress, level=1 if compress == "zstd" else 6, progress=cb, risk=risk)
    except ConfigError as exc:  # name the profile file in weight errors
        if profile and not str(exc).startswith(str(profile)):
            raise ConfigError(f"{profile}: {exc}", param=exc.param) from None
        raise
    lo, hi = res.cost_range
    click.echo(f"wrote {res.cost_path}: cost per metre {lo:.4g}..{hi:.4g} from classes "
               f"{', '.join(f'{n}={w:g}' for n, w in zip(res.class_names, res.weights))}, style {res.qml_path}"
               + (f", quicklook {res.quicklook_path}" if res.quicklook_path else ""))
    echo_pricing(res.risk, res.hazards, res.hazard_px, res.grid)
