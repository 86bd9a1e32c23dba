"""``batch`` on any image type (issue 11): value range and ``--rescale``, per-image models, GSD.

The tiles are the real Massachusetts crop of :mod:`test_batch` cut in 4 (and a uint16 copy, x16).
Oracles: ``classify`` of the merged image (the uint8 original, the merged uint16 copy with the same
``rescale``, or the merged image resampled by ``classify`` to a 2 m model's GSD), numpy's band means of
the merged image for a per-image model. Each group's input is decided once on the VRT of all its tiles
(and resampled as one mosaic), so the tiles equal the merged image's classification (seams included)
even where the normalisation depends on the whole image (``auto``, per-image).
"""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import rasterio

from classify_helpers import write_calibrated_model, write_x16_copy
from test_batch import PROFILE, cluster, cut_tiles, read_bits  # noqa: F401 (cluster: the module-scoped fixture)

from geonav import load_model, save_model
from geonav.pipeline.batch import run_batch
from geonav.pipeline.classify import classify_image




@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("batchimg")
    model = write_calibrated_model(root / "model.lrnav")
    merged, tiles = cut_tiles(root / "in")
    merged16 = write_x16_copy(merged, root / "in16" / "merged16.tif")
    tiles16 = [write_x16_copy(t, root / "in16" / "tiles" / Path(t).name) for t in tiles]
    return root, str(model), merged, merged16, tiles16


def _classify(model, image, out, **kw):
    classify_image(load_model(model), image, out, mode="fast", device="cpu", quicklook=False, **kw)
    return out


def _records(outdir) -> dict[str, dict]:
    lines = [json.loads(x) for x in (Path(outdir) / "manifest.jsonl").read_text().splitlines() if x.strip()]
    return {r["name"]: r for r in lines if r.get("kind") == "tile"}


def test_uint16_tiles_refused_then_rescaled_once_per_mosaic(data, cluster, run_cli, tmp_path):
    root, model, merged, merged16, tiles16 = data
    d = tmp_path / "out"
    code, out, err = run_cli("batch", model, root / "in16" / "tiles", "-o", d, "--scheduler", cluster)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "band 1 holds values" in lines[0] and "--rescale" in lines[0], err
    assert "the 4 tiles of group g1" in lines[0] and not d.exists()  # refused before anything is written

    # auto: the uint16 mosaic's percentiles, decided once on the whole group = classify of the merged copy
    code, out, err = run_cli("batch", model, root / "in16" / "tiles", "-o", d, "--scheduler", cluster,
                             "--mode", "fast", "--rescale", "auto", "--precision", "fp32")
    assert code == 0 and "4 tile(s) done" in out, out + err
    ref = _classify(model, merged16, tmp_path / "auto.tif", rescale="auto")
    a, b = read_bits(ref), read_bits(d / "probs.vrt")
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]  # bit for bit, seams included
    recs = _records(d)
    assert {r["rescale"] for r in recs.values()} == {"auto"} and len({r["norm"] for r in recs.values()}) == 1

    # the factor 1/16 gives the uint8 original's probabilities; a resume with another rescale redoes every tile
    res = run_batch(model, [str(root / "in16" / "tiles")], d, profile=PROFILE, mode="fast", scheduler=cluster,
                    rescale="0.0625")
    assert res.ok and sorted(res.done) == ["t00", "t01", "t10", "t11"] and not res.skipped
    ref8 = _classify(model, merged, tmp_path / "u8.tif")
    with rasterio.open(ref8) as r, rasterio.open(d / "probs.vrt") as v:
        want, got = r.read(), v.read()
    assert np.array_equal(np.isnan(got), np.isnan(want)) and np.isfinite(want).mean() > 0.5
    np.testing.assert_allclose(got, want, atol=2e-5, equal_nan=True)
    res = run_batch(model, [str(root / "in16" / "tiles")], d, profile=PROFILE, mode="fast", scheduler=cluster,
                    rescale="0.0625")
    assert res.ok and not res.done and len(res.skipped) == 4  # same rescale: nothing to redo


def test_per_image_model_normalises_the_whole_mosaic_like_the_merged_image(data, cluster, tmp_path):
    root, model, merged, _, _ = data
    b = load_model(model)
    b.normalisation, b.mean, b.std = "per-image", np.zeros(3), np.ones(3)
    save_model(tmp_path / "pi.lrnav", b)
    d = tmp_path / "out"
    tiles = root / "in" / "tiles"
    res = run_batch(tmp_path / "pi.lrnav", [str(tiles)], d, profile=PROFILE, mode="fast", scheduler=cluster)
    assert res.ok and len(res.done) == 4
    ref = _classify(tmp_path / "pi.lrnav", merged, tmp_path / "ref.tif")
    a, got = read_bits(ref), read_bits(d / "probs.vrt")
    assert np.array_equal(a[0], got[0])  # bit for bit: one set of statistics for the whole mosaic
    with rasterio.open(merged) as ds:  # oracle: numpy's band means of the merged image's valid pixels
        x = ds.read().astype(np.float64)
        valid = ds.dataset_mask() > 0
    norm = {json.dumps(r["normalisation"]) for r in _records(d).values()}
    assert len(norm) == 1
    mean = json.loads(norm.pop())["mean"]
    np.testing.assert_allclose(mean, [x[i][valid].mean() for i in range(3)], rtol=1e-7)
    # one tile alone is its own mosaic: other statistics, so other probabilities (and recorded as such)
    one = tmp_path / "one"
    shutil.copytree(tiles, one, ignore=shutil.ignore_patterns("t0[1]*", "t1*"))
    res = run_batch(tmp_path / "pi.lrnav", [str(one)], tmp_path / "out1", profile=PROFILE, mode="fast",
                    scheduler=cluster)
    assert res.ok and res.done == ["t00"]
    assert _records(tmp_path / "out1")["t00"]["norm"] != _records(d)["t00"]["norm"]


@pytest.mark.parametrize("mode, tile_px", [("dense", 16), ("fast", None)])
def test_tiles_at_another_gsd_are_resampled_as_classify_resamples_the_merged_image(data, cluster, tmp_path, mode,
                                                                                    tile_px):
    """A 2 m model on the 1 m tiles: the group is resampled as one mosaic (GDAL's warper over its VRT), its
    output tiles on that grid equal classify of the merged image (which resamples it the same way)."""
    root, model, merged, *_ = data
    b = load_model(model)
    b.gsd_m = 2.0
    save_model(tmp_path / "m2.lrnav", b)
    d = tmp_path / "out"
    res = run_batch(tmp_path / "m2.lrnav", [str(root / "in" / "tiles")], d, profile=PROFILE, mode=mode,
                    tile_px=tile_px, scheduler=cluster)
    assert res.ok and sorted(res.done) == ["t00", "t01", "t10", "t11"], res.failed
    assert re.search(r"resampled from 0\.999\d* m pixels to the model's 2 m GSD\), 100x80 px", res.groups[0])
    classify_image(load_model(tmp_path / "m2.lrnav"), merged, tmp_path / "ref.tif", mode=mode, tile_px=tile_px,
                   device="cpu", quicklook=False)
    a, got = read_bits(tmp_path / "ref.tif"), read_bits(d / "probs.vrt")
    assert a[0].shape == got[0].shape and a[1].almost_equals(got[1])
    assert np.array_equal(a[0], got[0])  # bit for bit, seams included
    with rasterio.open(tmp_path / "ref.tif") as ds:
        step = 4 if mode == "fast" else 1  # fast: one output per 4 input pixels
        assert np.isfinite(ds.read()).mean() > 0.1 and abs(ds.res[0] - 2.0 * step) < 0.01 * step


def test_tiles_at_another_gsd_with_no_resample_are_refused_naming_gdalwarp(data, run_cli, tmp_path):
    root, model, *_ = data
    b = load_model(model)
    b.gsd_m = 2.0
    save_model(tmp_path / "m2.lrnav", b)
    d = tmp_path / "out"
    code, out, err = run_cli("batch", tmp_path / "m2.lrnav", root / "in" / "tiles", "-o", d, "--no-resample")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and not d.exists(), err
    m = re.search(r"group g1 .*: a GSD of 0\.999 m, but the model was trained at 2 m and resampling is switched "
                  r"off \(--no-resample\); allow it, or resample the tiles first \(gdalwarp -r average -tr ([\d.]+) "
                  r"([\d.]+) -tap ", lines[0])
    assert m and all(abs(float(v) - 2.0) < 0.01 for v in m.groups()), lines[0]  # 2 ground m in CRS units
