"""GeoTIFF codecs for classify's float32 probability COGs: CPU time and size, same run.

Usage: ``.venv/bin/python benchmarks/bench_codecs.py [--side 2500]``

Classifies the ``--side`` px scene of ``bench_classify`` (dense, bf16 where supported) with the test
model, then copies its 4-band float32 probabilities, uncompressed, to a COG with each codec, on one
thread and on all cores, and prints wall time, process CPU time and size. (The choice made from it:
ZSTD level 1 without predictor for float32, with predictor 2 for uint8; docs/benchmarks.md, issue 14.)
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))

CODECS = [dict(compress="ZSTD", predictor="YES", level=1), dict(compress="ZSTD", predictor="NO", level=1),
          dict(compress="ZSTD", predictor="YES", level=3), dict(compress="DEFLATE", predictor="YES", level=1),
          dict(compress="LERC_ZSTD", max_z_error=0), dict(compress="LZW", predictor="YES"), dict(compress="NONE")]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--side", type=int, default=2500)
    args = ap.parse_args()
    import rasterio
    import rasterio.shutil
    import torch
    torch.set_num_threads(2)
    import bench_classify as bc
    from geonav.ml.precision import bf16_support
    from geonav.pipeline.classify import classify_image

    def cpu() -> float:
        t = os.times()
        return t.user + t.system

    with tempfile.TemporaryDirectory() as tmp:
        img = os.path.join(tmp, "scene.tif")
        bc.write_scene(img, args.side)
        prec = "bf16" if bf16_support("cpu")[0] else "fp32"
        classify_image(bc.bundle(), img, os.path.join(tmp, "p.tif"), precision=prec, quicklook=False, device="cpu")
        raw = os.path.join(tmp, "raw.tif")
        with rasterio.open(os.path.join(tmp, "p.tif")) as ds:
            a = ds.read()
            prof = dict(driver="GTiff", height=ds.height, width=ds.width, count=ds.count, dtype="float32",
                        crs=ds.crs, transform=ds.transform, tiled=True, blockxsize=512, blockysize=512)
        with rasterio.open(raw, "w", **prof) as d:
            d.write(a)
        print(f"{a.shape[0]} x {a.shape[1]} x {a.shape[2]} float32 probabilities, {a.nbytes / 1e6:.0f} MB raw")
        for opts in CODECS:
            for nt in ("1", "ALL_CPUS"):
                out = os.path.join(tmp, "o.tif")
                c0, t0 = cpu(), time.perf_counter()
                rasterio.shutil.copy(raw, out, driver="COG", blocksize=512, num_threads=nt, overviews="NONE", **opts)
                print(f"{str(opts):60s} threads {nt:8s} wall {time.perf_counter() - t0:.3f} s  "
                      f"CPU {cpu() - c0:.3f} s  {os.path.getsize(out) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
