"""Per-class label masks on a raster grid (pure: geometries and a grid in, arrays out).

API
---
- :class:`LabelSet` — class names in output order and, per class, an object array of shapely polygons
  already in the grid's CRS (built from files by :func:`geonav.io.vectors.read_labels`);
  :meth:`LabelSet.subset_bbox` picks the polygons of one block.
- :func:`burn_labels` ``(labels, grid, *, all_touched=False, valid=None) -> LabelMasks``.
- :class:`LabelMasks` — ``masks`` (K, H, W) bool in class order, ``class_names``, ``labelled`` (H, W)
  = any class, ``overspecified`` (H, W) = two or more classes, ``unlabelled`` = valid and no class,
  ``valid`` (H, W) image validity, :meth:`LabelMasks.single_class_index` for Method B sampling and
  :meth:`LabelMasks.fractions` for the summary table.

Burning follows GDAL's rule: a pixel belongs to a polygon when its *centre* lies inside
(``all_touched=False``), or when the polygon touches the pixel at all (``all_touched=True``). Each
geometry is tested only against the pixels of its own bounding box with :func:`shapely.contains_xy` on a
prepared geometry, so cost grows with the labelled area, not with the number of polygons times the image.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
import shapely

from geonav.errors import ClassNameError, InputError
from geonav.grid import RasterGrid

log = logging.getLogger(__name__)

__all__ = ["LabelSet", "LabelMasks", "burn_labels", "burn_geometries"]

ProgressFn = Callable[[float, float], None]


@dataclass(frozen=True)
class LabelSet:
    """Vector labels of K classes, in one CRS.

    Parameters
    ----------
    class_names : tuple of str
        Class names in output order (band order of the mask file).
    geometries : tuple of ndarray of shapely geometries
        ``geometries[k]`` holds the (multi)polygons of class ``class_names[k]``, lines and points already
        buffered. May be empty for a class.
    crs : pyproj.CRS or None
        CRS of the coordinates (the raster's CRS once read by :func:`geonav.io.vectors.read_labels`).
    sources : tuple of str
        Where each class came from (file and field/value), for messages.
    """

    class_names: tuple[str, ...]
    geometries: tuple[np.ndarray, ...]
    crs: object = None
    sources: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.class_names)
        if len(names) != len(self.geometries):
            raise InputError(f"{len(names)} class names for {len(self.geometries)} geometry lists")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ClassNameError(f"class name(s) {dup} given twice; class names must be unique")
        if not names:
            raise ClassNameError("no classes given; pass `classes` V=NAME,... or `label` NAME=FILE")
        object.__setattr__(self, "class_names", names)
        object.__setattr__(self, "geometries",
                           tuple(np.asarray(g, dtype=object).reshape(-1) for g in self.geometries))

    @property
    def by_class(self) -> dict[str, np.ndarray]:
        """``{class name: geometries}`` in class order."""
        return dict(zip(self.class_names, self.geometries))

    @property
    def counts(self) -> tuple[int, ...]:
        """Number of geometries per class."""
        return tuple(len(g) for g in self.geometries)

    @functools.cached_property
    def _trees(self) -> tuple[shapely.STRtree, ...]:
        return tuple(shapely.STRtree(g) for g in self.geometries)

    def subset_bbox(self, bounds: tuple[float, float, float, float]) -> "LabelSet":
        """The geometries whose envelope meets ``bounds = (minx, miny, maxx, maxy)`` (an STRtree query).

        Used for block-by-block burning: ``burn_labels(labels.subset_bbox(g.bounds), g)`` on a block grid
        ``g`` gives the same pixels as burning everything.
        """
        box = shapely.box(*bounds)
        geoms = tuple(g[np.sort(tree.query(box))] for g, tree in zip(self.geometries, self._trees))
        return LabelSet(self.class_names, geoms, crs=self.crs, sources=self.sources)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(minx, miny, maxx, maxy)`` of all geometries; NaN when there are none."""
        allg = np.concatenate(self.geometries) if self.geometries else np.empty(0, dtype=object)
        if allg.size == 0:
            return (np.nan,) * 4
        b = shapely.bounds(allg)
        return (float(np.nanmin(b[:, 0])), float(np.nanmin(b[:, 1])),
                float(np.nanmax(b[:, 2])), float(np.nanmax(b[:, 3])))


@dataclass(frozen=True)
class LabelMasks:
    """Burned class masks on a grid.

    Attributes
    ----------
    masks : ndarray of bool, shape (K, H, W)
        ``masks[k]`` is True where class ``class_names[k]`` covers the pixel (False outside ``valid``).
    class_names : tuple of str
    valid : ndarray of bool, shape (H, W)
        Image validity (True where the image has data). All True when unknown.
    """

    masks: np.ndarray
    class_names: tuple[str, ...]
    valid: np.ndarray

    def __post_init__(self) -> None:
        if self.masks.ndim != 3 or self.masks.shape[0] != len(self.class_names):
            raise InputError(f"masks of shape {self.masks.shape} do not match {len(self.class_names)} classes")
        if self.valid.shape != self.masks.shape[1:]:
            raise InputError(f"valid mask {self.valid.shape} does not match masks {self.masks.shape[1:]}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.masks.shape[1:]

    @property
    def labelled(self) -> np.ndarray:
        """(H, W) bool: at least one class covers the pixel."""
        return self.masks.any(axis=0)

    @property
    def overspecified(self) -> np.ndarray:
        """(H, W) bool: two or more classes cover the pixel."""
        return self.masks.sum(axis=0, dtype=np.int16) >= 2

    @property
    def unlabelled(self) -> np.ndarray:
        """(H, W) bool: valid pixel that no class covers."""
        return self.valid & ~self.labelled

    def single_class_index(self) -> np.ndarray:
        """(H, W) int16: the class index where exactly one class covers a valid pixel, else -1.

        Unlabelled, over-specified and invalid pixels are -1 (Method B discards them).
        """
        count = self.masks.sum(axis=0, dtype=np.int16)
        idx = np.argmax(self.masks, axis=0).astype(np.int16)
        idx[(count != 1) | ~self.valid] = -1
        return idx

    def fractions(self) -> dict[str, float]:
        """Fraction of *valid* pixels per class, plus ``unlabelled`` and ``overspecified``."""
        n = max(int(self.valid.sum()), 1)
        out = {name: float(self.masks[k].sum()) / n for k, name in enumerate(self.class_names)}
        out["unlabelled"] = float(self.unlabelled.sum()) / n
        out["overspecified"] = float((self.overspecified & self.valid).sum()) / n
        return out


def burn_labels(labels: LabelSet | Mapping[str, Sequence], grid: RasterGrid, *, all_touched: bool = False,
                valid: np.ndarray | None = None, progress: ProgressFn | None = None) -> LabelMasks:
    """Burn labels into one boolean mask per class on ``grid``.

    Parameters
    ----------
    labels : LabelSet or mapping of class name to shapely geometries
        Geometries in ``grid.crs`` (polygons; lines/points must be buffered first).
    grid : RasterGrid
    all_touched : bool, keyword-only
        False: a pixel is burned when its centre is inside (GDAL's default). True: when the geometry
        touches the pixel at all.
    valid : ndarray of bool, shape (H, W), optional
        Image validity; masks are cleared where False.
    progress : callable(done, total), optional
        Called after each class.

    Returns
    -------
    LabelMasks

    Raises
    ------
    InputError
        ``valid`` has the wrong shape.

    Examples
    --------
    >>> from affine import Affine
    >>> from pyproj import CRS
    >>> from shapely.geometry import box
    >>> from geonav import RasterGrid, burn_labels
    >>> grid = RasterGrid(10, 10, Affine(1.0, 0, 0, 0, -1.0, 10.0), CRS.from_epsg(32633))
    >>> masks = burn_labels({"pond": [box(2, 2, 6, 5)]}, grid)    # x 2..6, y 2..5: 4 x 3 pixel centres
    >>> masks.class_names, int(masks.masks[0].sum()), masks.masks[0][5:8, 2:6].all()
    (('pond',), 12, np.True_)
    """
    if isinstance(labels, LabelSet):
        names, geoms = labels.class_names, labels.geometries
    else:
        names = tuple(labels)
        geoms = tuple(np.asarray(list(labels[n]), dtype=object) for n in names)
    if valid is None:
        valid = np.ones(grid.shape, dtype=bool)
    else:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != grid.shape:
            raise InputError(f"valid mask shape {valid.shape} does not match grid {grid.shape}")
    masks = np.zeros((len(names),) + grid.shape, dtype=bool)
    for k, g in enumerate(geoms):
        masks[k] = burn_geometries(g, grid, all_touched=all_touched)
        if progress is not None:
            progress(k + 1, len(names))
    masks &= valid[None]
    return LabelMasks(masks=masks, class_names=tuple(names), valid=valid)


def burn_geometries(geometries: Sequence, grid: RasterGrid, *, all_touched: bool = False) -> np.ndarray:
    """Union of geometries as an (H, W) bool mask on ``grid`` (see :func:`burn_labels`)."""
    out = np.zeros(grid.shape, dtype=bool)
    geoms = np.asarray(list(geometries) if not isinstance(geometries, np.ndarray) else geometries,
                       dtype=object).reshape(-1)
    if geoms.size == 0:
        return out
    geoms = geoms[~(shapely.is_missing(geoms) | shapely.is_empty(geoms))]
    if geoms.size == 0:
        return out
    t = grid.transform
    H, W = grid.shape
    bounds = shapely.bounds(geoms)
    # fractional pixel coordinates of each bounding box (north-up: independent axes)
    cx = (bounds[:, [0, 2]] - t.c) / t.a
    ry = (bounds[:, [1, 3]] - t.f) / t.e
    c_lo, c_hi = cx.min(axis=1), cx.max(axis=1)
    r_lo, r_hi = ry.min(axis=1), ry.max(axis=1)
    if all_touched:
        c0 = np.floor(c_lo); c1 = np.floor(c_hi); r0 = np.floor(r_lo); r1 = np.floor(r_hi)
    else:  # pixel centres col+0.5 inside [lo, hi]
        c0 = np.ceil(c_lo - 0.5); c1 = np.floor(c_hi - 0.5); r0 = np.ceil(r_lo - 0.5); r1 = np.floor(r_hi - 0.5)
    c0 = np.clip(c0, 0, W - 1).astype(np.int64); c1 = np.clip(c1, -1, W - 1).astype(np.int64)
    r0 = np.clip(r0, 0, H - 1).astype(np.int64); r1 = np.clip(r1, -1, H - 1).astype(np.int64)
    inside_grid = (c_hi >= 0) & (c_lo <= W) & (r_hi >= 0) & (r_lo <= H) & (c1 >= c0) & (r1 >= r0)
    for i in np.flatnonzero(inside_grid):
        g = geoms[i]
        if not shapely.is_prepared(g):
            shapely.prepare(g)
        rows = np.arange(r0[i], r1[i] + 1)
        cols = np.arange(c0[i], c1[i] + 1)
        xs = t.a * (cols + 0.5) + t.c
        ys = t.e * (rows + 0.5) + t.f
        X, Y = np.meshgrid(xs, ys)
        hit = shapely.contains_xy(g, X, Y)
        if all_touched:
            hit |= _touched_near_boundary(g, t, rows, cols, skip=hit)
        out[r0[i]:r1[i] + 1, c0[i]:c1[i] + 1] |= hit
    return out


def _touched_near_boundary(geom, t, rows: np.ndarray, cols: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """Pixels of the (rows x cols) block whose square overlaps ``geom`` along its outline.

    The outline is densified to quarter-pixel steps; every pixel it crosses then holds a vertex or
    neighbours a vertex's pixel, so only those 3x3 neighbourhoods are tested exactly against pixel boxes.
    A pixel counts when its interior meets the polygon's (intersects and does not merely touch), as in
    GDAL: a pixel that only shares an edge or a corner with the polygon is not burned. Pixels in ``skip``
    (already burned by their centre) are not tested.
    """
    h, w = len(rows), len(cols)
    hit = np.zeros((h, w), dtype=bool)
    step = 0.25 * min(abs(t.a), abs(t.e))
    xy = shapely.get_coordinates(shapely.segmentize(shapely.boundary(geom), step))
    if xy.size == 0:
        return hit
    vc = np.floor((xy[:, 0] - t.c) / t.a).astype(np.int64) - cols[0]
    vr = np.floor((xy[:, 1] - t.f) / t.e).astype(np.int64) - rows[0]
    ok = (vr >= -1) & (vr <= h) & (vc >= -1) & (vc <= w)
    vr, vc = vr[ok] + 2, vc[ok] + 2          # into a frame padded by 2: neighbours never fall off
    cand = np.zeros((h + 4, w + 4), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            cand[vr + dr, vc + dc] = True
    cand = cand[2:h + 2, 2:w + 2] & ~skip
    ri, ci = np.nonzero(cand)
    if ri.size == 0:
        return hit
    x0 = t.c + t.a * cols[ci]; x1 = x0 + t.a
    y0 = t.f + t.e * rows[ri]; y1 = y0 + t.e
    boxes = shapely.box(np.minimum(x0, x1), np.minimum(y0, y1), np.maximum(x0, x1), np.maximum(y0, y1))
    hit[ri, ci] = shapely.intersects(geom, boxes) & ~shapely.touches(geom, boxes)
    return hit
