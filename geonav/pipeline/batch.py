"""``batch``: classify many GeoTIFF tiles on dask.distributed into seamless per-tile COGs and VRT mosaics.

The client (this module) plans the groups and tiles (:mod:`geonav.pipeline.batch_plan`), decides from the
manifest which tiles are already done, writes one input VRT per group, and sends one
:class:`~geonav.pipeline.batch_tiles.TileJob` per tile to the cluster: a ``LocalCluster`` it starts
(worker processes listening on 127.0.0.1 only, no dashboard) or a running cluster named by its scheduler
address. Workers write ``OUTDIR/tiles/<name>.probs.tif`` and ``.cost.tif`` atomically; the client appends
each finished tile's record to ``OUTDIR/manifest.jsonl`` as it arrives, then writes ``probs.vrt``,
``cost.vrt``, ``cost.qml`` and the quicklook ``cost.png`` over every finished tile.

Resume: a tile is skipped when its newest record is ``ok`` and records the same inputs fingerprint
(its own file and the neighbours under its halo, its place on the output grid), model, mode, dtype and
profile, and both outputs are present with the recorded SHA-256. A tile whose probabilities match but
whose profile changed gets only its cost recomputed (no CNN). A failed tile is retried only with
``retry_failed`` or when its inputs changed.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

from geonav.config import CostProfile
from geonav.errors import InputError, ModelFileError
from geonav.io.manifest import (ManifestWriter, expand_inputs, file_sha256, prepare_outdir, read_manifest,
                                remove_stale_temporaries, scratch_folder)
from geonav.pipeline.batch_plan import TileGroup, plan_groups, write_group_mosaic
from geonav.pipeline.batch_tiles import TileJob, classify_tile, cost_tile

log = logging.getLogger(__name__)

__all__ = ["BatchResult", "run_batch", "profile_fingerprint", "default_cluster_size", "DEFAULT_S_PER_MPX_CORE"]

MANIFEST = "manifest.jsonl"
#: seconds of one core per million input pixels, per mode, for the dry-run estimate when the manifest
#: holds no finished tile of the mode yet (benchmarks/bench_batch.py on the 2-core machine, see
#: docs/benchmarks.md; a GPU or a quieter machine is faster)
DEFAULT_S_PER_MPX_CORE = {"dense": 68.0, "fast": 4.1}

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
    seconds: float = 0.0
    workers: int = 0
    threads: int = 0
    scheduler: str = ""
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


def default_cluster_size(n_tiles: int, *, workers: int | None = None, threads_per_worker: int | None = None,
                         cores: int | None = None) -> tuple[int, int, int]:
    """``(workers, threads per worker, torch threads per task)`` for a LocalCluster on this machine.

    One single-threaded worker process per core (tiles are independent; processes avoid the GIL and
    torch's shared thread pool), never more workers than tiles; the cores left over when there are
    fewer tiles than cores go to torch inside each task, so that workers x threads x torch threads
    never exceeds the cores.
    """
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    cores = max(1, cores)
    t = threads_per_worker or 1
    w = workers or max(1, min(cores // t, max(1, n_tiles)))
    torch_threads = max(1, cores // (w * t))
    return w, t, torch_threads


def run_batch(model_path: str | os.PathLike, inputs: list[str], outdir: str | os.PathLike, *,
              profile: CostProfile, mode: str = "dense", dtype: str = "float32", block_px: int = 512,
              device: str = "cpu", tile_px: int | None = None, workers: int | None = None,
              threads_per_worker: int | None = None, scheduler: str | None = None,
              tls: tuple[str, str, str] | None = None,
              dry_run: bool = False, retry_failed: bool = False, costmap_only: bool = False,
              quicklook: bool = True, dashboard: bool = False, precision: str = "fp32",
              rescale: str | float | None = None, resample: bool = True,
              progress: Progress | None = None, on_event: Events | None = None) -> BatchResult:
    """Classify every tile of ``inputs`` into ``outdir`` on a Dask cluster (see the module docstring).

    Parameters
    ----------
    model_path : path-like
        The model file; every worker loads it itself (it must be readable at this path on the workers).
    inputs : list of str
        Files, folders, glob patterns, ``@list.txt`` or VRTs (:func:`geonav.io.manifest.expand_inputs`).
    outdir : path-like
        Output folder (created); holds ``tiles/``, the VRTs, ``cost.qml``, ``cost.png``, ``manifest.jsonl``.
    profile : CostProfile
        Mission weights for the cost tiles.
    mode, dtype, block_px, device, tile_px, precision
        As :func:`geonav.pipeline.classify.classify_image`; ``precision="auto"`` is resolved here, on the
        client's device, and recorded, so that every tile of the batch runs the same arithmetic.
    workers, threads_per_worker : int, optional
        LocalCluster size (default :func:`default_cluster_size`); ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:port`` or ``tls://host:port``).
    tls : (ca_file, cert_file, key_file), optional
        PEM files for a ``tls://`` scheduler (Dask's ``Security``; encryption required).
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
        tiles, so every tile of one mosaic gets the same normalisation and seams stay seamless.
    resample : bool
        A model that records its GSD gets every group at that GSD: a group whose GSD differs by more
        than 2 % is read through a GDAL warped VRT of its mosaic at the model's GSD (as ``classify``
        resamples one image: ``average`` when pixels grow, ``bilinear`` when they shrink), on a grid
        aligned with the mosaic's top-left corner; its output tiles and mosaics are on that grid, each
        tile owning the part of it under its footprint. ``False`` refuses such a group instead.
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
        Inputs that match nothing, mixed band counts, a tile without CRS, an output folder holding
        another model's batch, ``costmap_only`` without probability tiles, tiles at another GSD than
        the model's with ``resample=False`` (nothing is written).
    ValueRangeError
        A group's values do not fit the model's training range and ``rescale`` does not map them
        (nothing is written).
    """
    t0 = time.perf_counter()
    emit = on_event or (lambda e: None)
    from geonav.ml.bundle import load_model
    from geonav.ml.dense import bundle_fingerprint
    from geonav.pipeline.classify import model_geometry
    from geonav.pipeline.classify import open_image_for, prepare_input

    model_path = os.path.abspath(os.fspath(model_path))
    if dtype not in ("float32", "uint8"):
        raise InputError(f"`dtype` {dtype!r} is unknown; use float32 or uint8", param="dtype")
    paths = expand_inputs(inputs)
    bundle = load_model(model_path)
    model_sha = file_sha256(model_path)
    model_fp = bundle_fingerprint(bundle)
    names = tuple(bundle.class_names)
    profile = profile.resolved_for(names, source=f"the model ({', '.join(names)})")
    prof_fp = profile_fingerprint(profile)
    from geonav.ml.device import resolve_device
    from geonav.ml.precision import resolve_precision
    precision = resolve_precision(precision, resolve_device(device)).name

    outdir = os.path.abspath(os.fspath(outdir))
    if os.path.exists(outdir) and not os.path.isdir(outdir):
        raise InputError(f"output folder {outdir} is a file; choose a folder name for `outdir`", param="outdir")
    tiles_dir = os.path.join(outdir, "tiles")
    old_header, records = read_manifest(os.path.join(outdir, MANIFEST))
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
                raise InputError(f"{outdir} holds a batch of {what} ({os.path.join(outdir, MANIFEST)}); nothing was "
                                 f"changed: use another output folder (`outdir`), or delete that folder to start over",
                                 param="outdir")
    if costmap_only and not records:
        raise InputError(f"{outdir} holds no batch to recompute costs for (no {MANIFEST}); run lrnav-geo batch "
                         f"without `costmap_only` first", param="costmap_only")

    groups, unreadable = plan_groups(paths, geometry, gsd_m=bundle.gsd_m if resample else None)
    inside = [p for p in paths if os.path.realpath(p).startswith(os.path.realpath(outdir) + os.sep)]
    if inside:
        raise InputError(f"input {inside[0]} lies inside the output folder {outdir}; choose an `outdir` apart "
                         f"from the inputs", param="outdir")
    # each group's input, checked and normalised once on a VRT of all its tiles, before anything is written
    norms: dict[str, tuple | None] = {}
    notes: list[str] = []
    with scratch_folder() as scratch:
        for g in groups:
            write_group_mosaic(g, os.path.join(scratch, f"mosaic-{g.label}.vrt"))
            if costmap_only:  # no CNN: the probabilities are there; the model must still fit the tiles
                with open_image_for(bundle, g.mosaic_path):
                    pass
                norms[g.label] = None
                continue
            if not resample:
                _refuse_other_gsd(bundle, g)
            plan = prepare_input(bundle, g.mosaic_path, rescale=rescale, name=_group_name(g))
            norms[g.label] = (plan.mean, plan.std)
            notes += plan.notes
    norm_fps = {label: None if n is None else _norm_fingerprint(bundle, *n) for label, n in norms.items()}
    if not dry_run:
        tiles_dir, work = prepare_outdir(outdir)
        for g in groups:  # the VRT each group's tiles are read through
            write_group_mosaic(g, os.path.join(work, f"mosaic-{g.label}.vrt"))
    tile_of = {t.name: (g, t) for g in groups for t in g.tiles}
    emit({"event": "plan", "groups": [g.describe() for g in groups], "tiles": len(tile_of) + len(unreadable),
          "unreadable": [u.name for u in unreadable]})

    # --- what is done already ------------------------------------------------------------------
    res = BatchResult(outdir, [g.describe() for g in groups], len(tile_of) + len(unreadable), dry_run=dry_run,
                      notes=notes)
    res.area_km2 = sum(g.area_km2 for g in groups)
    keys = {name: g.inputs_key(t, geometry) for name, (g, t) in tile_of.items()}
    plan: dict[str, str] = {}  # name -> "classify" | "cost"
    for name, (g, t) in tile_of.items():
        if t.out_window.height == 0 or t.out_window.width == 0:  # a sliver whose pixels its neighbours own
            res.skipped.append(name)
            continue
        action = _decide(records.get(name), keys[name], norm_fps[g.label], prof_fp, outdir, retry_failed,
                         costmap_only)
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
    s_core = _s_per_mpx_core(records, mode)
    w, t, tt = default_cluster_size(len(plan), workers=workers, threads_per_worker=threads_per_worker)
    cores_used = w * t * tt  # with a scheduler, as if the cluster had this machine's cores
    res.estimate_s = sum(_mpx(tile_of[n][1]) for n in res.to_do) * s_core / cores_used
    if dry_run:
        res.seconds = time.perf_counter() - t0
        return res

    # --- run -----------------------------------------------------------------------------------
    remove_stale_temporaries(tiles_dir)
    base = {"model": model_fp, "mode": mode, "dtype": dtype, "profile": prof_fp}
    kept = [r for n, r in records.items() if n not in plan]  # tiles not in this INPUT keep their records
    for u in unreadable:
        kept = [r for r in kept if r.get("name") != u.name]
    total_km2 = res.area_to_do_km2
    with ManifestWriter(os.path.join(outdir, MANIFEST)) as manifest:
        manifest.start(header, kept)
        for u in unreadable:
            rec = {"kind": "tile", "name": u.name, "input": u.source, "status": "failed", "error": u.error, **base}
            manifest.append(rec)
            res.failed.append((u.name, u.error))
            emit({"event": "tile", "name": u.name, "status": "failed", "error": u.error})
        if plan:
            jobs = {}
            for name, action in plan.items():
                g, tile = tile_of[name]
                norm = norms[g.label]
                if norm is not None and norm_fps[g.label] == "":
                    norm = None  # the model's own normalisation
                jobs[name] = (action, TileJob(
                    name=name, mosaic_path=g.mosaic_path, bands=tuple(bundle.bands), out_grid=g.out_grid,
                    out_window=tile.out_window, model_path=model_path, model_sha256=model_sha, mode=mode,
                    tile_px=tile_px, block_px=block_px, dtype=dtype, device=device,
                    torch_threads=tt if scheduler is None else None,
                    probs_path=os.path.join(tiles_dir, f"{name}.probs.tif"),
                    cost_path=os.path.join(tiles_dir, f"{name}.cost.tif"), profile=profile, precision=precision,
                    gsd_m=g.gsd_m,
                    mean=None if norm is None else tuple(float(v) for v in norm[0]),
                    std=None if norm is None else tuple(float(v) for v in norm[1])))
            done_km2 = 0.0
            if progress is not None:
                progress(0.0, total_km2)
            with _cluster(scheduler, tls, w, t, tt, dashboard) as (client, desc):
                res.scheduler, res.workers, res.threads = desc
                emit({"event": "cluster", "scheduler": desc[0], "workers": desc[1], "threads": desc[2]})
                for name, out in _run_jobs(client, jobs):
                    g, tile = tile_of[name]
                    norm_rec = _norm_record(norms[g.label], norm_fps[g.label], rescale, records.get(name))
                    rec = {"kind": "tile", "name": name, "group": g.label, "input": tile.source,
                           "input_bytes": os.path.getsize(tile.source) if os.path.isfile(tile.source) else None,
                           "input_fingerprint": g.fingerprints.get(name), "inputs_key": keys[name],
                           "out_window": [tile.out_window.row_off, tile.out_window.col_off, tile.out_window.height,
                                          tile.out_window.width], "area_km2": tile.area_km2, "input_mpx": _mpx(tile),
                           "action": jobs[name][0], "cores": tt,
                           **base, **norm_rec, **out}
                    manifest.append(rec)
                    records[name] = rec
                    if out["status"] == "ok":
                        res.done.append(name)
                    else:
                        res.failed.append((name, out["error"]))
                    done_km2 += tile.area_km2
                    emit({"event": "tile", "name": name, "status": out["status"], "seconds": out.get("seconds"),
                          "area_km2": tile.area_km2, **({"error": out["error"]} if "error" in out else {})})
                    if progress is not None:
                        progress(done_km2, total_km2)
    res.outputs = _write_mosaics(outdir, groups, records, profile, bundle, quicklook)
    res.seconds = time.perf_counter() - t0
    emit({"event": "done", "done": len(res.done), "skipped": len(res.skipped), "failed": len(res.failed),
          "kept_failed": len(res.kept_failed), "seconds": round(res.seconds, 3), "area_km2": res.area_to_do_km2})
    return res


def _decide(rec: dict | None, key: str, norm_fp: str | None, prof_fp: str, outdir: str, retry_failed: bool,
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
    probs_ok = same_inputs and _output_matches(outdir, outs.get("probs"))
    if not probs_ok:
        return "missing" if costmap_only else "classify"
    if rec.get("profile") == prof_fp and _output_matches(outdir, outs.get("cost")):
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


def _output_matches(outdir: str, out: dict | None) -> bool:
    if not out or not isinstance(out.get("file"), str):
        return False
    name = os.path.basename(out["file"])  # a name, never a path from the record
    path = os.path.join(outdir, "tiles", name)
    try:
        return os.path.getsize(path) == out.get("bytes") and file_sha256(path) == out.get("sha256")
    except OSError:
        return False


def _mpx(tile) -> float:
    return tile.window.height * tile.window.width / 1e6


def _s_per_mpx_core(records: dict[str, dict], mode: str) -> float:
    """Median core-seconds per input megapixel of this mode's finished tiles, else the default."""
    rates = sorted(r["seconds"] * (r.get("cores") or 1) / r["input_mpx"] for r in records.values()
                   if r.get("status") == "ok" and r.get("mode") == mode and r.get("action") == "classify"
                   and r.get("input_mpx") and r.get("seconds"))
    if rates:
        return rates[len(rates) // 2]
    return DEFAULT_S_PER_MPX_CORE.get(mode, 6.0)


class _cluster:
    """A Dask client on a new LocalCluster (127.0.0.1, no dashboard) or on a running scheduler."""

    def __init__(self, scheduler, tls, workers, threads, torch_threads, dashboard) -> None:
        self.args = (scheduler, tls, workers, threads, torch_threads, dashboard)
        self.cluster = self.client = None

    def __enter__(self):
        from distributed import Client, LocalCluster
        scheduler, tls, w, t, tt, dashboard = self.args
        if scheduler:
            if not scheduler.startswith(("tcp://", "tls://")):
                raise InputError(f"`scheduler` {scheduler!r} is not a Dask address; use tcp://HOST:PORT or "
                                 f"tls://HOST:PORT", param="scheduler")
            security = None
            if scheduler.startswith("tls://"):
                if not tls:
                    raise InputError(f"scheduler {scheduler} uses TLS; give `tls` (CA file, certificate, key)", param="tls")
                from distributed.security import Security
                for f in tls:
                    if not os.path.isfile(f):
                        raise InputError(f"TLS file {f}: no such file; check the path")
                security = Security(tls_ca_file=tls[0], tls_client_cert=tls[1], tls_client_key=tls[2],
                                    require_encryption=True)
            try:
                self.client = Client(scheduler, security=security, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler {scheduler} ({str(exc).splitlines()[0]}); start "
                                 f"it with 'dask scheduler' and check the address (and TLS files for tls://)") from None
            info = self.client.scheduler_info()
            n = len(info.get("workers", {}))
            if n == 0:
                self.client.wait_for_workers(1, timeout=60)
                info = self.client.scheduler_info()
            ws = info.get("workers", {}).values()
            return self.client, (scheduler, len(ws), sum(x.get("nthreads", 1) for x in ws))
        env = {k: str(tt) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS")}
        self.cluster = LocalCluster(n_workers=w, threads_per_worker=t, processes=True, host="127.0.0.1",
                                    dashboard_address="127.0.0.1:8787" if dashboard else None,
                                    # no dashboard: Dask's small HTTP routes (health) on a free 127.0.0.1 port
                                    scheduler_kwargs=None if dashboard else {"dashboard": False,
                                                                              "dashboard_address": "127.0.0.1:0"},
                                    silence_logs=logging.ERROR, env=env)
        self.client = Client(self.cluster)
        return self.client, (self.cluster.scheduler_address, w, w * t)

    def __exit__(self, *exc) -> bool:
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()
        return False


def _run_jobs(client, jobs: dict[str, tuple[str, TileJob]]):
    """Submit every job (largest first) and yield ``(name, result)`` as they finish."""
    from distributed import as_completed
    futures = {}
    order = sorted(jobs, key=lambda n: -(jobs[n][1].out_window.height * jobs[n][1].out_window.width))
    for name in order:
        action, job = jobs[name]
        fn = classify_tile if action == "classify" else cost_tile
        fut = client.submit(fn, job, key=f"lrnav-{action}-{name}-{os.getpid()}-{time.monotonic_ns()}", pure=False)
        futures[fut] = name
    for fut in as_completed(futures):
        name = futures[fut]
        try:
            out = fut.result()
        except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker after the retries Dask allows
            out = {"status": "failed", "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
        yield name, out


def _write_mosaics(outdir: str, groups: list[TileGroup], records: dict[str, dict], profile: CostProfile, bundle,
                   quicklook: bool) -> list[str]:
    """probs.vrt, cost.vrt (+ cost.qml, cost.png) per group over its finished tiles."""
    from geonav.core.cost import UINT8_NODATA, UINT8_SCALE
    from geonav.io.qml import write_cost_qml, write_cost_quicklook
    from geonav.io.vrt import VrtSource, raster_metadata, remove_stale_mosaics, write_vrt

    written: list[str] = []
    stale = {f"{kind}{'' if len(groups) == 1 else '-' + g.label}.{ext}" for g in groups
             for kind, ext in (("probs", "vrt"), ("cost", "vrt"), ("cost", "qml"), ("cost", "png"))}
    remove_stale_mosaics(outdir, stale)  # an earlier run's other grouping
    for g in groups:
        ok = [t for t in g.tiles if records.get(t.name, {}).get("status") == "ok"
              and t.out_window.height and t.out_window.width]
        if not ok:
            continue
        suffix = "" if len(groups) == 1 else f"-{g.label}"
        lo = min((records[t.name]["cost_min"] for t in ok if records[t.name].get("cost_min") is not None), default=math.nan)
        hi = max((records[t.name]["cost_max"] for t in ok if records[t.name].get("cost_max") is not None), default=math.nan)
        ptags, pdtype, names = raster_metadata(os.path.join(outdir, "tiles", f"{ok[0].name}.probs.tif"))
        ctags = raster_metadata(os.path.join(outdir, "tiles", f"{ok[0].name}.cost.tif"))[0]
        k = len(names)
        uint8 = pdtype == "uint8"
        probs_vrt = os.path.join(outdir, f"probs{suffix}.vrt")
        write_vrt(probs_vrt, g.out_grid, [VrtSource(f"tiles/{t.name}.probs.tif", t.out_window, relative=True) for t in ok],
                  count=k, dtype=pdtype, nodata=UINT8_NODATA if uint8 else float("nan"), band_names=names,
                  scales=[UINT8_SCALE] * k if uint8 else None, offsets=[0.0] * k if uint8 else None, metadata=ptags)
        cost_vrt = os.path.join(outdir, f"cost{suffix}.vrt")
        write_vrt(cost_vrt, g.out_grid, [VrtSource(f"tiles/{t.name}.cost.tif", t.out_window, relative=True) for t in ok],
                  count=1, dtype="float32", nodata=float("nan"), band_names=["cost_per_m"], metadata=ctags)
        written += [probs_vrt, cost_vrt]
        if math.isfinite(lo) and math.isfinite(hi):
            written.append(write_cost_qml(cost_vrt, vmin=lo, vmax=hi))
            if quicklook:
                written.append(write_cost_quicklook(cost_vrt, vmin=lo, vmax=hi))
    return written
