"""Processing blocks: the one block planner, and where the classification engine computes (pure).

Vocabulary (one word, one meaning, across the code base):

processing block
    a rectangle of a raster read, computed and written at once (``block_px``, the ``block``
    option of the command line); planned here by :func:`plan_blocks` for classify, costmap and rasterize. Memory
    scales with it, never with the scene.
compute tile
    the fixed-shape square (``tile_px`` output pixels) the network evaluates inside a processing block.
GeoTIFF tile
    the internal tiling of an output file (``geotiff_tile_px``, :mod:`geonav.io.geotiff`); unrelated to
    the two above.
split block
    a square of the checkerboard that assigns pixels to train / test (``split_block_px``,
    :mod:`geonav.core.splits`).
search bound block
    a ``k x k`` cell of the router's coarse lower bound (``bound_block_px``, :mod:`geonav.core.astar`).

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
edge are padded), so a pixel's value never depends on how the raster is cut into **processing blocks**
(for classification a block is a rectangle of whole compute tiles): block-by-block output is
byte-identical to whole-image output.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geonav.errors import InputError
from geonav.grid import RasterGrid, Window

__all__ = ["MODES", "FAST_STEP_PX", "ModeGeometry", "output_grid", "plan_blocks", "window_valid", "output_shape",
           "read_array_window"]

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
        Window size P of the network (pixels, odd): the input an output pixel may depend on.
    tile_px : int
        Side of a compute tile in output pixels (a multiple of the step's phase count).
    mask_px : int, optional
        Side of the centred window that must be valid for an output to be valid (odd, <= P; default
        P: the reference network's rule). The context network uses 1: an output is valid where its own
        pixel is, whatever its context holds. Rasters smaller than this window are refused.
    """

    mode: str
    patch_px: int
    tile_px: int
    mask_px: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InputError(f"mode {self.mode!r} is unknown; use one of {list(MODES)}")
        if self.patch_px < 1 or self.patch_px % 2 == 0:
            raise InputError(f"patch size {self.patch_px} px must be odd and positive")
        if self.tile_px < FAST_STEP_PX or self.tile_px % FAST_STEP_PX:
            raise InputError(f"compute tile of {self.tile_px} px must be a positive multiple of {FAST_STEP_PX}")
        if self.mask_px is None:
            object.__setattr__(self, "mask_px", self.patch_px)
        if not (1 <= self.mask_px <= self.patch_px and self.mask_px % 2 == 1):
            raise InputError(f"validity window {self.mask_px} px must be odd and at most the {self.patch_px} px window")
        if self.mask_px != self.patch_px and self.mode != "dense":
            raise InputError("a validity window smaller than the network's window needs dense mode")

    def output_valid(self, valid: np.ndarray) -> np.ndarray:
        """Which outputs of a padded input block are valid: their ``mask_px`` window lies on valid pixels.

        ``valid`` is the validity of the block's input window (:meth:`input_window`); the result has one
        element per output pixel of the block."""
        if self.mask_px == self.patch_px:
            return window_valid(valid, patch_px=self.patch_px, step_px=self.step_px)
        off = self.halo_px - self.mask_px // 2
        return window_valid(valid[off:valid.shape[0] - off, off:valid.shape[1] - off], patch_px=self.mask_px)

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


def output_shape(height: int, width: int, geometry: ModeGeometry) -> tuple[int, int]:
    """``(rows, cols)`` of the output of a ``height x width`` input (see :func:`output_grid`).

    Raises
    ------
    InputError
        If the input is smaller than one P x P window.

    Examples
    --------
    >>> output_shape(100, 60, ModeGeometry("fast", 29, 64))
    (22, 12)
    """
    if height < geometry.mask_px or width < geometry.mask_px:
        raise InputError(f"raster of {width}x{height} px is smaller than the network's "
                         f"{geometry.mask_px}x{geometry.mask_px} window; use a larger image")
    if geometry.mode == "dense":
        return height, width
    h0 = geometry.halo_px
    return (height - 1 - h0) // FAST_STEP_PX + 1, (width - 1 - h0) // FAST_STEP_PX + 1


def output_grid(grid: RasterGrid, geometry: ModeGeometry) -> RasterGrid:
    """The output grid of a mode on an input grid.

    Dense: the input grid itself. Fast: ``grid.decimated(4, offset_px=P//2)``; output pixel ``(i, j)``
    is centred on input pixel ``(4i + P//2, 4j + P//2)``.

    Raises
    ------
    InputError
        If the raster is smaller than one P x P window.
    """
    if grid.height < geometry.mask_px or grid.width < geometry.mask_px:
        raise InputError(f"raster of {grid.width}x{grid.height} px is smaller than the network's "
                         f"{geometry.mask_px}x{geometry.mask_px} window; use a larger image")
    if geometry.mode == "dense":
        return grid
    return grid.decimated(FAST_STEP_PX, offset_px=geometry.halo_px)


def plan_blocks(out_height: int, out_width: int, *, block_px: int, tile_px: int = 1) -> list[tuple[Window, Window]]:
    """Cut a grid into processing blocks (of whole compute tiles), row-major: the one block planner.

    Parameters
    ----------
    out_height, out_width : int
        Grid size (pixels).
    block_px : int
        Wanted block side in pixels; rounded up to a multiple of ``tile_px``.
    tile_px : int
        Compute tile side in pixels (1: plain blocks of ``block_px``, the last ones clipped).

    Returns
    -------
    list of (window, padded) pairs
        ``window`` is the block clipped to the grid (what gets written); ``padded`` is the same block
        extended to whole tiles (what gets computed; it may extend past the grid).

    Raises
    ------
    InputError
        If ``block_px`` is not positive (``param="block_px"``).

    Examples
    --------
    >>> [w.slices for w, _ in plan_blocks(3, 5, block_px=4)]
    [(slice(0, 3, None), slice(0, 4, None)), (slice(0, 3, None), slice(4, 5, None))]
    >>> plan_blocks(10, 10, block_px=5, tile_px=4)[0]
    (Window(row_off=0, col_off=0, height=8, width=8), Window(row_off=0, col_off=0, height=8, width=8))
    """
    if block_px < 1:
        raise InputError(f"`block_px` {block_px} must be a positive number of pixels, e.g. `block_px` 512",
                         param="block_px")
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


def read_array_window(pixels: np.ndarray, valid: np.ndarray, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """A window of an in-memory image, boundless: the part outside the image is 0 and invalid.

    The in-memory twin of :func:`geonav.io.rasters.read_window` (same fill, same validity), so an
    array classified block by block gives the bytes of the same pixels read from a file.

    Parameters
    ----------
    pixels : ndarray, shape (C, H, W)
    valid : ndarray of bool, shape (H, W)
    window : Window
        May extend past the image on any side.

    Returns
    -------
    pixels : ndarray, shape (C, window.height, window.width), ``pixels.dtype``
    valid : ndarray of bool, shape (window.height, window.width)

    Examples
    --------
    >>> p, v = read_array_window(np.ones((1, 2, 2), np.uint8), np.ones((2, 2), bool), Window(-1, 0, 3, 2))
    >>> p[0].tolist(), v.tolist()
    ([[0, 0], [1, 1], [1, 1]], [[False, False], [True, True], [True, True]])
    """
    H, W = valid.shape
    out = np.zeros((pixels.shape[0], window.height, window.width), dtype=pixels.dtype)
    ok = np.zeros((window.height, window.width), dtype=bool)
    inner = window.intersection(Window(0, 0, H, W))
    if inner.height == 0 or inner.width == 0:
        return out, ok
    r0, c0 = inner.row_off - window.row_off, inner.col_off - window.col_off
    dst = (slice(r0, r0 + inner.height), slice(c0, c0 + inner.width))
    out[(slice(None),) + dst] = pixels[(slice(None),) + inner.slices]
    ok[dst] = valid[inner.slices]
    return out, ok
