"""``batch``: classify many GeoTIFF tiles (in this process or on dask.distributed) into seamless per-tile
COGs, VRT mosaics, a tile index and a manifest.

The client (this module) plans the groups and tiles (:mod:`geonav.pipeline.batch_plan`), decides from the
manifest which tiles are already done, and runs one :class:`~geonav.pipeline.batch_tiles.TileJob` per
tile (:mod:`geonav.pipeline.batch_run`): in this process for a small run, else on a ``LocalCluster`` it
starts while it plans (worker processes on 127.0.0.1 only, no dashboard; its first tiles run here
while the workers import torch) or on a running cluster named by its scheduler address. Workers write
``OUTDIR/tiles/<name>.probs.tif`` and ``.cost.tif`` atomically; the client appends each finished tile's
record to ``OUTDIR/manifest.jsonl`` as it arrives, then writes ``probs.vrt``, ``cost.vrt``, ``cost.qml``,
the quicklook ``cost.png``, the tile index ``tiles.gpkg`` and, on request, COG overviews of the
mosaics (``probs.overview.tif``, ``cost.overview.tif``, listed in the VRTs as their overviews).

One run at a time writes an output folder (``OUTDIR/.batch/lock``, :mod:`geonav.io.lock`).

Resume: a tile is skipped when its newest record is ``ok`` and records the same inputs fingerprint
(its own file and the neighbours under its halo, its place on the output grid), model, mode, dtype and
profile, and both outputs are present as recorded (size and modification time, else SHA-256). A tile
whose probabilities match but whose profile changed gets only its cost recomputed (no CNN). A failed
tile is retried only with ``retry_failed`` or when its inputs changed. Faults: a worker lost mid-tile
(Dask reruns the tile elsewhere; the record names the lost worker), a tile that runs its worker out
of memory (recorded as failed with that reason), a full disk (the run stops, finished tiles are kept)
and a lost scheduler (the run stops; a rerun resumes) are each tested (tests/test_batch_faults.py).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Callable

from geonav.config import CostProfile
from geonav.errors import InputError, OutputError
from geonav.io.headers import RasterHeader
from geonav.io.manifest import (FingerprintCache, ManifestWriter, RealPaths, expand_inputs, file_sha256,
                                output_matches, prepare_outdir, read_manifest, remove_stale_temporaries,
                                scratch_folder)
from geonav.pipeline.batch_plan import TileGroup, gc_paused, plan_groups, tile_order, write_group_mosaic
from geonav.pipeline.batch_tiles import TileJob

log = logging.getLogger(__name__)

__all__ = ["BatchResult", "run_batch", "profile_fingerprint", "default_cluster_size", "DEFAULT_S_PER_MPX_CORE",
           "IN_PROCESS_MAX_TILES"]

MANIFEST = "manifest.jsonl"
TILE_INDEX = "tiles.gpkg"
#: seconds of one core per million input pixels, per mode, for the dry-run estimate when the manifest
#: holds no finished tile of the mode yet and no tile can be timed here (benchmarks/bench_batch.py on
#: the 2-core machine, see docs/benchmarks.md; a GPU or a quieter machine is faster)
DEFAULT_S_PER_MPX_CORE = {"dense": 68.0, "fast": 4.1}
#: the dry-run estimate's fixed parts (seconds, measured at 16 tiles on the 2-core machine): spawning a
#: LocalCluster's workers, closing it at the end, and writing the mosaics, quicklook and index
_CLUSTER_START_S, _CLUSTER_CLOSE_S, _OUTPUTS_S = 2.0, 2.0, 0.5
#: runs of at most this many tiles (and no ``workers`` or ``scheduler``) run in this process: starting
#: worker processes would take longer than the tiles (docs/benchmarks.md, batch)
IN_PROCESS_MAX_TILES = 4
#: a group of more tiles has its value range and statistics taken from this many tiles spread over it
SAMPLE_TILES = 64

Progress = Callable[[float, float], None]
Events = Callable[[dict], None]


@dataclass
class BatchResult:
    """What a batch did (or, with ``dry_run``, would do)."""

    outdir: str
    groups: list[str]
    n_tiles: int
    to_do: list[str] = field(default_factory=list)
    cost_only: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    done: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    kept_failed: list[tuple[str, str]] = field(default_factory=list)
    area_km2: float = 0.0
    area_to_do_km2: float = 0.0
    estimate_s: float = 0.0
    #: what the estimate rests on: how the rate was found, the rate (seconds per km² of output on this
    #: machine, all its cores), and the machine, mode and precision it was found for
    estimate_basis: str = ""
    estimate_s_per_km2: float = math.nan
    estimate_machine: str = ""
    #: the arithmetic the tiles run in (``fp32``, ``bf16``; ``auto`` resolved)
    precision: str = ""
    seconds: float = 0.0
    plan_seconds: float = 0.0
    workers: int = 0
    threads: int = 0
    scheduler: str = ""
    in_process: bool = False
    ran_in_process: int = 0
    lost_workers: int = 0
    outputs: list[str] = field(default_factory=list)
    dry_run: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed and not self.kept_failed


def profile_fingerprint(profile: CostProfile) -> str:
    doc = {"weights": {k: float(v) for k, v in sorted(profile.weights.items())},
           "c_unknown": float(profile.c_unknown), "c_min": float(profile.c_min)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _cores() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def default_cluster_size(n_tiles: int, *, workers: int | None = None, threads_per_worker: int | None = None,
                         cores: int | None = None) -> tuple[int, int, int]:
    """``(workers, threads per worker, torch threads per task)`` for a LocalCluster on this machine.

    One single-threaded worker process per core (tiles are independent; processes avoid the GIL and
    torch's shared thread pool), never more workers than tiles; the cores left over when there are
    fewer tiles than cores go to torch inside each task, so that workers x threads x torch threads
    never exceeds the cores.
    """
    cores = max(1, cores if cores is not None else _cores())
    t = threads_per_worker or 1
    w = workers or max(1, min(cores // t, max(1, n_tiles)))
    torch_threads = max(1, cores // (w * t))
    return w, t, torch_threads


def run_batch(model_path: str | os.PathLike, inputs: list[str], outdir: str | os.PathLike, *,
              profile: CostProfile, mode: str = "dense", dtype: str = "float32", block_px: int = 512,
              device: str = "cpu", tile_px: int | None = None, workers: int | None = None,
              threads_per_worker: int | None = None, scheduler: str | None = None,
              tls: tuple[str, str, str] | None = None, connect_timeout: float = 20.0,
              dry_run: bool = False, retry_failed: bool = False, costmap_only: bool = False,
              quicklook: bool = True, dashboard: bool = False, precision: str = "fp32",
              rescale: str | float | None = None, resample: bool = True, overview_cog: bool = False,
              in_process: bool | None = None,
              progress: Progress | None = None, on_event: Events | None = None) -> BatchResult:
    """Classify every tile of ``inputs`` into ``outdir`` (see the module docstring).

    Parameters
    ----------
    model_path : path-like
        The model file; every worker loads it itself (it must be readable at this path on the workers).
    inputs : list of str
        Files, folders, glob patterns, ``@list.txt`` or VRTs (:func:`geonav.io.manifest.expand_inputs`).
    outdir : path-like
        Output folder (created); holds ``tiles/``, the VRTs, ``cost.qml``, ``cost.png``, ``tiles.gpkg``,
        ``manifest.jsonl``.
    profile : CostProfile
        Mission weights for the cost tiles.
    mode, dtype, block_px, device, tile_px, precision
        As :func:`geonav.pipeline.classify.classify_image`; ``precision="auto"`` is resolved here, on the
        client's device, and recorded, so that every tile of the batch runs the same arithmetic.
    workers, threads_per_worker : int, optional
        LocalCluster size (default :func:`default_cluster_size`); ignored with ``scheduler``. Giving
        ``workers`` asks for a LocalCluster even for a small run.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:port`` or ``tls://host:port``).
    tls : (ca_file, cert_file, key_file), optional
        PEM files for a ``tls://`` scheduler (Dask's ``Security``; encryption required).
    connect_timeout : float
        Seconds the scheduler has to answer (nothing is written before it has).
    dry_run : bool
        Plan only: what would be done and skipped, km², estimated time; writes nothing.
    retry_failed : bool
        Redo tiles recorded as failed (otherwise they are reported again and kept).
    costmap_only : bool
        Only recompute the cost tiles from existing probability tiles with ``profile`` (no CNN).
    rescale : None, "auto", float or "LO,HI"
        Map the tiles' values linearly into the model's training range, as
        :func:`geonav.pipeline.classify.classify_image` does an image's. The value range (and ``auto``,
        and a per-image model's band statistics) is decided once per group, on the VRT of all its
        tiles (of :data:`SAMPLE_TILES` tiles spread over a larger group), so every tile of one mosaic gets
        the same normalisation and seams stay seamless.
    resample : bool
        A model that records its GSD gets every group at that GSD: a group whose GSD differs by more
        than 2 % is read through a GDAL warped VRT of its mosaic at the model's GSD (as ``classify``
        resamples one image: ``average`` when pixels grow, ``bilinear`` when they shrink), on a grid
        aligned with the mosaic's top-left corner; its output tiles and mosaics are on that grid, each
        tile owning the part of it under its footprint. ``False`` refuses such a group instead.
    overview_cog : bool
        Also write ``probs.overview.tif`` and ``cost.overview.tif``: COGs of the whole mosaic at a
        coarser resolution (about one 256-px block per tile), listed in the VRTs as their overviews.
    in_process : bool, optional
        Run the tiles in this process (True), on a cluster (False), or decide (None: in this process
        for at most :data:`IN_PROCESS_MAX_TILES` tiles without ``workers`` or ``scheduler``).
    progress : callable(done_km2, total_km2), optional
    on_event : callable(dict), optional
        JSON-serialisable events: ``plan``, ``cluster``, ``tile``, ``done``.

    Returns
    -------
    BatchResult
        ``failed`` lists tiles that failed in this run (the CLI exits 1 when it is not empty).

    Raises
    ------
    InputError, MissingCRS, ModelFileError
        Inputs that match nothing, mixed band counts, a tile without CRS, an output folder that is a
        file or holds another model's batch, ``costmap_only`` without probability tiles, tiles at
        another GSD than the model's with ``resample=False`` (nothing is written).
    LockHeld
        Another batch run is writing ``outdir`` (nothing is changed).
    ValueRangeError
        A group's values do not fit the model's training range and ``rescale`` does not map them
        (nothing is written).
    ClusterError
        The scheduler does not answer within ``connect_timeout`` (nothing is written), or was lost
        mid-run (:class:`~geonav.pipeline.batch_run.SchedulerLost`: the finished tiles are kept and
        recorded; a rerun resumes).
    OutputError
        The output folder's disk is full (the finished tiles are kept and recorded; free some space
        and rerun), or it is not writable.
    """
    t0 = time.perf_counter()
    emit = on_event or (lambda e: None)
    if dtype not in ("float32", "uint8"):
        raise InputError(f"`dtype` {dtype!r} is unknown; use float32 or uint8", param="dtype")
    if not (connect_timeout > 0):
        raise InputError(f"`connect_timeout` {connect_timeout!r} must be a positive number of seconds",
                         param="connect_timeout")
    outdir = os.path.abspath(os.fspath(outdir))
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise InputError(f"output folder {outdir} is a file; choose a folder name for `outdir`", param="outdir")
    model_path = os.path.abspath(os.fspath(model_path))
    paths = expand_inputs(inputs)
    t_load = time.perf_counter()
    from geonav.ml.bundle import load_model
    from geonav.ml.dense import bundle_fingerprint
    from geonav.pipeline.classify import model_geometry
    from geonav.ml.device import resolve_device
    from geonav.ml.precision import resolve_precision
    bundle = load_model(model_path)
    t_load = time.perf_counter() - t_load
    model_sha = file_sha256(model_path)
    model_fp = bundle_fingerprint(bundle)
    names = tuple(bundle.class_names)
    profile = profile.resolved_for(names, source=f"the model ({', '.join(names)})")
    prof_fp = profile_fingerprint(profile)
    precision = resolve_precision(precision, resolve_device(device)).name

    lock = None
    cluster = None
    local = None
    planning = contextlib.ExitStack()  # the garbage collector paused while the plan is made (gc_paused)
    try:
        planning.enter_context(gc_paused())
        if not dry_run and os.path.isdir(os.path.join(outdir, ".batch")):  # an existing batch: refuse a 2nd writer now
            lock = _lock(outdir)
        runs: list[dict] = []
        old_header, records = (read_manifest(os.path.join(outdir, MANIFEST), runs=runs) if os.path.isdir(outdir)
                               else (None, {}))
        if tile_px is None:  # a resumed batch keeps the tile it was started with (the default may have changed)
            old_tile = old_header.get("tile_px") if old_header is not None else None
            tile_px = int(old_tile) if isinstance(old_tile, int) else None
        geometry = model_geometry(bundle, mode, tile_px, precision)
        tile_px = geometry.tile_px
        header = {"kind": "batch", "version": 1, "model": model_fp, "model_file": os.path.basename(model_path),
                  "mode": mode, "dtype": dtype, "tile_px": tile_px, "device": device, "precision": precision}
        if old_header is not None:
            for k in ("model", "mode", "dtype", "tile_px", "precision"):
                if old_header.get(k, "fp32" if k == "precision" else None) != header[k]:
                    what = "another model" if k == "model" else f"{k} {old_header.get(k)} (this run: {header[k]})"
                    raise InputError(f"{outdir} holds a batch of {what} ({os.path.join(outdir, MANIFEST)}); nothing "
                                     f"was changed: use another output folder (`outdir`), or delete that folder to "
                                     f"start over", param="outdir")
        if costmap_only and not records:
            raise InputError(f"{outdir} holds no batch to recompute costs for (no {MANIFEST}); run lrnav-geo batch "
                             f"without `costmap_only` first", param="costmap_only")

        # --- the cluster starts while we plan -----------------------------------------------------------
        small = len(paths) <= IN_PROCESS_MAX_TILES and not any(p.lower().endswith(".vrt") for p in paths)
        auto_local = scheduler is None and workers is None and small
        go_local = in_process if in_process is not None else auto_local
        if scheduler is not None:
            go_local = False
        w, t, tt = default_cluster_size(len(paths), workers=workers, threads_per_worker=threads_per_worker)
        warm = _warm_job(bundle, model_path, model_sha, mode, tile_px, device, precision,
                         tt if scheduler is None else None, profile)
        if not dry_run and not go_local:
            cluster = _start_cluster(scheduler, tls, w, t, tt, dashboard, connect_timeout, warm)

        # --- plan -------------------------------------------------------------------------------------
        known_headers, fps = _known_inputs(records, runs)
        headers: dict[str, RasterHeader] = {}
        groups, unreadable = plan_groups(paths, geometry, gsd_m=bundle.gsd_m if resample else None,
                                         cached_header=known_headers.get, fp_cache=fps, headers_out=headers)
        real_out = os.path.realpath(outdir) + os.sep
        real = RealPaths()
        inside = [p for p in paths if real(p).startswith(real_out)]
        if inside:
            raise InputError(f"input {inside[0]} lies inside the output folder {outdir}; choose an `outdir` apart "
                             f"from the inputs", param="outdir")
        norms, notes = _normalisations(bundle, groups, rescale=rescale, resample=resample, costmap_only=costmap_only)
        norm_fps = {label: None if n is None else _norm_fingerprint(bundle, *n) for label, n in norms.items()}
        tile_of = {tl.name: (g, tl) for g in groups for tl in g.tiles}
        emit({"event": "plan", "groups": [g.describe() for g in groups], "tiles": len(tile_of) + len(unreadable),
              "unreadable": [u.name for u in unreadable]})

        # --- what is done already ---------------------------------------------------------------------
        res = BatchResult(outdir, [g.describe() for g in groups], len(tile_of) + len(unreadable), dry_run=dry_run,
                          notes=notes, precision=precision)
        res.area_km2 = sum(g.area_km2 for g in groups)
        keys: dict[str, str] = {}
        plan: dict[str, str] = {}  # name -> "classify" | "cost"
        for name, (g, tl) in tile_of.items():
            if tl.out_window.height == 0 or tl.out_window.width == 0:  # a sliver whose pixels its neighbours own
                res.skipped.append(name)
                continue
            rec = records.get(name)
            if rec is not None:
                keys[name] = g.inputs_key(tl, geometry)
            action = _decide(rec, keys.get(name), norm_fps[g.label], prof_fp, outdir, retry_failed, costmap_only)
            if action == "skip":
                res.skipped.append(name)
            elif action.startswith("failed:"):
                res.kept_failed.append((name, action[7:]))
            elif action == "missing":
                res.failed.append((name, "no probability tile recorded; run lrnav-geo batch without `costmap_only` first"))
            else:
                plan[name] = action
        res.to_do = [n for n, a in plan.items() if a == "classify"]
        res.cost_only = [n for n, a in plan.items() if a == "cost"]
        res.area_to_do_km2 = sum(tile_of[n][1].area_km2 for n in plan)
        n_plan = len(plan)
        final_local = go_local if in_process is not None or scheduler is not None or workers is not None else (
            n_plan <= IN_PROCESS_MAX_TILES)
        res.in_process = final_local
        res.plan_seconds = time.perf_counter() - t0
        planning.close()
        if dry_run:
            res.estimate_s, res.estimate_basis, res.estimate_s_per_km2, res.estimate_machine = _estimate(
                records, plan, tile_of, bundle, geometry, final_local, w, t_load, res.plan_seconds,
                dict(model_path=model_path, model_sha=model_sha, mode=mode, block_px=block_px, dtype=dtype,
                     device=device, precision=precision, profile=profile, norms=norms, norm_fps=norm_fps))
            res.seconds = time.perf_counter() - t0
            return res
        if final_local and cluster is not None:  # fewer tiles to do than paths suggested: no cluster after all
            cluster.close()
            cluster = None
        if not final_local and cluster is None:  # more tiles than paths suggested (VRT mosaics)
            w, t, tt = default_cluster_size(n_plan, workers=workers, threads_per_worker=threads_per_worker)
            warm = _warm_job(bundle, model_path, model_sha, mode, tile_px, device, precision,
                             tt if scheduler is None else None, profile)
            cluster = _start_cluster(scheduler, tls, w, t, tt, dashboard, connect_timeout, warm)
        if scheduler is not None and plan:
            cluster.wait_connected()  # a scheduler that does not answer: refused before anything is written

        # --- run ----------------------------------------------------------------------------------------
        tiles_dir, work = prepare_outdir(outdir)
        if lock is None:
            lock = _lock(outdir)
        if lock.took_over:  # said once (the CLI prints the notes)
            res.notes.append(f"{outdir}: took over the lock of an earlier batch run that is no longer running "
                             f"(pid {lock.took_over.get('pid')} on host {lock.took_over.get('host')}, started "
                             f"{lock.took_over.get('started')})")
        remove_stale_temporaries(tiles_dir)
        for g in groups:  # the VRT of each group's whole mosaic (resampled groups and user VRTs are read through it)
            write_group_mosaic(g, os.path.join(work, f"mosaic-{g.label}.vrt"))
        base = {"model": model_fp, "mode": mode, "dtype": dtype, "profile": prof_fp}
        total_km2 = res.area_to_do_km2
        crs_table = {_crs_id(g.grid.crs.to_wkt()): g.grid.crs.to_wkt() for g in groups}
        for h in headers.values():
            if h.crs_wkt is not None:
                crs_table.setdefault(_crs_id(h.crs_wkt), h.crs_wkt)
        status, error = "ok", None
        fresh: set[str] = set()  # tiles recorded by this run
        lost_seen: set[str] = set()  # workers lost while they held a tile
        with ManifestWriter(os.path.join(outdir, MANIFEST)) as manifest:
            manifest.start(header)
            manifest.append({"kind": "run", "event": "start", "time": _now(), "pid": os.getpid(),
                             "host": socket.gethostname(), "tiles": res.n_tiles, "to_do": len(res.to_do),
                             "cost_only": len(res.cost_only), "skipped": len(res.skipped),
                             "in_process": final_local, "scheduler": scheduler, "crs": crs_table})
            for u in unreadable:
                prev = records.get(u.name)
                if prev is not None and prev.get("status") == "failed" and prev.get("error") == u.error \
                        and not retry_failed:
                    res.kept_failed.append((u.name, u.error))
                    continue
                rec = {"kind": "tile", "name": u.name, "input": u.source, "status": "failed", "error": u.error,
                       "error_kind": "input", **base}
                manifest.append(rec)
                records[u.name] = rec
                res.failed.append((u.name, u.error))
                emit({"event": "tile", "name": u.name, "status": "failed", "error": u.error})
            try:
                if plan:
                    jobs = {name: (action, _job(tile_of[name], action, name, bundle, model_path, model_sha, mode,
                                                tile_px, block_px, dtype, device, tt if scheduler is None else None,
                                                tiles_dir, profile, precision, norms, norm_fps, geometry))
                            for name, action in plan.items()}
                    order = [n for g in groups for n in tile_order(g) if n in plan]
                    if final_local or (cluster is not None and scheduler is None):
                        from geonav.pipeline.batch_run import InProcess
                        from geonav.pipeline.batch_tiles import client_engine, use_engine
                        use_engine(warm, client_engine(bundle, warm))
                        local = InProcess(slots=2)
                    if final_local:
                        res.notes.append(f"{n_plan} tile(s) run in this process (no Dask cluster: starting worker "
                                         f"processes takes longer than so few tiles; `workers` asks for one)")
                    done_km2 = 0.0
                    if progress is not None:
                        progress(0.0, total_km2)
                    from geonav.pipeline.batch_run import Dispatcher
                    disp = Dispatcher(jobs, order, local=local, cluster=cluster)
                    announced = False
                    disk_error = None
                    for name, out in disp.results():
                        if not announced and cluster is not None and cluster.connected.is_set() and cluster.error is None:
                            res.scheduler, res.workers, res.threads = cluster.desc
                            emit({"event": "cluster", "scheduler": cluster.desc[0], "workers": cluster.desc[1],
                                  "threads": cluster.desc[2]})
                            announced = True
                        g, tl = tile_of[name]
                        if out.get("status") != "ok" and out.get("error_kind") == "output":
                            # a full disk (or a folder that became read-only): stop handing out tiles; this
                            # tile is not recorded (a rerun after freeing space redoes it)
                            if disk_error is None:
                                disk_error = out.get("error", "write error")
                                disp.stop()
                            continue
                        rec = _tile_record(name, g, tl, jobs[name][0], out, keys, geometry, headers, fps, base,
                                           norms, norm_fps, rescale, records, tt)
                        try:
                            manifest.append(rec)  # a record that does not fit is cut off: the file stays whole
                        except OutputError as exc:
                            if disk_error is None:
                                disk_error = str(exc)
                                disp.stop()
                            continue
                        records[name] = rec
                        fresh.add(name)
                        if out["status"] == "ok":
                            res.done.append(name)
                        else:
                            res.failed.append((name, out["error"]))
                        lost_seen.update(out.get("lost_workers") or ())
                        res.lost_workers = len(lost_seen)
                        done_km2 += tl.area_km2
                        emit({"event": "tile", "name": name, "status": out["status"], "seconds": out.get("seconds"),
                              "area_km2": tl.area_km2, **({"error": out["error"]} if "error" in out else {}),
                              **({"lost_workers": out["lost_workers"]} if out.get("lost_workers") else {})})
                        if progress is not None:
                            progress(done_km2, total_km2)
                    res.ran_in_process = disp.ran_local
                    if cluster is not None and not announced and cluster.connected.is_set() and cluster.error is None:
                        res.scheduler, res.workers, res.threads = cluster.desc
                    if disk_error is not None:
                        raise OutputError(f"{outdir}: the disk is full or not writable ({_cause(disk_error)}); "
                                          f"{len(res.done)} tile(s) finished in this run are kept and recorded in "
                                          f"{MANIFEST}; free some space and rerun the same command to resume",
                                          param="outdir")
            except BaseException as exc:
                status, error = "stopped", str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                from geonav.pipeline.batch_run import SchedulerLost
                if isinstance(exc, SchedulerLost):
                    addr = cluster.desc[0] if cluster is not None else scheduler
                    raise SchedulerLost(
                        f"lost the Dask scheduler {addr} mid-run; {len(res.done)} tile(s) finished in this run are kept "
                        f"and recorded in {os.path.join(outdir, MANIFEST)}; restart the scheduler and its workers "
                        f"and rerun the same command: it resumes from the manifest") from None
                raise
            finally:
                if local is not None:
                    local.close()
                    local = None
                if cluster is not None:
                    cluster.close()
                    cluster = None
                # a worker killed mid-tile left its temporaries (its tile was rerun elsewhere)
                remove_stale_temporaries(tiles_dir, dead_only=True)
                try:
                    manifest.append({"kind": "run", "event": "end", "time": _now(), "pid": os.getpid(),
                                     "status": status, "error": error, "done": len(res.done),
                                     "failed": len(res.failed), "lost_workers": res.lost_workers,
                                     "seconds": round(time.perf_counter() - t0, 3)})
                except OutputError:
                    pass  # a full disk: the tile records above are whole; the run record is only a note
                if status != "ok":  # the mosaics and the index over what is finished (best effort)
                    try:
                        _write_outputs(outdir, groups, unreadable, records, set(plan) - fresh, profile, bundle,
                                       quicklook, False)
                    except Exception:  # noqa: BLE001 - the run's own error is the one to report
                        pass
        with gc_paused():
            res.outputs = _write_outputs(outdir, groups, unreadable, records, set(plan) - fresh, profile, bundle,
                                         quicklook, overview_cog)
        res.seconds = time.perf_counter() - t0
        emit({"event": "done", "done": len(res.done), "skipped": len(res.skipped), "failed": len(res.failed),
              "kept_failed": len(res.kept_failed), "seconds": round(res.seconds, 3), "area_km2": res.area_to_do_km2})
        return res
    finally:
        planning.close()
        if local is not None:
            local.close()
        if cluster is not None:
            cluster.close()
        if lock is not None:
            lock.release()


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _cause(text: str) -> str:
    t = text.lower()
    for k in ("disk is full", "quota", "read-only", "permission denied", "too large"):
        if k in t:
            return {"disk is full": "no space left", "quota": "disk quota exceeded", "read-only": "read-only",
                    "permission denied": "permission denied", "too large": "file too large"}[k]
    return text.split(";")[0][-120:]


def _lock(outdir: str):
    from geonav.io.lock import RunLock
    return RunLock(os.path.join(outdir, ".batch", "lock"), what=outdir).acquire()  # makes .batch/ when missing


def _crs_id(wkt: str) -> str:
    return hashlib.sha256(wkt.encode()).hexdigest()[:16]


def _start_cluster(scheduler, tls, w, t, tt, dashboard, connect_timeout, warm):
    from geonav.pipeline.batch_run import ClusterStart
    return ClusterStart(scheduler, tls, w, t, tt, dashboard, connect_timeout, warm).start()


def _warm_job(bundle, model_path, model_sha, mode, tile_px, device, precision, torch_threads, profile) -> TileJob:
    """A job that only names the engine: what a worker warms up with before its first tile."""
    from affine import Affine
    from pyproj import CRS

    from geonav.grid import RasterGrid, Window
    return TileJob(name="warm-up", mosaic_path="", bands=tuple(bundle.bands),
                   out_grid=RasterGrid(1, 1, Affine.identity(), CRS.from_epsg(4326)), out_window=Window(0, 0, 1, 1),
                   model_path=model_path, model_sha256=model_sha, mode=mode, tile_px=tile_px, block_px=512,
                   dtype="float32", device=device, torch_threads=torch_threads, probs_path="", cost_path="",
                   profile=profile, precision=precision)


def _job(gt, action, name, bundle, model_path, model_sha, mode, tile_px, block_px, dtype, device, torch_threads,
         tiles_dir, profile, precision, norms, norm_fps, geometry) -> TileJob:
    g, tl = gt
    norm = norms[g.label]
    if norm is not None and norm_fps[g.label] == "":
        norm = None  # the model's own normalisation
    return TileJob(name=name, mosaic_path=g.mosaic_path, bands=tuple(bundle.bands), out_grid=g.out_grid,
                   out_window=tl.out_window, model_path=model_path, model_sha256=model_sha, mode=mode,
                   tile_px=tile_px, block_px=block_px, dtype=dtype, device=device, torch_threads=torch_threads,
                   probs_path=os.path.join(tiles_dir, f"{name}.probs.tif"),
                   cost_path=os.path.join(tiles_dir, f"{name}.cost.tif"), profile=profile, precision=precision,
                   gsd_m=g.gsd_m, mean=None if norm is None else tuple(float(v) for v in norm[0]),
                   std=None if norm is None else tuple(float(v) for v in norm[1]),
                   sources=g.sources_for(tl, geometry) if action == "classify" else None,
                   mosaic_grid=g.grid, count=g.count, src_dtype=g.dtype, nodata=g.nodata,
                   color_interp=tuple(g.color_interp))


def _known_inputs(records: dict[str, dict], runs: list[dict]) -> tuple[dict[str, RasterHeader], FingerprintCache]:
    """Headers and fingerprints of inputs from earlier records, for the files whose size and modification
    time are unchanged (a resume over 10^5 tiles opens none of them)."""
    wkts: dict[str, str] = {}
    for r in runs:
        if isinstance(r.get("crs"), dict):
            wkts.update(r["crs"])
    headers: dict[str, RasterHeader] = {}
    shared: dict = {}  # equal values of many headers: one object
    cache = FingerprintCache()
    known = cache.known
    for rec in records.values():
        if not isinstance(rec, dict):
            continue
        path = rec.get("input")
        fp = rec.get("file_fp")
        if isinstance(path, str) and isinstance(fp, list) and len(fp) == 3:
            known[path] = ((int(fp[0]), int(fp[1])), str(fp[2]))
        h = rec.pop("header", None)  # only read here (10^5 of them are 150 MB)
        if isinstance(path, str) and isinstance(h, dict):
            st = cache.stat(path)  # once: the fingerprint below compares the same stat
            try:
                if st is not None and tuple(h["st"]) == st:
                    headers[path] = RasterHeader.from_record(path, h, wkts.get(h.get("crs")) if h.get("crs") else None,
                                                             shared=shared)
            except (KeyError, TypeError, ValueError):
                continue
    # a header whose CRS is not in the table cannot be used (it would look like a file without CRS)
    headers = {p: h for p, h in headers.items() if h.crs_wkt is not None}
    return headers, cache


def _tile_record(name, g: TileGroup, tl, action, out, keys, geometry, headers, fps, base, norms, norm_fps, rescale,
                 records, tt) -> dict:
    norm_rec = _norm_record(norms[g.label], norm_fps[g.label], rescale, records.get(name))
    key = keys.get(name) or g.inputs_key(tl, geometry)
    h = headers.get(tl.source)
    header = None
    if h is not None:
        header = h.to_record()
        header["crs"] = _crs_id(h.crs_wkt) if h.crs_wkt else None
    st = fps.stat_of(tl.source)
    file_fp = [st[0], st[1], fps.known[tl.source][1]] if st is not None and tl.source in fps.known else None
    return {"kind": "tile", "name": name, "group": g.label, "input": tl.source,
            "input_bytes": h.stat[0] if h is not None else (os.path.getsize(tl.source) if os.path.isfile(tl.source) else None),
            "input_fingerprint": g.fingerprint(name), "inputs_key": key, "file_fp": file_fp, "header": header,
            "out_window": [tl.out_window.row_off, tl.out_window.col_off, tl.out_window.height, tl.out_window.width],
            "area_km2": tl.area_km2, "input_mpx": _mpx(tl), "action": action,
            "cores": _cores() if out.get("ran_in_process") else tt, **base, **norm_rec, **out}


def _normalisations(bundle, groups: list[TileGroup], *, rescale, resample: bool, costmap_only: bool):
    """Each group's ``(mean, std)`` (None for costmap_only), checked and decided once on a VRT of its tiles
    (of :data:`SAMPLE_TILES` tiles spread over a larger group), before anything is written."""
    from geonav.pipeline.classify import open_image_for, prepare_input
    norms: dict[str, tuple | None] = {}
    notes: list[str] = []
    with scratch_folder() as scratch:
        for g in groups:
            path = os.path.join(scratch, f"mosaic-{g.label}.vrt")
            if g.user_vrt is not None or len(g.tiles) <= 4 * SAMPLE_TILES:
                write_group_mosaic(g, path)
                probe = g.mosaic_path
            else:  # a sample of tiles spread over the group, on its grid
                probe = _sample_mosaic(g, path)
            if costmap_only:  # no CNN: the probabilities are there; the model must still fit the tiles
                with open_image_for(bundle, probe):
                    pass
                norms[g.label] = None
                continue
            if not resample:
                _refuse_other_gsd(bundle, g)
            plan = prepare_input(bundle, probe, rescale=rescale, name=_group_name(g))
            norms[g.label] = (plan.mean, plan.std)
            notes += plan.notes
            g.mosaic_path = ""  # written for real (in OUTDIR/.batch) once the run starts
    return norms, notes


def _sample_mosaic(g: TileGroup, path: str) -> str:
    """A VRT of :data:`SAMPLE_TILES` tiles spread evenly over a large group (in plan order), on its grid."""
    from geonav.io.vrt import VrtSource, write_vrt
    order = tile_order(g)
    step = len(order) / SAMPLE_TILES
    pick = {order[int(i * step)] for i in range(SAMPLE_TILES)}
    sources = [VrtSource(os.path.abspath(t.source), t.native_window or t.window) for t in g.tiles if t.name in pick]
    write_vrt(path, g.native_grid or g.grid, sources, count=g.count, dtype=g.dtype, nodata=g.nodata,
              mask_from_sources=g.nodata is None, color_interp=g.color_interp)
    return path


def _estimate(records, plan, tile_of, bundle, geometry, local: bool, w: int, t_load: float, plan_s: float,
              run: dict) -> tuple[float, str, float, str]:
    """Seconds the run would take, what the figure rests on, the rate (seconds per km² of output, on this
    machine) and the machine it rests on (CPU model and cores, or the device).

    The CNN and writing time of the tiles to do, from the seconds per output pixel of this mode's and
    precision's tiles already in the manifest (measured where they ran), else from a part of one tile of
    the batch run here now with the batch's model, mode and precision (twice: the second run is timed),
    i.e. on this machine as it is now, else from :data:`DEFAULT_S_PER_MPX_CORE`; plus the planning this
    dry run took, the writing of the mosaics, and for a cluster the CPU its workers' start-up (imports,
    model load) takes from the tiles, and its start and close.
    """
    from geonav.io.cpuinfo import cpu_name
    mode, precision = run["mode"], run["precision"]
    cores = _cores()
    machine = (f"{cpu_name()}, {cores} core(s)" if run["device"] == "cpu" else str(run["device"]))
    to_do = [n for n, a in plan.items() if a == "classify"]
    if not to_do:
        return plan_s, "nothing to classify", math.nan, machine
    out_px = sum(tile_of[n][1].out_window.height * tile_of[n][1].out_window.width for n in to_do)
    km2 = sum(tile_of[n][1].area_km2 for n in to_do)
    rates = sorted(r["seconds"] * (r.get("cores") or 1) / max(1, r["out_window"][2] * r["out_window"][3])
                   for r in records.values() if r.get("status") == "ok" and r.get("mode") == mode
                   and r.get("action") == "classify" and r.get("seconds") and isinstance(r.get("out_window"), list)
                   and r.get("precision_ran", precision) == precision)
    measured = None if rates else _time_one_tile(tile_of[to_do[0]], to_do[0], bundle, geometry, run)
    warm = 0.0
    if rates:
        work = rates[len(rates) // 2] * out_px / cores
        basis = f"the median of {len(rates)} tile(s) this batch finished (manifest)"
    elif measured is not None:
        s_px, n_px, warm = measured
        work = s_px * out_px
        basis = f"a {n_px / 1e6:.2f} Mpx part of tile {to_do[0]} timed here now"
    else:
        work = sum(_mpx(tile_of[n][1]) for n in to_do) * DEFAULT_S_PER_MPX_CORE.get(mode, 6.0) / cores
        basis = "the fixed figures of docs/benchmarks.md (no tile could be timed here)"
    # a LocalCluster: the CPU its workers' start-up (imports, model load) takes from the tiles, their
    # spawning and their closing at the end (about 2 s each, measured on 2 cores, benchmarks/bench_batch.py)
    # (each worker also pays the CNN's first-call set-up, ``warm``, measured by the timed part)
    cluster = 0.0 if local else (t_load + warm) * w / cores + _CLUSTER_START_S + _CLUSTER_CLOSE_S
    outputs = _OUTPUTS_S + 0.002 * len(plan)  # records, mosaics, quicklook, index
    return plan_s + cluster + work + outputs, basis, (work / km2 if km2 > 0 else math.nan), machine


def _time_one_tile(gt, name, bundle, geometry, run: dict):
    """``(seconds per output pixel, pixels timed, first-call set-up seconds)`` of a part of one tile run here
    on all cores (outputs to a scratch folder), or None when it cannot be timed."""
    import dataclasses

    from geonav.grid import Window
    from geonav.pipeline.batch_tiles import classify_tile, client_engine, use_engine

    g, tl = gt
    ow = tl.out_window
    side = 512 if run["mode"] == "dense" else 256
    h, w_ = min(ow.height, side), min(ow.width, side)
    if h * w_ == 0:
        return None
    T = geometry.tile_px
    part = Window(ow.row_off + (ow.height - h) // 2 // T * T, ow.col_off + (ow.width - w_) // 2 // T * T, h, w_)
    part = part.intersection(ow)
    with scratch_folder() as scratch:
        job = _job((g, tl), "classify", name, bundle, run["model_path"], run["model_sha"], run["mode"], T,
                   run["block_px"], run["dtype"], run["device"], None, scratch, run["profile"], run["precision"],
                   run["norms"], run["norm_fps"], geometry)
        if not job.mosaic_path and job.sources is None:  # a resampled group in a dry run: its VRT is not written
            job = dataclasses.replace(job, mosaic_path=write_group_mosaic(g, os.path.join(scratch, "mosaic.vrt")))
            g.mosaic_path = ""
        job = dataclasses.replace(job, out_window=part)
        use_engine(job, client_engine(bundle, job))
        t0 = time.perf_counter()
        first = classify_tile(job)  # pays the kernels' first-call set-up
        t_first = time.perf_counter() - t0
        if first.get("status") != "ok":
            return None
        t0 = time.perf_counter()
        out = classify_tile(job)
        dt = time.perf_counter() - t0
    if out.get("status") != "ok":
        return None
    n = part.height * part.width
    return dt / n, n, max(0.0, t_first - dt)


def _decide(rec: dict | None, key: str | None, norm_fp: str | None, prof_fp: str, outdir: str, retry_failed: bool,
            costmap_only: bool) -> str:
    """``skip``, ``classify``, ``cost``, ``missing`` (costmap_only without probabilities) or ``failed:<error>``.

    ``norm_fp``: the group's normalisation (:func:`_norm_fingerprint`; None: not compared, costmap_only);
    a tile classified with another one (another ``rescale``, or per-image statistics that changed
    with the group's tiles) is classified again, so that one mosaic never mixes normalisations.
    """
    if rec is None:
        return "missing" if costmap_only else "classify"
    same_inputs = rec.get("inputs_key") == key and (norm_fp is None or rec.get("norm", "") == norm_fp)
    if rec.get("status") != "ok":
        if same_inputs and not retry_failed:
            return f"failed:{rec.get('error', 'failed')}"
        return "missing" if costmap_only else "classify"
    outs = rec.get("outputs") or {}
    tiles_dir = os.path.join(outdir, "tiles")
    probs_ok = same_inputs and output_matches(outdir, outs.get("probs"), tiles_dir=tiles_dir)
    if not probs_ok:
        return "missing" if costmap_only else "classify"
    if rec.get("profile") == prof_fp and output_matches(outdir, outs.get("cost"), tiles_dir=tiles_dir):
        return "skip"
    return "cost"


def _group_name(g: TileGroup) -> str:
    """What messages call a group's input: the file of a one-tile group, else its tiles."""
    if g.user_vrt is not None:
        return g.user_vrt
    if len(g.tiles) == 1:
        return g.tiles[0].source
    return f"the {len(g.tiles)} tiles of group {g.label} ({os.path.basename(g.tiles[0].source)}, ...)"


def _refuse_other_gsd(bundle, g: TileGroup) -> None:
    """With ``resample=False``, a group whose GSD is not the model's is refused, naming the fix."""
    from geonav.core.gsd import grid_at_gsd, ground_gsd_m, same_gsd
    if bundle.gsd_m is None:
        return
    native = ground_gsd_m(g.grid)
    if same_gsd(native, bundle.gsd_m):
        return
    rx, ry = grid_at_gsd(g.grid, float(bundle.gsd_m)).res
    raise InputError(f"{_group_name(g)}: a GSD of {native:.3g} m, but the model was trained at {bundle.gsd_m:.3g} m "
                     f"and resampling is switched off (`resample`); allow it, or resample the tiles first "
                     f"(gdalwarp -r average -tr {rx:.6g} {ry:.6g} -tap tile.tif resampled/tile.tif for each, keeping "
                     f"one grid)", param="resample")


def _norm_fingerprint(bundle, mean, std) -> str:
    """``""`` for the model's own normalisation, else a digest of the float32 ``mean`` and ``std``."""
    import numpy as np
    m, s = np.asarray(mean, dtype=np.float32), np.asarray(std, dtype=np.float32)
    if np.array_equal(m, np.asarray(bundle.mean, dtype=np.float32)) and \
            np.array_equal(s, np.asarray(bundle.std, dtype=np.float32)):
        return ""
    return hashlib.sha256(m.tobytes() + s.tobytes()).hexdigest()[:16]


def _norm_record(norm, norm_fp: str | None, rescale, old: dict | None) -> dict:
    """The normalisation fields of a tile record (kept from the old record for a cost-only run)."""
    if norm_fp is None:
        old = old or {}
        return {k: old[k] for k in ("norm", "rescale", "normalisation") if k in old}
    return {"norm": norm_fp, "rescale": None if rescale is None else str(rescale),
            "normalisation": {"mean": [round(float(v), 9) for v in norm[0]],
                              "std": [round(float(v), 9) for v in norm[1]]}}


def _mpx(tile) -> float:
    return tile.window.height * tile.window.width / 1e6


def _write_outputs(outdir: str, groups: list[TileGroup], unreadable, records: dict[str, dict], stale: set[str],
                   profile: CostProfile, bundle, quicklook: bool, overview_cog: bool) -> list[str]:
    """The mosaics (VRTs, style, quicklook, optional overview COGs) and ``tiles.gpkg``; ``stale``: tiles
    this run was to redo and did not (a stopped run): their older outputs are left out of the mosaics."""
    written = _write_mosaics(outdir, groups, records, profile, bundle, quicklook, overview_cog, stale=stale)
    written.append(_write_index(outdir, groups, unreadable, records, stale))
    return written


def _write_index(outdir: str, groups: list[TileGroup], unreadable, records: dict[str, dict], stale: set[str]) -> str:
    from geonav.io.tileindex import TileRow, write_tile_index
    rows = []
    for g in groups:
        wkt = g.grid.crs.to_wkt()
        tr = g.grid.transform
        for tl in g.tiles:
            w = tl.window
            x0, y0 = tr @ (w.col_off, w.row_off + w.height)
            x1, y1 = tr @ (w.col_off + w.width, w.row_off)
            rec = records.get(tl.name) or {}
            if not (tl.out_window.height and tl.out_window.width):
                status = "skipped"
            elif tl.name in stale or rec.get("status") not in ("ok", "failed"):
                status = "pending"
            else:
                status = rec["status"]
            ok = status == "ok"
            rows.append(TileRow(tl.name, tl.source, g.label, (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)), wkt,
                                status, rec.get("seconds") if status in ("ok", "failed") else None,
                                rec.get("error", "") if status == "failed" else "",
                                f"tiles/{tl.name}.probs.tif" if ok else "", f"tiles/{tl.name}.cost.tif" if ok else ""))
    for u in unreadable:
        rows.append(TileRow(u.name, u.source, "", None, None, "failed", None, u.error))
    return write_tile_index(os.path.join(outdir, TILE_INDEX), rows)


def _write_mosaics(outdir: str, groups: list[TileGroup], records: dict[str, dict], profile: CostProfile, bundle,
                   quicklook: bool, overview_cog: bool = False, *, stale: set[str] = frozenset()) -> list[str]:
    """probs.vrt, cost.vrt (+ cost.qml, cost.png, overview COGs) per group over its finished tiles."""
    from geonav.core.cost import UINT8_NODATA, UINT8_SCALE
    from geonav.io.overviews import mosaic_overview_factor, write_mosaic_overview
    from geonav.io.qml import write_cost_qml, write_cost_quicklook
    from geonav.io.vrt import VrtSource, raster_metadata, remove_stale_mosaics, write_vrt

    written: list[str] = []
    keep = set()
    for g in groups:
        sfx = "" if len(groups) == 1 else "-" + g.label
        keep |= {f"probs{sfx}.vrt", f"cost{sfx}.vrt", f"cost{sfx}.qml", f"cost{sfx}.png"}
        if overview_cog:
            keep |= {f"probs{sfx}.overview.tif", f"cost{sfx}.overview.tif"}
    remove_stale_mosaics(outdir, keep)  # an earlier run's other grouping, or overviews no longer asked for
    for g in groups:
        ok = [tl for tl in g.tiles if records.get(tl.name, {}).get("status") == "ok" and tl.name not in stale
              and tl.out_window.height and tl.out_window.width]
        if not ok:
            continue
        suffix = "" if len(groups) == 1 else f"-{g.label}"
        lo = min((records[tl.name]["cost_min"] for tl in ok if records[tl.name].get("cost_min") is not None),
                 default=math.nan)
        hi = max((records[tl.name]["cost_max"] for tl in ok if records[tl.name].get("cost_max") is not None),
                 default=math.nan)
        ptags, pdtype, names = raster_metadata(os.path.join(outdir, "tiles", f"{ok[0].name}.probs.tif"))
        ctags = raster_metadata(os.path.join(outdir, "tiles", f"{ok[0].name}.cost.tif"))[0]
        probs_vrt = os.path.join(outdir, f"probs{suffix}.vrt")
        if "lrnav_probs" in ctags:  # the mosaic's cost is made from the mosaic's probabilities, not the first tile's
            ctags = {**ctags, "lrnav_probs": os.path.basename(probs_vrt)}
        k = len(names)
        uint8 = pdtype == "uint8"
        pkw = dict(count=k, dtype=pdtype, nodata=UINT8_NODATA if uint8 else float("nan"), band_names=names,
                   scales=[UINT8_SCALE] * k if uint8 else None, offsets=[0.0] * k if uint8 else None, metadata=ptags)
        ckw = dict(count=1, dtype="float32", nodata=float("nan"), band_names=["cost_per_m"], metadata=ctags)
        psrc = [VrtSource(f"tiles/{tl.name}.probs.tif", tl.out_window, relative=True) for tl in ok]
        csrc = [VrtSource(f"tiles/{tl.name}.cost.tif", tl.out_window, relative=True) for tl in ok]
        cost_vrt = os.path.join(outdir, f"cost{suffix}.vrt")
        write_vrt(probs_vrt, g.out_grid, psrc, **pkw)
        write_vrt(cost_vrt, g.out_grid, csrc, **ckw)
        if overview_cog:
            f = mosaic_overview_factor([tl.out_window for tl in ok])
            wins = [tl.out_window for tl in ok]
            povr = write_mosaic_overview(probs_vrt, os.path.join(outdir, f"probs{suffix}.overview.tif"), factor=f,
                                         windows=wins)
            covr = write_mosaic_overview(cost_vrt, os.path.join(outdir, f"cost{suffix}.overview.tif"), factor=f,
                                         windows=wins)
            write_vrt(probs_vrt, g.out_grid, psrc, overview=VrtSource(os.path.basename(povr), g.out_grid.full_window(),
                                                                      relative=True), **pkw)
            write_vrt(cost_vrt, g.out_grid, csrc, overview=VrtSource(os.path.basename(covr), g.out_grid.full_window(),
                                                                     relative=True), **ckw)
            written += [povr, covr]
        written += [probs_vrt, cost_vrt]
        if math.isfinite(lo) and math.isfinite(hi):
            written.append(write_cost_qml(cost_vrt, vmin=lo, vmax=hi))
            if quicklook:
                written.append(write_cost_quicklook(cost_vrt, vmin=lo, vmax=hi))
    return written
