"""Output grids, block plans and window validity (geonav.core.blocks)."""
import numpy as np
import pytest
from affine import Affine
from pyproj import CRS

from geonav.core.blocks import ModeGeometry, output_grid, plan_blocks, window_valid
from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

GRID = RasterGrid(100, 120, Affine(0.8, 0, 500000.0, 0, -0.8, 6000000.0), CRS.from_epsg(32633))


def test_dense_grid_is_input_grid_and_windows_are_centred():
    g = ModeGeometry("dense", 29, 32)
    assert output_grid(GRID, g) is GRID
    # output rows 0..31 need input rows -14..45
    assert g.input_window(Window(0, 32, 32, 32)) == Window(-14, 18, 60, 60)
    assert g.tile_input_px() == 60


def test_fast_grid_centres_each_output_on_its_window_centre():
    g = ModeGeometry("fast", 29, 8)
    out = output_grid(GRID, g)
    assert out.res == (3.2, 3.2)
    i, j = np.arange(out.height), np.arange(out.width)
    x, _ = out.xy(np.zeros_like(j), j)
    xi, _ = GRID.xy(np.zeros_like(j), 4 * j + 14)
    _, y = out.xy(i, np.zeros_like(i))
    _, yi = GRID.xy(4 * i + 14, np.zeros_like(i))
    assert np.allclose(x, xi) and np.allclose(y, yi)
    # output (i, j) reads input rows 4i .. 4i+28
    assert g.input_window(Window(2, 3, 1, 1)) == Window(8, 12, 29, 29)
    assert g.input_window(Window(0, 0, 8, 8)) == Window(0, 0, 57, 57)


def test_block_plan_covers_the_grid_once_with_whole_tiles():
    for block in (1, 32, 50, 64, 1000):
        plan = plan_blocks(100, 120, block_px=block, tile_px=32)
        cover = np.zeros((100, 120), dtype=int)
        for win, padded in plan:
            cover[win.slices] += 1
            assert padded.row_off == win.row_off and padded.col_off == win.col_off
            assert padded.height % 32 == 0 and padded.width % 32 == 0
            assert padded.height - win.height < 32 and padded.width - win.width < 32
            assert win.row_off % 32 == 0 and win.col_off % 32 == 0
        assert (cover == 1).all()
    assert len(plan_blocks(100, 120, block_px=1000, tile_px=32)) == 1
    assert len(plan_blocks(100, 120, block_px=64, tile_px=32)) == 4
    with pytest.raises(InputError):
        plan_blocks(100, 120, block_px=0, tile_px=32)


def test_window_valid_matches_brute_force():
    rng = np.random.default_rng(3)
    valid = rng.random((70, 66)) > 0.002
    for step in (1, 4):
        got = window_valid(valid, patch_px=29, step_px=step)
        rows = range(0, 70 - 29 + 1, step)
        cols = range(0, 66 - 29 + 1, step)
        want = np.array([[valid[r:r + 29, c:c + 29].all() for c in cols] for r in rows])
        assert got.shape == want.shape and (got == want).all()
        assert got.any() and not got.all()


def test_refusals():
    with pytest.raises(InputError, match="smaller than"):
        output_grid(RasterGrid(20, 200, GRID.transform, GRID.crs), ModeGeometry("dense", 29, 32))
    with pytest.raises(InputError, match="mode"):
        ModeGeometry("sparse", 29, 32)
    with pytest.raises(InputError, match="multiple of 4"):
        ModeGeometry("dense", 29, 30)
