"""The coverage raster of Routing from imagery (``route_from_image``): which processing blocks were classified, and a quicklook.

One pixel per processing block of the cost grid (``block_px`` cost-grid pixels square; the last row and
column of blocks may reach past the image): 0 not classified, 1 classified by this run, 2 taken from
the block cache. The quicklook PNG beside it shows the image, the classified blocks tinted (orange:
this run, blue: from the cache) and the route in red.
"""
from __future__ import annotations

import os

import numpy as np
from affine import Affine

from geonav.grid import RasterGrid

__all__ = ["coverage_grid", "write_coverage"]

_COLORS = {1: (255, 140, 0), 2: (60, 120, 255)}


def coverage_grid(grid: RasterGrid, block_px: int) -> RasterGrid:
    """The grid whose pixel ``(bi, bj)`` is processing block ``(bi, bj)`` of ``grid``."""
    return RasterGrid(-(-grid.height // block_px), -(-grid.width // block_px),
                      grid.transform @ Affine.scale(block_px), grid.crs)


def write_coverage(path: str | os.PathLike, status: np.ndarray, grid: RasterGrid, block_px: int, source, geometry,
                   route, *, rounds: np.ndarray | None = None, per_round: list | None = None, quicklook: bool = True,
                   max_side_px: int = 1500) -> tuple[str, str | None]:
    """Write the coverage GeoTIFF (atomically) and, optionally, ``<path stem>.png``.

    Parameters
    ----------
    path : path-like
    status : ndarray of uint8, shape (n_block_rows, n_block_cols)
        0 / 1 / 2 per block (see the module docstring).
    grid : RasterGrid
        The cost grid.
    block_px : int
    source : RasterSource
        The open image (for the quicklook's background).
    geometry : ModeGeometry
        Maps cost-grid pixels to image pixels (fast mode: stride 4).
    route : Route, optional
        Drawn on the quicklook.
    rounds : ndarray of uint16, same shape as ``status``, optional
        The search round after which each block was classified (0: before the first search, or not
        classified): a second band ``round``.
    per_round : list of dict, optional
        One entry per search round (blocks, classify and search seconds): the ``lrnav_rounds`` tag (JSON).

    Returns
    -------
    (tif path, png path or None)
    """
    from geonav.io.geotiff import write_geotiff

    path = os.fspath(path)
    cgrid = coverage_grid(grid, block_px)
    share = float((status > 0).mean()) if status.size else 0.0
    tags = {"lrnav_coverage": "0 not classified, 1 classified by this run, 2 from the block cache",
            "lrnav_block_px": block_px, "lrnav_blocks_share": f"{share:.5f}"}
    if rounds is None:
        write_geotiff(path, status[None].astype(np.uint8), cgrid, band_names=["classified"], tags=tags)
    else:
        import json
        tags["lrnav_round"] = "band 2: the search round after which the block was classified (0: before the first)"
        if per_round is not None:
            tags["lrnav_rounds"] = json.dumps(per_round, separators=(",", ":"))
        bands = np.stack([status.astype(np.uint16), np.where(status > 0, rounds, 0).astype(np.uint16)])
        write_geotiff(path, bands, cgrid, band_names=["classified", "round"], tags=tags)
    if not quicklook:
        return path, None
    from geonav.io.quicklook import read_preview, save_quicklook

    rgb, valid, step = read_preview(source, max_side_px=max_side_px)
    s, c0 = geometry.step_px, geometry.centre0_px
    rr = (np.arange(rgb.shape[1]) * step - c0) // s // block_px
    cc = (np.arange(rgb.shape[2]) * step - c0) // s // block_px
    rr = np.clip(rr, 0, status.shape[0] - 1)
    cc = np.clip(cc, 0, status.shape[1] - 1)
    st = status[np.ix_(rr, cc)]
    overlays = [(st == v, col, 0.45) for v, col in _COLORS.items()]
    lines = []
    pts = []
    if route is not None:
        r_in = (np.asarray(route.rows) * s + c0) / step
        c_in = (np.asarray(route.cols) * s + c0) / step
        lines.append((r_in, c_in, (230, 0, 0), 2))
        pts = [(float(r_in[0]), float(c_in[0])), (float(r_in[-1]), float(c_in[-1]))]
    png = os.path.splitext(path)[0] + ".png"
    save_quicklook(png, rgb, overlays, lines=lines, points=pts, invalid=~valid,
                   legend=[("classified", _COLORS[1]), ("from cache", _COLORS[2]), ("route", (230, 0, 0))],
                   title=f"classified {100 * share:.1f} % of the blocks")
    return path, png
