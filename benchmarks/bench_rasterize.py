"""Label burning: geonav.core.masks.burn_labels (pure shapely) against rasterio.features.rasterize (GDAL).

Run: ``.venv/bin/python benchmarks/bench_rasterize.py`` (about 10 s). Prints, per sample tile and mode,
the median time of both and whether the masks agree pixel for pixel.
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import rasterio.features

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonav.core.masks import burn_labels  # noqa: E402
from geonav.io.rasters import open_raster  # noqa: E402
from geonav.io.vectors import read_labels  # noqa: E402

S = ROOT / "sample_tiles"
CASES = [
    ("massachusetts 1182x901, 405 buildings", S / "massachusetts-buildings" / "22978945_15.tif",
     dict(label_files=[f"building={S / 'massachusetts-buildings' / 'buildings_22978945_15.gpkg'}"])),
    ("nb-aerial 2of2 326x482, 4 classes", S / "nb-aerial" / "23322E759967N_clipped_1m_2of2.tif",
     dict(path=S / "nb-aerial" / "BakerLake_2017_clipped.gpkg", class_field="Cinqclasses",
          classes="1=forest,2=water,3=road,4=building")),
]


def _median_s(fn, repeat: int = 7) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    print(f"{'case':40s} {'mode':12s} {'geonav s':>9s} {'rasterio s':>10s} {'ratio':>6s}  equal")
    for name, image, spec in CASES:
        with open_raster(image) as src:
            grid = src.grid
        labels = read_labels(grid, **spec)
        for at in (False, True):
            ours = burn_labels(labels, grid, all_touched=at).masks

            def gdal():
                return np.stack([rasterio.features.rasterize(((g, 1) for g in geoms), out_shape=grid.shape,
                                                             transform=grid.transform, all_touched=at)
                                 for geoms in labels.geometries]).astype(bool)

            equal = bool((gdal() == ours).all())
            t_ours = _median_s(lambda: burn_labels(labels, grid, all_touched=at))
            t_gdal = _median_s(gdal)
            mode = "all-touched" if at else "centres"
            print(f"{name:40s} {mode:12s} {t_ours:9.4f} {t_gdal:10.4f} {t_ours / t_gdal:6.1f}  {equal}")


if __name__ == "__main__":
    main()
