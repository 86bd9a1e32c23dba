"""``lrnav-geo classify``: probability (and cost) GeoTIFFs of an image, block by block."""
from __future__ import annotations

import click

from geonav_cli.options import (echo_precision, echo_pricing, format_resolution, no_resample_option, precision_option,
                                progress, rescale_option)


@click.command(name="classify")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("image", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Probability GeoTIFF to write: one band per class (band description = class name).")
@click.option("--cost", "cost_path", type=click.Path(dir_okay=False), default=None,
              help="Also write a cost GeoTIFF (cost per metre), with a .qml style and a .png quicklook beside it.")
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML with [cost.weights] per class (default: each class's default weight by name, e.g. building 30, other -25; see docs/profiles.md).")
@click.option("--mode", type=click.Choice(["dense", "fast"]), default="dense", show_default=True,
              help="dense: every pixel; fast: stride 4 on a 4x coarser grid, 16x less work.")
@click.option("--block", "block_px", type=int, default=512, show_default=True,
              help="Block side in output pixels (memory grows with it, not with the scene).")
@click.option("--dtype", type=click.Choice(["float32", "uint8"]), default="float32", show_default=True,
              help="Probabilities as float32, or uint8 0..254 with scale 1/254 (nodata 255).")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Block cache folder: finished blocks are reused by reruns and resumed runs.")
@click.option("--cache-limit-gb", type=float, default=4.0, show_default=True,
              help="Cache size limit; least recently used blocks are evicted beyond it.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=int, default=None, help="CPU threads: compute tiles run at once (default: all cores); the output does not depend on it.")
@click.option("--crs", "raster_crs", default=None, help="CRS to assume for an image with none (e.g. EPSG:32633).")
@click.option("--compress", type=click.Choice(["zstd", "deflate"]), default="zstd", show_default=True,
              help="GeoTIFF compression (uint8 outputs with a predictor, float32 COGs without); deflate for readers with GDAL older than 2.3.")
@click.option("--no-quicklook", is_flag=True, help="Do not write the cost quicklook PNG.")
@click.option("--risk", type=float, default=None, metavar="LAMBDA",
              help="Risk-averse cost (with --cost): expected cost + LAMBDA standard deviations of the cost "
                   "(default: the profile's [cost] risk, 0).")
@rescale_option()
@no_resample_option()
@precision_option()
def command(model, image, output, cost_path, profile, mode, block_px, dtype, cache_dir, cache_limit_gb,
            device, threads, raster_crs, compress, no_quicklook, risk, rescale, no_resample, precision):
    """Classify IMAGE with MODEL into a probability GeoTIFF (and a cost GeoTIFF).

    \b
      lrnav-geo classify model.lrnav ortho.tif -o probs.tif \\
          --cost cost.tif --profile mission.toml

    Pixels within 14 px of the image edge, or whose 29x29 window touches nodata, are nodata. Outputs
    are tiled, compressed Cloud-Optimized GeoTIFFs with overviews, written atomically.

    Any of uint8, uint16, int16 and float32 images is read; its values must fit the model's training
    range (else --rescale). An image at another GSD than the model's is resampled to the model's GSD
    (through GDAL) and the outputs are on that grid (same top-left corner), unless --no-resample.
    """
    from geonav import load_model
    from geonav.errors import ConfigError
    from geonav.pipeline.outputs import refuse_overwrite
    from geonav.pipeline.classify import classify_image, set_cpu_threads

    refuse_overwrite({"output": output, "cost_path": cost_path},
                     {"the model": model, "the input image": image, "the profile": profile}, styled=("cost_path",))

    set_cpu_threads(threads)
    if profile and not cost_path:
        click.echo("warning: --profile is used only with --cost; no cost GeoTIFF will be written "
                   "(add --cost cost.tif)", err=True)
    bundle = load_model(model)
    try:
        with progress(f"classify ({mode})", unit="km²") as cb:
            res = classify_image(bundle, image, output, mode=mode, block_px=block_px, dtype=dtype,
                                 cost_path=cost_path, cost_profile=profile, cache_dir=cache_dir,
                                 cache_limit_bytes=int(cache_limit_gb * 1024 ** 3), device=device,
                                 crs=raster_crs, quicklook=not no_quicklook, progress=cb,
                                 compress=compress, level=1 if compress == "zstd" else 6, precision=precision,
                                 rescale=rescale, resample=not no_resample, risk=risk)
    except ConfigError as exc:  # name the profile file in weight errors
        if profile and not str(exc).startswith(str(profile)):
            raise ConfigError(f"{profile}: {exc}", param=exc.param) from None
        raise
    echo_precision(res.precision, res.precision_reason, precision)
    g = res.grid
    epsg = g.crs.to_epsg()
    rate = res.area_km2 / res.seconds if res.seconds > 0 else float("nan")
    click.echo(f"wrote {res.probs_path}: {g.width}x{g.height} px, {format_resolution(g)}, "
               f"{'EPSG:%d' % epsg if epsg else g.crs.name}, {dtype} probabilities of {', '.join(res.class_names)}")
    if res.cost_path:
        lo, hi = res.cost_range
        click.echo(f"wrote {res.cost_path}: cost per metre {lo:.4g}..{hi:.4g}, style {res.qml_path}"
                   + (f", quicklook {res.quicklook_path}" if res.quicklook_path else ""))
        echo_pricing(res.risk, res.hazards, res.hazard_px, res.grid)
    click.echo(f"{res.area_km2:.4f} km² in {res.seconds:.1f} s ({rate:.3g} km²/s); blocks: {res.n_blocks}, "
               f"computed {res.computed_blocks}, from cache {res.cached_blocks}"
               + (f", corrupt cache entries recomputed {res.corrupt_blocks}" if res.corrupt_blocks else ""))
