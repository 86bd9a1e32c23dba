"""``export nav2``: time and peak memory against the least a Nav2 map of the same raster can cost.

Two cases on a synthetic cost raster of ``--side`` x ``--side`` pixels (default 4000: 16 million cells):

* **same grid** (a projected raster in metres, the default ``--crs auto``): ``export_nav2`` against a
  baseline that reads the raster whole with rasterio, thresholds it with numpy and writes the PGM
  bytes -- the minimum work for the same map;
* **reprojected** (the raster in lon/lat, to its UTM zone): ``export_nav2`` against one GDAL warp of the
  whole raster to the same grid (``rasterio.warp.reproject``, ``max`` resampling) plus the same
  thresholding and PGM write.

Each run is a fresh subprocess (its peak RSS is the memory figure). Prints seconds (median of
``--repeat``), peak RSS in MB and the ratios export / baseline.

Run: ``.venv/bin/python benchmarks/bench_export.py [--side 4000] [--repeat 3]``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_MAKE = r"""
import sys, numpy as np, rasterio
from affine import Affine
side, path, crs = int(sys.argv[1]), sys.argv[2], sys.argv[3]
rng = np.random.default_rng(0)
blocks = rng.uniform(3, 60, size=(side // 50 + 1, side // 50 + 1)).astype(np.float32)
cost = np.kron(blocks, np.ones((50, 50), np.float32))[:side, :side]
cost[:14], cost[-14:], cost[:, :14], cost[:, -14:] = np.nan, np.nan, np.nan, np.nan
if crs == "EPSG:4326":
    t = Affine(1.2e-5, 0, -71.2, 0, -9e-6, 42.35)
else:
    t = Affine(1.0, 0, 229000.0, 0, -1.0, 899000.0)
prof = dict(driver="GTiff", height=side, width=side, count=1, dtype="float32", crs=crs, transform=t,
            nodata=float("nan"), tiled=True, blockxsize=512, blockysize=512, compress="deflate")
with rasterio.open(path, "w", **prof) as dst:
    dst.write(cost, 1)
"""

_RUN = r"""
import json, resource, sys, time
case, path, out = sys.argv[1], sys.argv[2], sys.argv[3]
t0 = time.perf_counter()
if case == "export":
    from geonav.pipeline.export import export_nav2
    export_nav2(path, out)
else:
    import numpy as np, rasterio
    from geonav.io.nav2 import write_pgm
    with rasterio.open(path) as ds:
        if case == "baseline-same":
            c = ds.read(1)
        else:  # baseline-warp: the grid export_nav2 chose, one GDAL warp
            from affine import Affine
            from rasterio.warp import Resampling, reproject
            f = json.load(open(sys.argv[4]))
            res = f["resolution_m"]
            t = Affine(res, 0, f["origin_x"], 0, -res, f["origin_y"] + f["height"] * res)
            c = np.full((f["height"], f["width"]), np.nan, np.float32)
            reproject(rasterio.band(ds, 1), c, dst_transform=t, dst_crs=f["crs_wkt"], resampling=Resampling.max,
                      dst_nodata=np.nan)
    grey = np.where(np.isnan(c), 205, np.where(c >= 45, 0, 254)).astype(np.uint8)
    write_pgm(out + ".pgm", grey)
dt = time.perf_counter() - t0
print(json.dumps({"s": dt, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _run(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, "-c", _RUN] + args, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    return json.loads(out.stdout.strip().splitlines()[-1])


def _median(args: list[str], repeat: int) -> tuple[float, float]:
    runs = [_run(args) for _ in range(repeat)]
    return statistics.median(r["s"] for r in runs), max(r["rss_mb"] for r in runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        print(f"cost raster {a.side} x {a.side} float32 ({a.side * a.side / 1e6:.0f} million pixels); "
              f"median of {a.repeat}")
        print(f"{'case':14s} {'export s':>9s} {'baseline s':>10s} {'ratio':>6s} {'export MB':>10s} {'baseline MB':>11s}")
        for case, crs in (("same grid", "EPSG:26986"), ("reprojected", "EPSG:4326")):
            path = os.path.join(tmp, f"cost_{crs[5:]}.tif")
            subprocess.run([sys.executable, "-c", _MAKE, str(a.side), path, crs], check=True,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
            out = os.path.join(tmp, f"nav2_{crs[5:]}")
            te, me = _median(["export", path, out], a.repeat)
            base = ["baseline-same", path, out + "_base"] if crs != "EPSG:4326" else \
                ["baseline-warp", path, out + "_base", os.path.join(out, "frame.json")]
            tb, mb = _median(base, a.repeat)
            print(f"{case:14s} {te:9.2f} {tb:10.2f} {te / tb:6.2f} {me:10.0f} {mb:11.0f}")


if __name__ == "__main__":
    main()
