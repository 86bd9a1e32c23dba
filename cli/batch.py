"""``lrnav-geo batch``: many tiles on dask.distributed into seamless per-tile COGs, VRT mosaics and a manifest."""
from __future__ import annotations

import json

import click

from geonav_cli.options import no_resample_option, precision_option, progress, rescale_option


@click.command(name="batch")
@click.argument("model", type=click.Path(dir_okay=False))
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False),
              help="Output folder: tiles/, probs.vrt, cost.vrt, cost.qml, cost.png, manifest.jsonl.")
@click.option("--profile", type=click.Path(dir_okay=False), default=None,
              help="Mission profile TOML with [cost.weights] per class (default: each class's default weight by name, e.g. building 30, other -25; see docs/profiles.md).")
@click.option("--mode", type=click.Choice(["dense", "fast"]), default="dense", show_default=True,
              help="dense: every pixel; fast: stride 4 on a 4x coarser grid, 16x less work.")
@click.option("--dtype", type=click.Choice(["float32", "uint8"]), default="float32", show_default=True,
              help="Probabilities as float32, or uint8 0..254 with scale 1/254 (nodata 255).")
@click.option("--block", "block_px", type=int, default=512, show_default=True,
              help="Block side in output pixels inside each tile (memory per worker grows with it).")
@click.option("--device", type=click.Choice(["cpu", "cuda", "auto"]), default="cpu", show_default=True)
@click.option("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core).")
@click.option("--threads-per-worker", type=int, default=None, help="Tasks per worker process (default 1).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Use a running Dask cluster (dask scheduler / dask worker) instead of a LocalCluster.")
@click.option("--tls-ca-file", default=None, type=click.Path(dir_okay=False), help="CA certificate (PEM) for tls://.")
@click.option("--tls-cert", default=None, type=click.Path(dir_okay=False), help="Client certificate (PEM) for tls://.")
@click.option("--tls-key", default=None, type=click.Path(dir_okay=False), help="Client private key (PEM) for tls://.")
@click.option("--dashboard", is_flag=True, help="Start the LocalCluster's dashboard on 127.0.0.1:8787.")
@click.option("--dry-run", is_flag=True, help="Show the tiles to do and to skip, km² and a time estimate; write nothing.")
@click.option("--retry-failed", is_flag=True, help="Redo the tiles an earlier run recorded as failed.")
@click.option("--costmap-only", is_flag=True, help="Recompute only the cost tiles from the probability tiles (no CNN).")
@click.option("--log-json", type=click.Path(dir_okay=False), default=None,
              help="Write JSON-lines events (plan, cluster, each tile, done) to this file.")
@click.option("--no-quicklook", is_flag=True, help="Do not write the mosaic's cost.png quicklook.")
@click.option("--overview-cog", is_flag=True,
              help="Also write probs.overview.tif and cost.overview.tif: COGs of the whole mosaic at a coarser "
                   "resolution, used by the VRTs (and QGIS) when zoomed out.")
@click.option("--connect-timeout", type=float, default=20.0, show_default=True, metavar="SECONDS",
              help="How long --scheduler has to answer before the run is refused.")
@rescale_option()
@no_resample_option()
@precision_option()
def command(model, inputs, outdir, profile, mode, dtype, block_px, device, workers, threads_per_worker,
            scheduler, tls_ca_file, tls_cert, tls_key, dashboard, dry_run, retry_failed, costmap_only,
            log_json, no_quicklook, overview_cog, connect_timeout, rescale, no_resample, precision):
    """Classify the GeoTIFF tiles INPUT... with MODEL into OUTDIR, on Dask.

    INPUT: GeoTIFF files, folders, quoted globs ('tiles/**/*.tif'), @list.txt, or a GDAL VRT
    (a VRT of one source is a tile; of several, a mosaic).

    \b
      lrnav-geo batch model.lrnav 'ortho/*.tif' -o out --profile mission.toml
      lrnav-geo route out/cost.vrt --start X,Y --goal X,Y -o route.geojson

    Tiles on one grid form one seamless mosaic: each tile's halo is read from its neighbours, so the
    tiles equal a classification of the merged image. A rerun skips finished tiles (manifest.jsonl);
    tiles.gpkg indexes the tiles (footprint, status, seconds, error). One run at a time per OUTDIR.
    Up to 4 tiles run in this process; more run on a Dask LocalCluster (or --scheduler).

    Any of uint8, uint16, int16 and float32 tiles is read; the values of each mosaic must fit the
    model's training range (else --rescale), checked once per mosaic. A mosaic at another GSD than
    the model's is resampled to the model's GSD (through GDAL) and its output tiles are on that grid
    (same top-left corner), unless --no-resample.
    """
    from geonav import load_profile
    from geonav.errors import ConfigError, InputError
    from geonav.pipeline.batch import run_batch

    for opt, v in (("--workers", workers), ("--threads-per-worker", threads_per_worker), ("--block", block_px)):
        if v is not None and v < 1:
            raise InputError(f"{opt} {v} must be >= 1")
    if not connect_timeout > 0:
        raise InputError(f"--connect-timeout {connect_timeout:g} must be a positive number of seconds")
    if scheduler and (workers or threads_per_worker):
        click.echo("warning: --workers/--threads-per-worker size a LocalCluster; with --scheduler the cluster's "
                   "own workers are used", err=True)
    tls = None
    if any((tls_ca_file, tls_cert, tls_key)):
        if not all((tls_ca_file, tls_cert, tls_key)):
            raise InputError("TLS needs all three of --tls-ca-file, --tls-cert and --tls-key")
        tls = (tls_ca_file, tls_cert, tls_key)
    if scheduler and scheduler.startswith("tls://") and tls is None:
        raise InputError(f"--scheduler {scheduler} uses TLS; add --tls-ca-file, --tls-cert and --tls-key")
    cost_profile = load_profile(profile).cost
    log_file = open(log_json, "a", encoding="utf-8") if log_json else None

    def on_event(ev: dict) -> None:
        if log_file is not None:
            import time
            log_file.write(json.dumps({"time": round(time.time(), 3), **ev}, default=str) + "\n")
            log_file.flush()

    try:
        with progress(f"batch ({mode})", unit="km²") as cb:
            res = run_batch(model, list(inputs), outdir, profile=cost_profile, mode=mode, dtype=dtype,
                            block_px=block_px, device=device, workers=workers, threads_per_worker=threads_per_worker,
                            scheduler=scheduler, tls=tls, dry_run=dry_run, retry_failed=retry_failed,
                            costmap_only=costmap_only, quicklook=not no_quicklook, dashboard=dashboard,
                            precision=precision, rescale=rescale, resample=not no_resample,
                            overview_cog=overview_cog, connect_timeout=connect_timeout,
                            progress=None if dry_run else cb, on_event=on_event)
    except ConfigError as exc:
        if profile and not str(exc).startswith(str(profile)):
            raise ConfigError(f"{profile}: {exc}") from None
        raise
    finally:
        if log_file is not None:
            log_file.close()
    from geonav_cli.options import as_options
    for g in res.groups[:20]:
        click.echo(f"group {g}")
    if len(res.groups) > 20:
        click.echo(f"... and {len(res.groups) - 20} more groups")
    for note in res.notes:
        click.echo(f"note: {as_options(note)}", err=True)
    if dry_run:
        km2 = res.area_to_do_km2
        failed = (f", {len(res.kept_failed)} recorded as failed (--retry-failed redoes them)"
                  if res.kept_failed else "")
        where = "in this process" if res.in_process else ("on the cluster" if scheduler else "on a Dask LocalCluster")
        import math
        rests = (f"{res.estimate_s_per_km2:,.3g} s/km² in {mode} mode at {res.precision} on {res.estimate_machine}, "
                 f"from {res.estimate_basis}" if math.isfinite(res.estimate_s_per_km2) else
                 f"from {res.estimate_basis}")
        click.echo(f"dry run: {len(res.to_do)} tile(s) to classify, {len(res.cost_only)} to re-cost, "
                   f"{len(res.skipped)} to skip (done){failed}; {km2:.3f} of {res.area_km2:.3f} km² to do {where}; "
                   f"estimated {_duration(res.estimate_s)} ({rests}; planning took {res.plan_seconds:.1f} s)")
        for name in res.to_do[:20]:
            click.echo(f"  to do: {name}")
        if len(res.to_do) > 20:
            click.echo(f"  ... and {len(res.to_do) - 20} more")
        return
    rate = res.area_to_do_km2 / res.seconds if res.seconds > 0 else float("nan")
    if res.workers:
        where = f"{res.workers} worker(s) x {res.threads // max(res.workers, 1)} thread(s) at {res.scheduler}"
        if res.ran_in_process:
            where += f" ({res.ran_in_process} tile(s) in this process while the workers started)"
    elif res.in_process and (res.done or res.failed):
        where = "in this process"
    else:
        where = "no cluster needed"
    lost = f", {res.lost_workers} worker(s) lost and their tiles rerun" if res.lost_workers else ""
    click.echo(f"{len(res.done)} tile(s) done, {len(res.skipped)} skipped (already done), {len(res.failed)} failed"
               f"{lost}; {res.area_to_do_km2:.3f} km² in {res.seconds:.1f} s ({rate:.3g} km²/s); {where}")
    for path in res.outputs:
        click.echo(f"wrote {path}")
    failures = res.failed + res.kept_failed
    if failures:
        for name, err in failures[:20]:
            click.echo(f"failed: {name}: {as_options(err)}", err=True)
        if len(failures) > 20:
            click.echo(f"... and {len(failures) - 20} more failed tiles (see {outdir}/manifest.jsonl)", err=True)
        hint = "fix them and rerun" + (" with --retry-failed" if res.kept_failed else "")
        click.echo(f"error: {len(failures)} of {res.n_tiles} tile(s) failed; the others are done; {hint}", err=True)
        raise SystemExit(1)


def _duration(s: float) -> str:
    """Seconds under 2 min, then minutes and hours with one decimal (whole minutes would round an
    estimate of 2.6 min to 3, off by 16 % before it is wrong at all)."""
    if s < 10:
        return f"{s:.1f} s"
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"
