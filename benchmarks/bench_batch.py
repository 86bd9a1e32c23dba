"""``lrnav-geo batch`` on Dask against one ``classify`` of the merged image, same run.

Usage: ``.venv/bin/python benchmarks/bench_batch.py [--tile 512] [--counts 1,4,16,64] [--mode fast]
[--external] [--dense-check]``

For each N in ``--counts``: a square region of N tiles of ``--tile`` px, built by mirror-tiling the real
Massachusetts sample tile (1 m, EPSG:26986), written both as N GeoTIFF tiles and as one merged GeoTIFF.

1. baseline: ``classify_image`` of the merged GeoTIFF with a cost raster (torch on all cores), wall time;
2. ``run_batch`` over the N tiles with the default LocalCluster (one single-threaded worker process per
   core, torch threads = cores / workers), wall time including the cluster's start and the mosaics;
   also the time from the cluster being up to the last tile (``process``);
3. checks that the mosaic equals the merged classification byte for byte;
4. reports s/km² (total and process), batch ÷ classify, and the peak RSS of each worker process
   (from the manifest: ``ru_maxrss`` after the worker's last tile).

With ``--external``: the largest N again against a cluster started here with ``dask scheduler`` and two
``dask worker`` processes on 127.0.0.1 (ended here): the tiles must be byte-identical to the LocalCluster run.
The machine is shared (2 cores, other engineers' jobs running): compare the ratios within one run.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
MA = ROOT / "sample_tiles" / "massachusetts-buildings" / "22978945_15.tif"


def region(folder: Path, n: int, tile: int) -> tuple[str, str, float]:
    """N tiles of ``tile`` px (a square of sqrt(N) x sqrt(N)) and the merged file; returns paths and km²."""
    import rasterio
    from affine import Affine
    k = int(round(n ** 0.5))
    assert k * k == n, "N must be a square number"
    with rasterio.open(MA) as ds:
        a = np.minimum(ds.read()[:, :880, :880], 254)
        crs, t0 = ds.crs, ds.transform
    side = k * tile
    reps = -(-side // 880)
    row = np.concatenate([a if i % 2 == 0 else a[:, :, ::-1] for i in range(reps)], axis=2)
    full = np.concatenate([row if i % 2 == 0 else row[:, ::-1] for i in range(reps)], axis=1)[:, :side, :side]
    t = Affine(t0.a, 0, t0.c, 0, t0.e, t0.f)
    prof = dict(driver="GTiff", count=3, dtype="uint8", crs=crs, tiled=True, blockxsize=256, blockysize=256,
                compress="deflate", nodata=255)
    merged = folder / "merged.tif"
    with rasterio.open(merged, "w", height=side, width=side, transform=t, **prof) as dst:
        dst.write(np.ascontiguousarray(full))
    tiles = folder / "tiles"
    tiles.mkdir()
    for i in range(k):
        for j in range(k):
            tt = t * Affine.translation(j * tile, i * tile)
            with rasterio.open(tiles / f"r{i:02d}c{j:02d}.tif", "w", height=tile, width=tile, transform=tt, **prof) as dst:
                dst.write(np.ascontiguousarray(full[:, i * tile:(i + 1) * tile, j * tile:(j + 1) * tile]))
    return str(merged), str(tiles), side * side * abs(t.a * t.e) / 1e6


def hashes(outdir: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((outdir / "tiles").glob("*.tif"))}


def same(a: str, b: str) -> bool:
    import rasterio
    with rasterio.open(a) as x, rasterio.open(b) as y:
        return bool(np.array_equal(x.read().view(np.uint8), y.read().view(np.uint8)))


def external_cluster(folder: Path, workers: int = 2):
    sf = folder / "scheduler.json"
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    sched = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                              "--no-dashboard", "--scheduler-file", str(sf)], **quiet)
    while not sf.exists():
        time.sleep(0.2)
    time.sleep(0.3)
    addr = json.loads(sf.read_text())["address"]
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "worker", addr, "--nthreads", "1", "--no-dashboard",
                               "--host", "127.0.0.1", "--local-directory", str(folder)], **quiet)
             for _ in range(workers)]
    return addr, procs + [sched]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tile", type=int, default=512)
    ap.add_argument("--counts", default="1,4,16,64")
    ap.add_argument("--mode", default="fast", choices=["fast", "dense"])
    ap.add_argument("--external", action="store_true")
    args = ap.parse_args()

    import torch

    from classify_helpers import write_calibrated_model
    from geonav.config import load_profile
    from geonav.io.modelfile import load_model
    from geonav.pipeline.batch import run_batch
    from geonav.pipeline.classify import classify_image

    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    profile = load_profile(None).cost
    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    rows = []
    try:
        model = str(write_calibrated_model(tmp / "model.lrnav"))
        bundle = load_model(model)
        last = None
        for n in [int(x) for x in args.counts.split(",")]:
            d = tmp / f"n{n}"
            d.mkdir()
            merged, tiles, km2 = region(d, n, args.tile)
            t0 = time.perf_counter()
            classify_image(bundle, merged, d / "m.probs.tif", mode=args.mode, cost_path=d / "m.cost.tif",
                           cost_profile=profile, device="cpu")
            t_classify = time.perf_counter() - t0
            stamps = {}
            t0 = time.perf_counter()
            res = run_batch(model, [tiles], d / "out", profile=profile, mode=args.mode,
                            on_event=lambda e: stamps.setdefault(e["event"], time.perf_counter()))
            t_batch = time.perf_counter() - t0
            assert res.ok, res.failed
            identical = same(str(d / "m.probs.tif"), str(d / "out" / "probs.vrt")) and \
                same(str(d / "m.cost.tif"), str(d / "out" / "cost.vrt"))
            recs = [json.loads(x) for x in (d / "out" / "manifest.jsonl").read_text().splitlines()[1:]]
            rss = {}
            for r in recs:
                rss[r["worker_pid"]] = max(rss.get(r["worker_pid"], 0), r["worker_peak_rss_mb"])
            t_process = stamps["done"] - stamps["cluster"]
            rows.append(dict(n=n, km2=km2, classify_s=t_classify, batch_s=t_batch, process_s=t_process,
                             ratio=t_batch / t_classify, s_km2=t_batch / km2, s_km2_process=t_process / km2,
                             s_km2_classify=t_classify / km2, workers=res.workers,
                             rss=sorted(round(v) for v in rss.values()), identical=identical))
            print(json.dumps(rows[-1]), flush=True)
            last = (n, d, tiles)
        if args.external and last is not None:
            n, d, tiles = last
            addr, procs = external_cluster(tmp)
            try:
                t0 = time.perf_counter()
                res = run_batch(model, [tiles], d / "ext", profile=profile, mode=args.mode, scheduler=addr)
                t_ext = time.perf_counter() - t0
            finally:
                for p in procs:
                    p.send_signal(signal.SIGINT)
                for p in procs:
                    try:
                        p.wait(15)
                    except subprocess.TimeoutExpired:
                        p.kill()
            ok = hashes(d / "ext") == hashes(d / "out")
            print(json.dumps({"external_n": n, "workers": res.workers, "seconds": t_ext,
                              "tiles_identical_to_localcluster": ok}), flush=True)
        print("\n| N tiles | km² | classify merged (s) | batch (s) | batch ÷ classify | s/km² batch | "
              "s/km² batch, cluster up→done | s/km² classify | peak RSS per worker (MB) | mosaic = merged |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['n']} | {r['km2']:.2f} | {r['classify_s']:.1f} | {r['batch_s']:.1f} | {r['ratio']:.2f} | "
                  f"{r['s_km2']:.2f} | {r['s_km2_process']:.2f} | {r['s_km2_classify']:.2f} | "
                  f"{', '.join(map(str, r['rss']))} | {'yes' if r['identical'] else 'NO'} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
