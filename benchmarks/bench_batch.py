"""``lrnav-geo batch`` on Dask against one ``classify`` of the merged image, same run.

Usage: ``.venv/bin/python benchmarks/bench_batch.py [--tile 512] [--counts 1,4,16,64] [--mode fast]
[--external] [--dense-check]``

For each N in ``--counts``: a square region of N tiles of ``--tile`` px, built by mirror-tiling the real
Massachusetts sample tile (1 m, EPSG:26986), written both as N GeoTIFF tiles and as one merged GeoTIFF.

1. baseline: ``lrnav-geo classify`` of the merged GeoTIFF with ``--cost`` (torch on all cores), wall time
   of the whole command (a fresh process: imports, model load, outputs);
2. ``lrnav-geo batch`` over the N tiles with the default LocalCluster (one single-threaded worker process
   per core, torch threads = cores / workers), wall time of the whole command (cluster start, worker
   imports, tiles, mosaics); also the time from the cluster being up to the last tile (``--log-json``
   events), and per tile the worker seconds: the first tile of each worker (which pays its imports and
   model load) and the median of the others;
3. checks that the mosaic equals the merged classification byte for byte;
4. reports s/km² (total and cluster-up-to-done), batch ÷ classify, and the peak RSS of each worker
   process (from the manifest: ``ru_maxrss`` after the worker's last tile).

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
    ap.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"])
    args = ap.parse_args()

    from classify_helpers import write_calibrated_model

    cli = [sys.executable, "-m", "geonav_cli.main"]
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT, check=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    rows = []
    try:
        model = str(write_calibrated_model(tmp / "model.lrnav"))
        last = None
        for n in [int(x) for x in args.counts.split(",")]:
            d = tmp / f"n{n}"
            d.mkdir()
            merged, tiles, km2 = region(d, n, args.tile)
            t0 = time.perf_counter()
            subprocess.run(cli + ["classify", model, merged, "-o", str(d / "m.probs.tif"), "--cost",
                                  str(d / "m.cost.tif"), "--mode", args.mode, "--precision", args.precision], **quiet)
            t_classify = time.perf_counter() - t0
            ev = d / "events.jsonl"
            t0 = time.perf_counter()
            subprocess.run(cli + ["batch", model, tiles, "-o", str(d / "out"), "--mode", args.mode, "--log-json",
                                  str(ev), "--precision", args.precision], **quiet)
            t_batch = time.perf_counter() - t0
            stamps = {}
            for line in ev.read_text().splitlines():
                e = json.loads(line)
                stamps.setdefault(e["event"], e["time"])
            identical = same(str(d / "m.probs.tif"), str(d / "out" / "probs.vrt")) and \
                same(str(d / "m.cost.tif"), str(d / "out" / "cost.vrt"))
            recs = [json.loads(x) for x in (d / "out" / "manifest.jsonl").read_text().splitlines()[1:]]
            rss, first, rest = {}, {}, []
            for r in recs:  # manifest order = completion order
                pid = r["worker_pid"]
                rss[pid] = max(rss.get(pid, 0), r["worker_peak_rss_mb"])
                if pid not in first:
                    first[pid] = r["seconds"]
                else:
                    rest.append(r["seconds"])
            t_process = stamps["done"] - stamps["cluster"]
            rows.append(dict(n=n, km2=km2, classify_s=t_classify, batch_s=t_batch, process_s=t_process,
                             ratio=t_batch / t_classify, s_km2=t_batch / km2, s_km2_process=t_process / km2,
                             s_km2_classify=t_classify / km2, workers=len(rss),
                             first_tile_s=sorted(round(v, 1) for v in first.values()),
                             other_tiles_median_s=round(float(np.median(rest)), 2) if rest else None,
                             rss=sorted(round(v) for v in rss.values()), identical=identical))
            print(json.dumps(rows[-1]), flush=True)
            last = (n, d, tiles)
        if args.external and last is not None:
            n, d, tiles = last
            addr, procs = external_cluster(tmp)
            try:
                t0 = time.perf_counter()
                subprocess.run(cli + ["batch", model, tiles, "-o", str(d / "ext"), "--mode", args.mode,
                                      "--scheduler", addr, "--precision", args.precision], **quiet)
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
            print(json.dumps({"external_n": n, "workers": 2, "seconds": t_ext,
                              "tiles_identical_to_localcluster": ok}), flush=True)
        print("\n| N tiles | km² | classify merged (s) | batch (s) | batch ÷ classify | s/km² classify | s/km² batch | "
              "s/km² batch, cluster up→done | first tile per worker (s) | other tiles, median (s) | "
              "peak RSS per worker (MB) | mosaic = merged |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['n']} | {r['km2']:.2f} | {r['classify_s']:.1f} | {r['batch_s']:.1f} | {r['ratio']:.2f} | "
                  f"{r['s_km2_classify']:.2f} | {r['s_km2']:.2f} | {r['s_km2_process']:.2f} | "
                  f"{', '.join(map(str, r['first_tile_s']))} | {r['other_tiles_median_s']} | "
                  f"{', '.join(map(str, r['rss']))} | {'yes' if r['identical'] else 'NO'} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
