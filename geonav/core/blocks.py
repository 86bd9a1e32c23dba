"""Where the classification engine computes: output grids, compute tiles, blocks and their halos (pure).

Two evaluation modes of a P x P patch network (P = 29 for the reference CNN):

``dense``
    one output per input pixel: output pixel ``(r, c)`` is the network applied to the window whose
    centre is input pixel ``(r, c)`` (top-left ``(r - P//2, c - P//2)``). The output grid *is* the
    input grid; the ``P//2``-pixel border is nodata.
``fast``
    the network at its natural stride 4 (the SDNN): output pixel ``(i, j)`` is the window with
    top-left input pixel ``(4i, 4j)``, centre ``(4i + P//2, 4j + P//2)``. The output grid is
    ``grid.decimated(4, offset_px=P//2)``, so every output pixel is centred on its window's centre.

The output is computed in **compute tiles** of ``tile_px x tile_px`` output pixels aligned on a global
grid of tiles. Every tile is evaluated with tensors of exactly the same shape (tiles at the raster's
edge are padded), so a pixel's value never depends on how the raster is cut into **blocks** (a block
is a rectangle of whole tiles): block-by-block output is byte-identical to whole-image output.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["MODES", "FAST_STEP_PX", "ModeGeometry", "output_grid", "plan_block_windows", "window_valid"]

MODES = ("dense", "fast")
#: Natural stride of the reference network (two stride-2 convolutions).
FAST_STEP_PX = 4


@dataclass(frozen=True)
class ModeGeometry:
    """How output pixels map to input windows for one mode.

    Attributes
    ----------
    mode : {"dense", "fast"}
    patch_px : int
        Window size P of the network (pixels, odd).
    tile_px : int
        Side of a compute tile in output pixels (a multiple of the step's phase count).
    """

    mode: str
    patch_px: int
    tile_px: int

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"mode {self.mode!r} is unknown; use one of {list(MODES)}")
        if self.patch_px < 1 or self.patch_px % 2 == 0:
            raise InputError(f"patch size {self.patch_px} px must be odd and positive")
        if self.tile_px < FAST_STEP_PX or self.tile_px % FAST_STEP_PX:
            raise InputError(f"compute tile of {self.tile_px} px must be a positive multiple of {FAST_STEP_PX}")

    @property
    def step_px(self) -> int:
        """Input pixels between neighbouring output pixels."""
        return 1 if self.mode == "dense" else FAST_STEP_PX

    @property
    def halo_px(self) -> int:
        return self.patch_px // 2

    @property
    def centre0_px(self) -> int:
        """Input row/col of the window centre of output pixel 0."""
        return 0 if self.mode == "dense" else self.halo_px

    def input_window(self, out_window: Window) -> Window:
        """Input pixels needed for ``out_window`` (halo included; may extend past the raster).

        Output rows ``i0 .. i0+h-1`` need input rows ``s*i0 + c0 - P//2 .. s*(i0+h-1) + c0 + P//2``.
        """
        s, c0, p = self.step_px, self.centre0_px, self.halo_px
        return Window(s * out_window.row_off + c0 - p, s * out_window.col_off + c0 - p,
                      s * (out_window.height - 1) + self.patch_px if out_window.height else 0,
                      s * (out_window.width - 1) + self.patch_px if out_window.width else 0)

    def tile_input_px(self) -> int:
        """Input side length of one compute tile."""
        return self.step_px * (self.tile_px - 1) + self.patch_px


def output_grid(grid: RasterGrid, geometry: ModeGeometry) -> RasterGrid:
    """The output grid of a mode on an input grid.

    Dense: the input grid itself. Fast: ``grid.decimated(4, offset_px=P//2)``; output pixel ``(i, j)``
    is centred on input pixel ``(4i + P//2, 4j + P//2)``.

    Raises
    ------
    InputError
        If the raster is smaller than one P x P window.
    """
    if grid.height < geometry.patch_px or grid.width < geometry.patch_px:
        raise InputError(f"raster of {grid.height}x{grid.width} px is smaller than the network's "
                         f"{geometry.patch_px}x{geometry.patch_px} window; use a larger image")
    if geometry.mode == "dense":
        return grid
    return grid.decimated(FAST_STEP_PX, offset_px=geometry.halo_px)


def plan_block_windows(out_height: int, out_width: int, *, block_px: int, tile_px: int) -> list[tuple[Window, Window]]:
    """Cut an output grid into blocks of whole compute tiles, row-major.

    Parameters
    ----------
    out_height, out_width : int
        Output grid size (pixels).
    block_px : int
        Wanted block side in output pixels; rounded up to a multiple of ``tile_px``.
    tile_px : int
        Compute tile side in output pixels.

    Returns
    -------
    list of (window, padded) pairs
        ``window`` is the block clipped to the grid (what gets written); ``padded`` is the same block
        extended to whole tiles (what gets computed; it may extend past the grid).
    """
    if block_px < 1:
        raise InputError(f"--block {block_px} must be a positive number of pixels, e.g. --block 512")
    bs = -(-block_px // tile_px) * tile_px
    out = []
    for r in range(0, out_height, bs):
        for c in range(0, out_width, bs):
            h = min(bs, out_height - r)
            w = min(bs, out_width - c)
            ph = -(-h // tile_px) * tile_px
            pw = -(-w // tile_px) * tile_px
            out.append((Window(r, c, h, w), Window(r, c, ph, pw)))
    return out


def window_valid(valid: np.ndarray, *, patch_px: int, step_px: int = 1) -> np.ndarray:
    """Which P x P windows lie entirely on valid pixels.

    Parameters
    ----------
    valid : ndarray of bool, shape (H, W)
        Input validity mask (H, W >= P).
    patch_px : int
        Window side P.
    step_px : int
        Stride between windows.

    Returns
    -------
    ndarray of bool, shape ((H - P) // step + 1, (W - P) // step + 1)
        Element ``(i, j)`` is True when the window with top-left ``(step*i, step*j)`` has no invalid pixel.
    """
    valid = np.asarray(valid, dtype=bool)
    h, w = valid.shape
    if h < patch_px or w < patch_px:
        raise InputError(f"mask of {h}x{w} px is smaller than the {patch_px}x{patch_px} window")
    bad = np.zeros((h + 1, w + 1), dtype=np.int32)
    np.cumsum(np.cumsum(~valid, axis=0, dtype=np.int32), axis=1, out=bad[1:, 1:])
    r = np.arange(0, h - patch_px + 1, step_px)
    c = np.arange(0, w - patch_px + 1, step_px)
    r1, c1 = r + patch_px, c + patch_px
    count = (bad[np.ix_(r1, c1)] - bad[np.ix_(r, c1)] - bad[np.ix_(r1, c)] + bad[np.ix_(r, c)])
    return count == 0
