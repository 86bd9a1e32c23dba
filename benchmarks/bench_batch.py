"""``lrnav-geo batch`` against one ``classify`` of the merged image, same run; plans of 10^5 tiles; sparse mosaics.

Usage::

    .venv/bin/python benchmarks/bench_batch.py [--tile 1024] [--counts 1,4,9,16,64] [--modes fast,dense]
        [--precisions fp32,bf16] [--external]                      # 1. batch / classify ratios
    .venv/bin/python benchmarks/bench_batch.py --counts "" --plan 100000 --resume 100000   # 2, 3
    .venv/bin/python benchmarks/bench_batch.py --counts "" --estimate 16                   # 4
    .venv/bin/python benchmarks/bench_batch.py --counts "" --sparse 200000                 # 5

1. For each mode, precision and N in ``--counts``: a square region of N tiles of ``--tile`` px, built by
   mirror-tiling the real Massachusetts sample tile (1 m, EPSG:26986), written as N GeoTIFF tiles and as one
   merged GeoTIFF. Baseline: ``lrnav-geo classify`` of the merged file with ``--cost`` (torch on all cores),
   the whole command timed (a fresh process: imports, model load, outputs). Then ``lrnav-geo batch`` of the
   tiles with the defaults (in this process for N <= 4, else a LocalCluster whose workers start while the
   client plans and runs the first tiles), the whole command timed, and the mosaic checked byte for byte
   against the merged classification. With ``--external``: the largest N again on ``dask scheduler`` + two
   ``dask worker`` processes started here (tiles byte-identical to the LocalCluster run).
2. ``--plan N``: N small one-source VRT tiles on one grid (64 px each, windows of one base GeoTIFF), listed in
   a file; in a fresh process: expand the list, read the headers, group, assign output windows, key every
   tile, write the group's VRT, the probability and cost VRTs over all N tiles and tiles.gpkg (as a finished
   run writes them); and, separately, ``lrnav-geo batch MODEL @list --dry-run`` as a user types it. Wall
   time, CPU time and peak RSS of each process (``wait4``).
3. ``--resume N``: the same N tiles recorded as done (a manifest written by the batch's own record code,
   with an output pair per tile on disk); ``lrnav-geo batch MODEL @list --dry-run`` decides what is left.
4. ``--estimate N``: ``--dry-run`` of N tiles, then the run itself: the estimate against the measured time.
5. ``--sparse SIDE``: a SIDE x SIDE px BigTIFF (SPARSE_OK, the rest never written) holding the real tile in a
   corner, and a 20 000 px copy of that corner: ``rasterize`` and ``classify --mode fast`` on both, wall time
   and peak RSS, and their outputs compared where they overlap.

The machine is shared (2 cores, other engineers' jobs running): compare the ratios within one run.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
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
MA_LABELS = ROOT / "sample_tiles" / "massachusetts-buildings" / "buildings_22978945_15.gpkg"
CLI = [sys.executable, "-m", "geonav_cli.main"]


def timed(cmd: list[str], **kw) -> dict:
    """Run a command; its wall time, user+system CPU (from ``wait4``) and peak RSS (MB).

    The peak RSS comes from ``/usr/bin/time -f %M`` where it exists: ``wait4``'s ``ru_maxrss`` of a child
    forked from this (large) process counts this process's pages at the fork, so it only ever grows."""
    import tempfile
    rss_file = None
    if os.path.exists("/usr/bin/time"):
        fd, rss_file = tempfile.mkstemp(prefix="bench_rss_")
        os.close(fd)
        cmd = ["/usr/bin/time", "-f", "%M", "-o", rss_file, *cmd]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, text=True, **kw)
    out, err = "", ""
    import threading
    bufs = {"out": [], "err": []}
    th = [threading.Thread(target=lambda s, k: bufs[k].append(s.read()), args=(p.stdout, "out")),
          threading.Thread(target=lambda s, k: bufs[k].append(s.read()), args=(p.stderr, "err"))]
    for t in th:
        t.start()
    _, status, ru = os.wait4(p.pid, 0)
    for t in th:
        t.join()
    p.returncode = os.waitstatus_to_exitcode(status)
    out, err = "".join(bufs["out"]), "".join(bufs["err"])
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed ({p.returncode}):\n{out[-2000:]}\n{err[-3000:]}")
    rss_mb = ru.ru_maxrss / 1024
    if rss_file:
        try:
            rss_mb = int(Path(rss_file).read_text().split()[-1]) / 1024
        except (OSError, ValueError, IndexError):
            pass
        finally:
            os.remove(rss_file)
    return {"wall_s": time.perf_counter() - t0, "cpu_s": ru.ru_utime + ru.ru_stime, "rss_mb": rss_mb,
            "out": out, "err": err}


def mirrored(side: int) -> np.ndarray:
    import rasterio
    with rasterio.open(MA) as ds:
        a = np.minimum(ds.read()[:, :880, :880], 254)
    reps = -(-side // 880)
    row = np.concatenate([a if i % 2 == 0 else a[:, :, ::-1] for i in range(reps)], axis=2)
    return np.concatenate([row if i % 2 == 0 else row[:, ::-1] for i in range(reps)], axis=1)[:, :side, :side]


def region(folder: Path, n: int, tile: int) -> tuple[str, str, float]:
    """N tiles of ``tile`` px (a square of sqrt(N) x sqrt(N)) and the merged file; returns paths and km²."""
    import rasterio
    from affine import Affine
    k = int(round(n ** 0.5))
    assert k * k == n, "N must be a square number"
    with rasterio.open(MA) as ds:
        crs, t0 = ds.crs, ds.transform
    side = k * tile
    full = mirrored(side)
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


# --- 1. ratios -------------------------------------------------------------------------------------------
def ratios(args, tmp: Path, model: str) -> list[dict]:
    rows = []
    for mode in args.modes.split(","):
        for precision in args.precisions.split(","):
            last = None
            for n in [int(x) for x in args.counts.split(",") if x]:
                d = tmp / f"{mode}-{precision}-n{n}"
                d.mkdir()
                merged, tiles, km2 = region(d, n, args.tile)
                c = timed(CLI + ["classify", model, merged, "-o", str(d / "m.probs.tif"), "--cost",
                                 str(d / "m.cost.tif"), "--mode", mode, "--precision", precision])
                ev = d / "events.jsonl"
                b = timed(CLI + ["batch", model, tiles, "-o", str(d / "out"), "--mode", mode, "--log-json", str(ev),
                                 "--precision", precision])
                identical = same(str(d / "m.probs.tif"), str(d / "out" / "probs.vrt")) and \
                    same(str(d / "m.cost.tif"), str(d / "out" / "cost.vrt"))
                recs = [json.loads(x) for x in (d / "out" / "manifest.jsonl").read_text().splitlines()]
                tiles_recs = [r for r in recs if r["kind"] == "tile"]
                start = [r for r in recs if r["kind"] == "run"][0]
                where = "in-process" if start["in_process"] else "LocalCluster"
                here = sum(bool(r.get("ran_in_process")) for r in tiles_recs)
                rows.append(dict(mode=mode, precision=precision, n=n, km2=km2, classify_s=c["wall_s"],
                                 batch_s=b["wall_s"], ratio=b["wall_s"] / c["wall_s"],
                                 classify_cpu_s=c["cpu_s"], batch_cpu_s=b["cpu_s"], where=where,
                                 tiles_in_process=here, classify_rss=c["rss_mb"], batch_rss=b["rss_mb"],
                                 identical=identical))
                print(json.dumps(rows[-1]), flush=True)
                last = (n, d, tiles, mode, precision)
                shutil.rmtree(d / "tiles", ignore_errors=True) if not args.external else None
            if args.external and last is not None:
                n, d, tiles, mode, precision = last
                addr, procs = external_cluster(tmp)
                try:
                    e = timed(CLI + ["batch", model, tiles, "-o", str(d / "ext"), "--mode", mode, "--scheduler", addr,
                                     "--precision", precision])
                finally:
                    for p in procs:
                        p.send_signal(signal.SIGINT)
                    for p in procs:
                        try:
                            p.wait(15)
                        except subprocess.TimeoutExpired:
                            p.kill()
                print(json.dumps({"external_n": n, "mode": mode, "precision": precision, "seconds": e["wall_s"],
                                  "tiles_identical_to_localcluster": hashes(d / "ext") == hashes(d / "out")}),
                      flush=True)
    if rows:
        print("\n| mode | precision | N tiles | km² | classify merged (s) | batch (s) | batch ÷ classify | "
              "batch ran | CPU s classify / batch | peak RSS MB classify / batch (client) | mosaic = merged |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            ran = r["where"] + (f" ({r['tiles_in_process']} tile(s) in the client)" if r["where"] == "LocalCluster"
                                and r["tiles_in_process"] else "")
            print(f"| {r['mode']} | {r['precision']} | {r['n']} | {r['km2']:.2f} | {r['classify_s']:.1f} | "
                  f"{r['batch_s']:.1f} | **{r['ratio']:.2f}** | {ran} | {r['classify_cpu_s']:.0f} / "
                  f"{r['batch_cpu_s']:.0f} | {r['classify_rss']:.0f} / {r['batch_rss']:.0f} | "
                  f"{'byte-identical' if r['identical'] else 'NO'} |")
    return rows


# --- 2 and 3: plans of many tiles -----------------------------------------------------------------------
def vrt_tiles(folder: Path, n: int, tile: int = 64) -> Path:
    """``n`` one-source VRT tiles on a grid (``tile`` px; windows of one 512 px base GeoTIFF) and their list."""
    import rasterio
    from xml.sax.saxutils import escape
    folder.mkdir(parents=True, exist_ok=True)
    base = folder / "base.tif"
    with rasterio.open(MA) as ds:
        crs, t0 = ds.crs, ds.transform
        a = np.minimum(ds.read()[:, :512, :512], 254)
    with rasterio.open(base, "w", driver="GTiff", height=512, width=512, count=3, dtype="uint8", crs=crs,
                       transform=t0, tiled=True, nodata=255) as dst:
        dst.write(a)
    wkt = escape(crs.to_wkt())
    k = int(np.ceil(n ** 0.5))
    names = []
    for idx in range(n):
        i, j = divmod(idx, k)
        x0, y0 = t0.c + j * tile * t0.a, t0.f + i * tile * t0.e
        sr, sc = (i * tile) % (512 - tile), (j * tile) % (512 - tile)
        bands = "".join(
            f'<VRTRasterBand dataType="Byte" band="{b}"><NoDataValue>255</NoDataValue><SimpleSource>'
            f'<SourceFilename relativeToVRT="1">base.tif</SourceFilename><SourceBand>{b}</SourceBand>'
            f'<SourceProperties RasterXSize="512" RasterYSize="512" DataType="Byte" BlockXSize="256" BlockYSize="256"/>'
            f'<SrcRect xOff="{sc}" yOff="{sr}" xSize="{tile}" ySize="{tile}"/>'
            f'<DstRect xOff="0" yOff="0" xSize="{tile}" ySize="{tile}"/></SimpleSource></VRTRasterBand>' for b in (1, 2, 3))
        name = f"r{i:04d}c{j:04d}.vrt"
        (folder / name).write_text(f'<VRTDataset rasterXSize="{tile}" rasterYSize="{tile}"><SRS>{wkt}</SRS>'
                                   f"<GeoTransform>{x0!r}, {t0.a!r}, 0.0, {y0!r}, 0.0, {t0.e!r}</GeoTransform>{bands}"
                                   f"</VRTDataset>\n")
        names.append(name)
    lst = folder / "list.txt"
    lst.write_text("\n".join(names) + "\n")
    return lst


PLAN_CHILD = r'''
import json, os, sys, time
sys.path.insert(0, {root!r})
t0 = time.perf_counter()
c0 = time.process_time()
cpu = {{}}
from geonav.core.blocks import ModeGeometry
from geonav.io.manifest import expand_inputs
from geonav.io.vrt import VrtSource, write_vrt
from geonav.io.tileindex import TileRow, write_tile_index
from geonav.pipeline.batch_plan import plan_groups, write_group_mosaic
t_import = time.perf_counter() - t0
cpu['import'] = time.process_time() - c0
t = time.perf_counter()
c = time.process_time()
paths = expand_inputs(["@" + {lst!r}])
t_expand = time.perf_counter() - t
cpu['expand'] = time.process_time() - c
geometry = ModeGeometry("fast", 29, 64)
t = time.perf_counter()
c = time.process_time()
groups, bad = plan_groups(paths, geometry)
t_plan = time.perf_counter() - t
cpu['plan'] = time.process_time() - c
t = time.perf_counter()
c = time.process_time()
n_keys = sum(len(g.inputs_key(tl, geometry)) > 0 for g in groups for tl in g.tiles)
t_keys = time.perf_counter() - t
cpu['keys'] = time.process_time() - c
t = time.perf_counter()
c = time.process_time()
out = {out!r}
os.makedirs(out, exist_ok=True)
for g in groups:
    write_group_mosaic(g, os.path.join(out, "mosaic-" + g.label + ".vrt"))
    write_vrt(os.path.join(out, "probs.vrt"), g.out_grid, [VrtSource("tiles/" + tl.name + ".probs.tif", tl.out_window,
              relative=True) for tl in g.tiles], count=4, dtype="float32", nodata=float("nan"),
              band_names=["building", "road", "grass", "debris"])
    write_vrt(os.path.join(out, "cost.vrt"), g.out_grid, [VrtSource("tiles/" + tl.name + ".cost.tif", tl.out_window,
              relative=True) for tl in g.tiles], count=1, dtype="float32", nodata=float("nan"), band_names=["cost_per_m"])
t_vrt = time.perf_counter() - t
cpu['vrt'] = time.process_time() - c
t = time.perf_counter()
c = time.process_time()
rows = []
for g in groups:
    wkt, tr = g.grid.crs.to_wkt(), g.grid.transform
    for tl in g.tiles:
        w = tl.window
        x0, y0 = tr @ (w.col_off, w.row_off + w.height)
        x1, y1 = tr @ (w.col_off + w.width, w.row_off)
        rows.append(TileRow(tl.name, tl.source, g.label, (x0, y0, x1, y1), wkt, "ok", 1.0))
write_tile_index(os.path.join(out, "tiles.gpkg"), rows)
t_gpkg = time.perf_counter() - t
cpu['gpkg'] = time.process_time() - c
print(json.dumps(dict(tiles=sum(len(g.tiles) for g in groups), groups=len(groups), import_s=t_import,
                      expand_s=t_expand, plan_s=t_plan, keys_s=t_keys, vrts_s=t_vrt, gpkg_s=t_gpkg,
                      cpu_s=cpu, vrt_mb=sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out)
                                 if f.endswith(".vrt")) / 2 ** 20)))
'''


RESUME_CHILD = r'''
import json, os, sys, time
sys.path.insert(0, {root!r})
from geonav import load_model
from geonav.config import CostProfile, THESIS_URBAN_WEIGHTS
from geonav.core.blocks import ModeGeometry
from geonav.io.manifest import ManifestWriter, expand_inputs
from geonav.ml.dense import bundle_fingerprint
from geonav.pipeline import batch as B
from geonav.pipeline.batch_plan import plan_groups
bundle = load_model({model!r})
paths = expand_inputs(["@" + {lst!r}])
geometry = ModeGeometry("fast", bundle.patch_px, 64)
headers = {{}}
groups, _ = plan_groups(paths, geometry, headers_out=headers)
norms, _ = B._normalisations(bundle, groups, rescale=None, resample=True, costmap_only=False)
norm_fps = {{k: B._norm_fingerprint(bundle, *v) for k, v in norms.items()}}
out = {out!r}
tiles_dir = os.path.join(out, "tiles")
os.makedirs(tiles_dir, exist_ok=True)
os.makedirs(os.path.join(out, ".batch"), exist_ok=True)
profile = CostProfile(weights=dict(THESIS_URBAN_WEIGHTS))
base = dict(model=bundle_fingerprint(bundle), mode="fast", dtype="float32", profile=B.profile_fingerprint(profile))
header = dict(kind="batch", version=1, model=base["model"], model_file=os.path.basename({model!r}), mode="fast",
              dtype="float32", tile_px=64, device="cpu", precision="fp32")
crs = {{B._crs_id(h.crs_wkt): h.crs_wkt for h in headers.values()}}
with ManifestWriter(os.path.join(out, "manifest.jsonl")) as m:
    m.start(header)
    m.append(dict(kind="run", event="start", crs=crs))
# the tile records as ManifestWriter.append writes them (one JSON line each), without its fsync per line
with open(os.path.join(out, "manifest.jsonl"), "a", encoding="utf-8") as m:
    for g in groups:
        for tl in g.tiles:
            outs = {{}}
            for kind in ("probs", "cost"):
                p = os.path.join(tiles_dir, tl.name + "." + kind + ".tif")
                with open(p, "wb") as f:
                    f.write(b"x")
                st = os.stat(p)
                outs[kind] = dict(file="tiles/" + os.path.basename(p), sha256="0" * 64, bytes=st.st_size,
                                  mtime_ns=st.st_mtime_ns)
            rec = B._tile_record(tl.name, g, tl, "classify", dict(status="ok", seconds=1.0, outputs=outs,
                                 cost_min=1.0, cost_max=2.0), {{}}, geometry, headers, g.fp_cache, base, norms,
                                 norm_fps, None, {{}}, 1)
            m.write(json.dumps(rec, sort_keys=True) + "\n")
print(json.dumps(dict(records=sum(len(g.tiles) for g in groups))))
'''


def plans(args, tmp: Path, model: str) -> None:
    n = args.plan or args.resume
    folder = tmp / f"vrt{n}"
    t0 = time.perf_counter()
    lst = vrt_tiles(folder, n)
    print(json.dumps({"generated_tiles": n, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    if args.plan:
        r = timed([sys.executable, "-c", PLAN_CHILD.format(root=str(ROOT), lst=str(lst), out=str(tmp / "plan-out"))])
        print(json.dumps({"plan_vrts_index": json.loads(r["out"].strip().splitlines()[-1]), "wall_s": r["wall_s"],
                          "cpu_s": r["cpu_s"], "peak_rss_mb": r["rss_mb"]}), flush=True)
        r = timed(CLI + ["batch", model, f"@{lst}", "-o", str(tmp / "dry"), "--mode", "fast", "--dry-run",
                         "--precision", "fp32"])
        print(json.dumps({"dry_run_fresh": r["out"].strip().splitlines()[-2:], "wall_s": r["wall_s"],
                          "cpu_s": r["cpu_s"], "peak_rss_mb": r["rss_mb"]}), flush=True)
    if args.resume:
        out = tmp / "resume"
        r = timed([sys.executable, "-c", RESUME_CHILD.format(root=str(ROOT), lst=str(lst), out=str(out),
                                                               model=model)])
        print(json.dumps({"manifest_written": r["out"].strip(), "wall_s": r["wall_s"]}), flush=True)
        r = timed(CLI + ["batch", model, f"@{lst}", "-o", str(out), "--mode", "fast", "--dry-run",
                         "--precision", "fp32"])
        line = [ln for ln in r["out"].splitlines() if ln.startswith("dry run:")]
        print(json.dumps({"dry_run_resume": line, "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
                          "peak_rss_mb": r["rss_mb"]}), flush=True)


# --- 4. the dry-run estimate ------------------------------------------------------------------------------
def estimate(args, tmp: Path, model: str) -> None:
    import re
    for mode in args.modes.split(","):
        d = tmp / f"est-{mode}"
        d.mkdir()
        _, tiles, km2 = region(d, args.estimate, args.tile)
        r = timed(CLI + ["batch", model, tiles, "-o", str(d / "out"), "--mode", mode, "--dry-run", "--precision",
                         args.precisions.split(",")[0]])
        line = [ln for ln in r["out"].splitlines() if ln.startswith("dry run:")][0]
        m = re.search(r"estimated ([0-9.]+) (s|min|h)", line)
        est = float(m.group(1)) * {"s": 1, "min": 60, "h": 3600}[m.group(2)]
        b = timed(CLI + ["batch", model, tiles, "-o", str(d / "out"), "--mode", mode, "--precision",
                         args.precisions.split(",")[0]])
        print(json.dumps({"estimate_n": args.estimate, "mode": mode, "dry_run_line": line, "estimate_s": est,
                          "dry_run_wall_s": r["wall_s"], "measured_s": b["wall_s"],
                          "estimate_over_measured": est / b["wall_s"]}), flush=True)


# --- 5. sparse mosaics ------------------------------------------------------------------------------------
def sparse(args, tmp: Path, model: str) -> None:
    import rasterio
    from rasterio.windows import Window
    with rasterio.open(MA) as src:
        a, t, crs = np.minimum(src.read(), 254), src.transform, src.crs
    prof = dict(driver="GTiff", count=3, dtype="uint8", nodata=255, crs=crs, transform=t, tiled=True,
                blockxsize=256, blockysize=256, compress="deflate", BIGTIFF="YES")
    big, copy = tmp / "sparse.tif", tmp / "copy.tif"
    side, cside = args.sparse, min(args.sparse, args.sparse_copy)
    with rasterio.open(big, "w", height=side, width=side, SPARSE_OK="TRUE", **prof) as ds:
        ds.write(a, window=Window(0, 0, a.shape[2], a.shape[1]))
    with rasterio.open(copy, "w", height=cside, width=cside, **prof) as ds:
        ds.write(a, window=Window(0, 0, a.shape[2], a.shape[1]))  # written blocks: the tile; the rest nodata
    print(json.dumps({"sparse_file_mb": os.path.getsize(big) / 2 ** 20, "copy_file_mb": os.path.getsize(copy) / 2 ** 20}),
          flush=True)
    res = {}
    for name, img in (("sparse", big), ("copy", copy)):
        r = timed(CLI + ["rasterize", str(img), "--label", f"building={MA_LABELS}", "-o", str(tmp / f"{name}.m.tif")])
        c = timed(CLI + ["classify", model, str(img), "-o", str(tmp / f"{name}.p.tif"), "--cost",
                         str(tmp / f"{name}.c.tif"), "--mode", "fast", "--precision", "fp32"])
        res[name] = (r, c)
        print(json.dumps({"image": name, "side_px": side if name == "sparse" else cside,
                          "rasterize_wall_s": r["wall_s"], "rasterize_rss_mb": r["rss_mb"],
                          "classify_fast_wall_s": c["wall_s"], "classify_rss_mb": c["rss_mb"],
                          "outputs_mb": sum(os.path.getsize(tmp / f"{name}.{k}.tif") for k in ("m", "p", "c")) / 2 ** 20}),
              flush=True)
    equal = {}
    for k in ("m", "p", "c"):
        with rasterio.open(tmp / f"sparse.{k}.tif") as s, rasterio.open(tmp / f"copy.{k}.tif") as c:
            x = s.read(window=Window(0, 0, c.width, c.height))
            y = c.read()
            equal[k] = bool(np.array_equal(x.view(np.uint8), y.view(np.uint8)))
    print(json.dumps({"outputs_equal_on_the_overlap": equal}), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tile", type=int, default=1024)
    ap.add_argument("--counts", default="1,4,9,16,64")
    ap.add_argument("--modes", default="fast,dense")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--external", action="store_true")
    ap.add_argument("--plan", type=int, default=0)
    ap.add_argument("--resume", type=int, default=0)
    ap.add_argument("--estimate", type=int, default=0)
    ap.add_argument("--sparse", type=int, default=0)
    ap.add_argument("--sparse-copy", type=int, default=20000)
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = ap.parse_args()

    from classify_helpers import write_calibrated_model

    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    try:
        model = str(write_calibrated_model(tmp / "model.lrnav"))
        if args.counts:
            ratios(args, tmp, model)
        if args.plan or args.resume:
            plans(args, tmp, model)
        if args.estimate:
            estimate(args, tmp, model)
        if args.sparse:
            sparse(args, tmp, model)
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
