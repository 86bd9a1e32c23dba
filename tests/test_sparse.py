"""Sparse images: compute tiles without one whole valid window cost no CNN work, and outputs do not change."""
import numpy as np
import pytest

from classify_helpers import make_bundle, patch_probs, read_all, smooth_image, write_image
from geonav.core.blocks import window_valid
from geonav.pipeline.classify import BlockEngine, classify_image


@pytest.mark.parametrize("mode,tile_px", [("dense", 32), ("fast", 8)])
def test_all_nodata_compute_tiles_are_skipped_and_outputs_are_unchanged(tmp_path, mode, tile_px):
    bundle = make_bundle(0)
    orig = smooth_image(120, 200, seed=2)
    orig[orig == 0] = 1
    data = orig.copy()
    data[:, :, :130] = 0                                 # nodata everywhere but a strip on the right...
    data[:, 40:80, 20:60] = orig[:, 40:80, 20:60]        # ...and one island of data
    path = write_image(tmp_path / "sparse.tif", data, nodata=0)
    engine = BlockEngine(bundle, mode=mode, device="cpu", tile_px=tile_px)
    classify_image(bundle, path, tmp_path / "p.tif", mode=mode, block_px=64, engine=engine, quicklook=False)
    probs, *_ = read_all(tmp_path / "p.tif")
    # oracle for the skip count: compute tiles (on the output grid) holding a window of only valid pixels
    step = 1 if mode == "dense" else 4
    valid = (data != 0).any(axis=0)
    pad = np.zeros((valid.shape[0] + 200, valid.shape[1] + 200), bool)
    off = 0 if mode == "fast" else 14
    pad[off:off + valid.shape[0], off:off + valid.shape[1]] = valid
    ok = window_valid(pad, patch_px=29, step_px=step)[:probs.shape[1], :probs.shape[2]]
    tiles = [(r, c) for r in range(0, probs.shape[1], tile_px) for c in range(0, probs.shape[2], tile_px)]
    want_run = sum(bool(ok[r:r + tile_px, c:c + tile_px].any()) for r, c in tiles)
    assert engine.tiles_computed == want_run and engine.tiles_skipped == len(tiles) - want_run
    assert engine.tiles_skipped >= len(tiles) // 3
    # outputs: NaN exactly where the window touches nodata; the patch network elsewhere
    np.testing.assert_array_equal(np.isnan(probs[0]), ~ok)
    rr, cc = np.nonzero(ok)
    pick = np.random.default_rng(0).choice(len(rr), 30, replace=False)
    c0 = 0 if mode == "dense" else 14  # input pixel at the centre of output pixel 0
    rows, cols = rr[pick] * step + c0, cc[pick] * step + c0
    np.testing.assert_allclose(probs[:, rr[pick], cc[pick]].T, patch_probs(bundle, data, rows, cols), atol=1e-5)
