"""Sparse images: compute tiles without one whole valid window cost no CNN work, and outputs do not change;
sparse files (blocks never written): their block layout is read as GDAL reports it, and classify, costmap and
rasterize skip the empty blocks, writing sparse outputs equal, where they overlap, to a run on a dense copy."""
import numpy as np
import pytest

from classify_helpers import make_bundle, patch_probs, read_all, smooth_image, write_image
from geonav.core.blocks import window_valid
from geonav.grid import Window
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


# --- sparse files: never-written blocks are not read, computed or written -------------------------------
import os  # noqa: E402

import rasterio  # noqa: E402
from rasterio.windows import Window as RioWindow  # noqa: E402

from conftest import MA_IMAGE, MA_LABELS  # noqa: E402


def _gdal_present(path):
    """Oracle: GDAL's own per-block ``BLOCK_SIZE_x_y`` items (a never-written block has none / 0)."""
    with rasterio.open(path) as ds:
        bh, bw = ds.block_shapes[0]
        ny, nx = -(-ds.height // bh), -(-ds.width // bw)
        out = np.zeros((ny, nx), bool)
        for b in range(1, ds.count + 1):
            for y in range(ny):
                for x in range(nx):
                    v = ds.get_tag_item(f"BLOCK_SIZE_{x}_{y}", "TIFF", bidx=b)
                    out[y, x] |= bool(v) and int(v) > 0
        return out


@pytest.mark.parametrize("layout", ["tiled", "striped", "bigtiff", "separate", "deflate"])
def test_data_coverage_reads_the_blocks_gdal_reports_as_written(tmp_path, layout):
    from geonav.io.sparse import data_coverage
    opts = dict(SPARSE_OK="TRUE")
    if layout in ("tiled", "bigtiff", "separate", "deflate"):
        opts.update(tiled=True, blockxsize=64, blockysize=64)
    if layout == "striped":
        opts.update(blockysize=16)
    if layout == "bigtiff":
        opts["BIGTIFF"] = "YES"
    if layout == "separate":
        opts["interleave"] = "band"
    if layout == "deflate":
        opts["compress"] = "deflate"
    p = tmp_path / "s.tif"
    with rasterio.open(p, "w", driver="GTiff", height=300, width=250, count=3, dtype="uint8", nodata=0,
                       crs="EPSG:32633", transform=rasterio.Affine(1, 0, 0, 0, -1, 0), **opts) as ds:
        ds.write(np.full((3, 40, 30), 9, np.uint8), window=RioWindow(70, 100, 30, 40))
        ds.write(np.full((1, 10, 10), 9, np.uint8), indexes=[2], window=RioWindow(200, 250, 10, 10))
    with rasterio.open(p) as ds:
        cov = data_coverage(ds)
        assert cov.block == tuple(ds.block_shapes[0])
    want = _gdal_present(p)
    np.testing.assert_array_equal(cov.present, want)
    assert 0 < want.sum() < want.size
    assert cov.any_in(Window(100, 70, 1, 1)) and not cov.any_in(Window(0, 0, 5, 5))


def _written_within(cov, px: int) -> bool:
    """Every written block of a coverage lies in the first ``px`` rows and columns."""
    rows, cols = np.nonzero(cov.present)
    return bool(rows.size) and rows.max() * cov.block[0] < px and cols.max() * cov.block[1] < px


def _sparse_pair(folder, side_px: int, copy_px: int):
    """The real tile in the corner of a ``side_px`` square sparse BigTIFF (the rest never written), and a
    ``copy_px`` square ordinary copy of the same corner."""
    with rasterio.open(MA_IMAGE) as src:
        a, t, crs = np.minimum(src.read(), 254), src.transform, src.crs
    prof = dict(driver="GTiff", count=3, dtype="uint8", nodata=255, crs=crs, transform=t, tiled=True,
                blockxsize=256, blockysize=256, compress="deflate")
    sparse, copy = folder / "sparse.tif", folder / "copy.tif"
    with rasterio.open(sparse, "w", height=side_px, width=side_px, SPARSE_OK="TRUE", BIGTIFF="YES", **prof) as ds:
        ds.write(a, window=RioWindow(0, 0, a.shape[2], a.shape[1]))
    full = np.full((3, copy_px, copy_px), 255, np.uint8)
    full[:, :a.shape[1], :a.shape[2]] = a
    with rasterio.open(copy, "w", height=copy_px, width=copy_px, **prof) as ds:
        ds.write(full)
    return sparse, copy


def test_a_sparse_bigtiff_costs_its_data_and_equals_the_same_run_on_a_copy_where_they_overlap(tmp_path, run_cli):
    """A 12 288 px square BigTIFF holding one 901 x 1182 px tile (the benchmark does 200 000 px in under a
    minute): classify --mode fast, costmap and rasterize skip its empty blocks and give, where the two
    overlap, exactly what they give on a 1536 px copy; outside, nodata that was never written."""
    from geonav.io.sparse import data_coverage
    from classify_helpers import write_calibrated_model
    from geonav import load_model
    sparse, copy = _sparse_pair(tmp_path, 12288, 1536)
    assert os.path.getsize(sparse) < 5 * 2 ** 20
    model = write_calibrated_model(tmp_path / "m.lrnav")
    bundle = load_model(model)
    res = {}
    for name, img in (("sparse", sparse), ("copy", copy)):
        res[name] = classify_image(bundle, img, tmp_path / f"{name}.probs.tif", mode="fast", device="cpu",
                                   cost_path=tmp_path / f"{name}.cost.tif", quicklook=True)
    assert res["sparse"].empty_blocks > 0.9 * (res["sparse"].empty_blocks + res["sparse"].n_blocks)
    assert res["sparse"].n_blocks == res["copy"].n_blocks - res["copy"].empty_blocks
    for kind in ("probs", "cost"):
        with rasterio.open(tmp_path / f"sparse.{kind}.tif") as s, rasterio.open(tmp_path / f"copy.{kind}.tif") as c:
            # the fast mode's output grid of an N px side is the same function of N for both (stride 4)
            assert s.transform == c.transform and s.shape[0] == s.shape[1] and c.shape[0] == c.shape[1]
            assert (12288 - 4 * s.shape[0]) == (1536 - 4 * c.shape[0]), (s.shape, c.shape)
            a = s.read(window=RioWindow(0, 0, c.width, c.height))
            np.testing.assert_array_equal(a.view(np.uint32), c.read().view(np.uint32))
            cov = data_coverage(s)  # the output is sparse too: only blocks near the data were written
            assert cov.present is not None and cov.present[0, 0] and _written_within(cov, 512)
            assert np.isnan(s.read(1, window=RioWindow(2000, 2000, 64, 64))).all()
            assert s.overviews(1)
        assert os.path.getsize(tmp_path / f"sparse.{kind}.tif") < 4 * os.path.getsize(tmp_path / f"copy.{kind}.tif")
    from geonav.pipeline.costmap import recompute_cost
    from geonav.config import CostProfile
    prof = CostProfile(weights={"building": 50.0, "road": -10.0, "grass": -5.0, "debris": 5.0}, c_unknown=20.0)
    for name in ("sparse", "copy"):
        recompute_cost(tmp_path / f"{name}.probs.tif", tmp_path / f"{name}.cost2.tif", prof, quicklook=False)
    with rasterio.open(tmp_path / "sparse.cost2.tif") as s, rasterio.open(tmp_path / "copy.cost2.tif") as c:
        np.testing.assert_array_equal(s.read(window=RioWindow(0, 0, c.width, c.height)).view(np.uint32),
                                      c.read().view(np.uint32))
    # rasterize: the same masks on the overlap, nodata (never written) elsewhere
    for name, img in (("sparse", sparse), ("copy", copy)):
        code, out, err = run_cli("rasterize", img, "--label", f"building={MA_LABELS}", "-o", tmp_path / f"{name}.m.tif",
                                 "--quicklook", tmp_path / f"{name}.m.png")
        assert code == 0, err
    with rasterio.open(tmp_path / "sparse.m.tif") as s, rasterio.open(tmp_path / "copy.m.tif") as c:
        np.testing.assert_array_equal(s.read(window=RioWindow(0, 0, c.width, c.height)), c.read())
        assert (s.read(1, window=RioWindow(5000, 5000, 100, 100)) == 255).all()
        assert _written_within(data_coverage(s), 2048)  # the blocks rasterize processed, none elsewhere
