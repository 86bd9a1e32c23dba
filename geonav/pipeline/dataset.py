"""``dataset``: images + labels -> a Method A / Method B training set with disjoint splits.

Chains, per image: :func:`geonav.io.rasters.open_raster` (pixels, validity),
:func:`geonav.io.vectors.read_labels` + :func:`geonav.core.masks.burn_labels` (or
:func:`geonav.io.maskfile.read_masks_tif` for a masks GeoTIFF from ``rasterize``),
:func:`geonav.core.splits.split_regions` and the rules of :mod:`geonav.core.sampling`; then, over all
images, :mod:`geonav.core.selection` draws the patches, :func:`geonav.core.patches.cut_patches` cuts
them, and :func:`geonav.io.datasetfile.write_dataset` writes the file. One
``numpy.random.Generator(seed)`` drives every random choice, in a fixed order, so the same inputs
and seed give a byte-identical file.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

import geonav
from geonav.core.masks import burn_labels
from geonav.core.patches import band_stats, cut_patches
from geonav.core.sampling import (REASONS_A, REASONS_B, Candidates, candidates_method_a, candidates_method_b,
                                  check_patch_px)
from geonav.core.selection import Selection, select_method_a, select_method_b
from geonav.core.splits import SPLIT_NAMES, SplitSpec, assign_image_splits, split_regions
from geonav.errors import ClassNameError, InputError
from geonav.grid import RasterGrid
from geonav.io.datasetfile import FORMAT, VERSION, TrainingSet, write_dataset

log = logging.getLogger(__name__)

__all__ = ["ImagePair", "image_split_codes", "pairs_from_list", "pairs_from_folder", "ClassOptions", "DatasetConfig", "DatasetBuild", "build_dataset", "make_dataset",
           "is_mask_file"]

ProgressFn = Callable[[float, float], None]
_MASK_EXT = (".tif", ".tiff", ".vrt")


def is_mask_file(path: str | os.PathLike) -> bool:
    """True if ``path`` names a raster (taken as a masks GeoTIFF from ``rasterize``), not vector labels."""
    return os.fspath(path).lower().endswith(_MASK_EXT)


@dataclass(frozen=True)
class ImagePair:
    """One image and its labels: a vector file (read with the class options), a masks GeoTIFF
    (``rasterize`` output), a label raster on the image's grid (with a value map in ``classes``), or None
    (the ``label NAME=FILE`` files of the class options). ``area`` names the area the image shows
    (default: the image's file name without its extension)."""

    image: str
    labels: str | None = None
    area: str | None = None
    class_field: str | None = None  # this pair's own class field and value map (labels of another schema)
    classes: str | None = None

    @property
    def area_name(self) -> str:
        return self.area or os.path.splitext(os.path.basename(os.fspath(self.image)))[0]


def pairs_from_list(path: str | os.PathLike) -> list[ImagePair]:
    """The pairs of a list file (``IMAGE LABELS [AREA]`` per line; :mod:`geonav.io.pairlist`)."""
    from geonav.io.pairlist import read_pair_list
    return [ImagePair(i, l, a, f, c) for i, l, a, f, c in read_pair_list(path)]


def pairs_from_folder(folder: str | os.PathLike) -> list[ImagePair]:
    """The pairs of a folder of images with their labels beside them (:mod:`geonav.io.pairlist`)."""
    from geonav.io.pairlist import scan_pair_folder
    return [ImagePair(i, l) for i, l in scan_pair_folder(folder)]


def image_split_codes(pairs: Sequence[ImagePair], spec: SplitSpec, *, rng: np.random.Generator) -> np.ndarray | None:
    """Split code per image for ``images`` and ``areas`` splits (None for the others): with ``areas``,
    whole areas are drawn and every image gets its area's code."""
    if spec.kind == "images":
        return assign_image_splits(len(pairs), spec, rng=rng)
    if spec.kind != "areas":
        return None
    names = list(dict.fromkeys(p.area_name for p in pairs))
    codes = assign_image_splits(len(names), spec, rng=rng)
    return np.array([codes[names.index(p.area_name)] for p in pairs], dtype=np.int8)


@dataclass(frozen=True)
class ClassOptions:
    """The class options shared with ``rasterize`` (see :func:`geonav.io.vectors.read_labels`)."""

    class_field: str | None = None
    classes: str | None = None
    label_files: tuple[str, ...] = ()
    buffer_m: float | None = None
    buffer_field: str | None = None
    labels_crs: str | None = None
    all_touched: bool = False

    @property
    def given(self) -> bool:
        return bool(self.class_field or self.classes or self.label_files)


@dataclass(frozen=True)
class DatasetConfig:
    """How to build the set; validates itself.

    ``unlabelled`` is ``"absent"`` (unlabelled pixels count as absence of every class) or
    ``"discard:X"`` (Method A: discard patches with more than X % unlabelled pixels).
    ``background`` (Method B) names a class for centres no label covers. ``balance`` (Method A) is
    the least share of patches on which each class is present. ``max_nodata`` is the largest share of
    nodata pixels tolerated in a patch. ``gsd_m`` resamples every image to that ground sample distance
    (metres per pixel, through GDAL; see :func:`geonav.io.rasters.open_raster`) before labels are
    burned and patches cut.
    """

    method: str = "A"
    count: int = 30000
    split: SplitSpec = field(default_factory=lambda: SplitSpec("halves"))
    seed: int = 0
    patch_px: int = 29
    min_pixels: int = 100
    unlabelled: str = "absent"
    background: str | None = None
    balance: float | None = None
    max_nodata: float = 0.0
    bands: str | None = None
    raster_crs: str | None = None
    gsd_m: float | None = None

    def __post_init__(self) -> None:
        method = str(self.method).upper()
        if method not in ("A", "B"):
            raise InputError(f"`method` {self.method!r} is unknown; use A (presence) or B (centre pixel)")
        object.__setattr__(self, "method", method)
        check_patch_px(self.patch_px)
        if self.gsd_m is not None and not (float(self.gsd_m) > 0 and np.isfinite(float(self.gsd_m))):
            raise InputError(f"`gsd_m` {self.gsd_m!r} must be a positive number of ground metres per pixel, e.g. 1.0")
        if int(self.count) < 1:
            raise InputError(f"`count` {self.count} must be a positive number of patches, e.g. `count` 30000")
        self.unlabelled_share  # validates
        if self.background is not None and method != "B":
            raise InputError("`background` names a class for Method B centres; with `method` A use `unlabelled`")
        if self.balance is not None and method != "A":
            raise InputError("`balance` is for Method A; Method B sets are always balanced (equal count per class)")
        if method == "B" and self.unlabelled != "absent":
            raise InputError("`unlabelled` applies to Method A; Method B always discards unlabelled centres, "
                             "or keeps them as a class with `background` NAME")

    @property
    def unlabelled_share(self) -> float | None:
        """None for ``absent``, else the share (0..1) of ``discard:X``."""
        if self.unlabelled == "absent":
            return None
        m = re.fullmatch(r"discard:(\d+(?:\.\d*)?)%?", str(self.unlabelled).strip())
        if m is None or not 0.0 <= float(m.group(1)) < 100.0:
            raise InputError(f"`unlabelled` {self.unlabelled!r} is not understood; use 'absent' (fully labelled scenes) "
                             "or 'discard:X' with X a percentage below 100, e.g. discard:20")
        return float(m.group(1)) / 100.0


@dataclass
class DatasetBuild:
    """What :func:`build_dataset` produced: the set, and per image what the quicklook needs."""

    training_set: TrainingSet
    images: list[np.ndarray]      # (C, H, W) per image, the image's dtype
    valid: list[np.ndarray]       # (H, W) bool per image
    regions: list[np.ndarray]     # (H, W) int8 split region per image
    notes: list[str]

    @property
    def counts(self) -> dict:
        return self.training_set.meta["counts"]


@dataclass
class _Loaded:
    path: str
    labels: str
    grid: RasterGrid
    pixels: np.ndarray
    valid: np.ndarray
    masks: np.ndarray
    class_names: tuple[str, ...]
    band_names: tuple[str, ...]
    bands: tuple[int, ...]
    gsd_m: float
    value_range: np.ndarray       # (C, 2) percentiles of the valid pixels
    mean: np.ndarray              # (C,) of the valid pixels (per-image normalisation)
    std: np.ndarray


def _load(pair: ImagePair, opts: ClassOptions, cfg: DatasetConfig) -> _Loaded:
    if pair.class_field is not None or pair.classes is not None:
        from dataclasses import replace
        opts = replace(opts, class_field=pair.class_field or opts.class_field, classes=pair.classes or opts.classes)
    from geonav.io.maskfile import read_masks_tif
    from geonav.io.rasters import open_raster
    from geonav.io.vectors import read_labels

    from geonav.core.gsd import ground_gsd_m
    from geonav.core.radiometry import value_range

    with open_raster(pair.image, bands=cfg.bands, crs=cfg.raster_crs, gsd_m=cfg.gsd_m) as src:
        grid = src.grid
        if grid.height < cfg.patch_px or grid.width < cfg.patch_px:
            raise InputError(f"{pair.image} is {grid.width}x{grid.height} px, smaller than one {cfg.patch_px}x{cfg.patch_px} "
                             "patch; use a smaller `patch_px` or a larger image")
        labels = None
        if grid.height * grid.width > HUGE_IMAGE_PX:
            # a huge (often sparse) image: read only the labelled area, never the whole image
            if pair.labels is not None and is_mask_file(pair.labels):
                raise InputError(f"{pair.image} is {grid.width}x{grid.height} px, too large to read whole; give vector "
                                 "labels (only their area is read) or cut the area out first: gdal_translate -srcwin")
            labels = read_labels(grid, path=pair.labels, class_field=opts.class_field, classes=opts.classes,
                                 label_files=opts.label_files, buffer_m=opts.buffer_m,
                                 buffer_field=opts.buffer_field, labels_crs=opts.labels_crs)
            win = _labelled_window(grid, labels.bounds, cfg.patch_px)
            if win.height * win.width > HUGE_IMAGE_PX:
                raise InputError(f"{pair.image}: the labelled area is {win.width}x{win.height} px, too large to read at "
                                 f"once (limit {HUGE_IMAGE_PX:,} px); split the labels into smaller areas, or cut the "
                                 f"image into pieces: gdal_translate -srcwin")
            log.info("%s is %dx%d px: reading only the labelled area, %dx%d px at row %d, col %d", pair.image,
                     grid.height, grid.width, win.height, win.width, win.row_off, win.col_off)
            pixels, valid = src.read(win)
            grid = grid.window_grid(win)
        else:
            pixels, valid = src.read()
        band_names, bands = src.band_names, src.bands
        native_grid = src.native_grid
        if not valid.any():
            nd = sorted({v for v in src.dataset.nodatavals if v is not None})
            raise InputError(f"{pair.image}: every pixel is nodata ({'nodata ' + ', '.join(f'{v:g}' for v in nd) if nd else 'its mask'}), "
                             f"so no patch can be cut from it; check the image's nodata value (gdalinfo {pair.image}) or its mask")
    from geonav.io.labelraster import is_label_raster
    if pair.labels is not None and is_mask_file(pair.labels) and is_label_raster(pair.labels):
        from geonav.io.labelraster import read_label_raster
        if opts.label_files:
            raise InputError(f"{pair.labels} is a label raster: its classes come from `classes` (a value map such as "
                             f"255=building); drop `label`")
        lm = read_label_raster(pair.labels, native_grid, opts.classes, target=grid, image=pair.image)
        valid = valid & lm.valid
        masks = lm.masks & valid[None]
        names = lm.class_names
    elif pair.labels is not None and is_mask_file(pair.labels):
        if opts.given:
            raise InputError(f"{pair.labels} is a masks GeoTIFF that defines its own classes; drop `class_field`/`classes`/`label` "
                             "or give the vector labels instead")
        lm, mgrid = read_masks_tif(pair.labels)
        if not mgrid.same_as(grid):
            raise InputError(f"{pair.labels} ({mgrid!r}) is not on the grid of {pair.image} ({grid!r}); "
                             f"rasterize the labels on this image: lrnav-geo rasterize {pair.image} LABELS -o masks.tif")
        valid = valid & lm.valid
        masks = lm.masks & valid[None]
        names = lm.class_names
    else:
        if labels is None:
            labels = read_labels(grid, path=pair.labels, class_field=opts.class_field, classes=opts.classes,
                                 label_files=opts.label_files, buffer_m=opts.buffer_m,
                                 buffer_field=opts.buffer_field, labels_crs=opts.labels_crs)
        lm = burn_labels(labels, grid, all_touched=opts.all_touched, valid=valid)
        masks, names = lm.masks, lm.class_names
    labels_desc = os.path.abspath(pair.labels) if pair.labels is not None else "; ".join(opts.label_files)
    from geonav.core.radiometry import band_stats
    mean, std = band_stats(pixels, valid)
    return _Loaded(os.fspath(pair.image), labels_desc, grid, pixels, valid, masks, tuple(names),
                   tuple(band_names), tuple(bands), ground_gsd_m(grid), value_range(pixels, valid), mean, std)


#: images with more pixels than this are read only where they are labelled (:func:`_labelled_window`)
HUGE_IMAGE_PX = 1 << 28


def _labelled_window(grid, bounds, patch_px: int):
    """The pixel window covering label ``bounds`` (grid CRS) grown by one patch, clipped to the image."""
    from geonav.grid import Window
    x0, y0, x1, y1 = bounds
    rows, cols = grid.rowcol(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))
    r0, r1 = int(rows.min()) - patch_px, int(rows.max()) + patch_px + 1
    c0, c1 = int(cols.min()) - patch_px, int(cols.max()) + patch_px + 1
    r0, c0 = max(r0, 0), max(c0, 0)
    r1, c1 = min(r1, grid.height), min(c1, grid.width)
    return Window(r0, c0, max(r1 - r0, 1), max(c1 - c0, 1))


def _check_regions(regions: list[np.ndarray], cfg: DatasetConfig) -> str | None:
    """Refuse blocks no patch fits in; return a warning when the test or calibration region is empty.

    (An empty test region is allowed — the set may be meant for fine-tuning, tested on another set — but
    never silent: the note is printed by the CLI and stored in the file's ``counts.notes``.)
    """
    spec = cfg.split
    if spec.kind == "blocks" and spec.split_block_px < cfg.patch_px:
        raise InputError(f"`split` blocks:{spec.split_block_px} is smaller than the {cfg.patch_px}-px patch, so patches "
                         f"only fit where neighbouring blocks share a split; use blocks several times the patch, "
                         f"e.g. `split` blocks:256")
    present = set()
    for r in regions:
        present.update(int(v) for v in np.unique(r))
    wanted = {1: "test"} | ({2: "calibration"} if spec.calibration_share > 0 else {})
    missing = [name for code, name in wanted.items() if code not in present]
    if not missing:
        return None
    hint = (f"use smaller blocks (e.g. `split` blocks:{max(cfg.patch_px * 2, min(256, spec.split_block_px // 4))})"
            if spec.kind == "blocks" else "use `split` halves or blocks, or give more images")
    label = f"blocks:{spec.split_block_px}" if spec.kind == "blocks" else spec.kind
    note = f"`split` {label} leaves no {' and no '.join(missing)} region on these images; {hint}"
    log.info(note)  # the CLI prints it as a warning
    return note


def build_dataset(pairs: Sequence[ImagePair], opts: ClassOptions, cfg: DatasetConfig, *,
                  progress: ProgressFn | None = None) -> DatasetBuild:
    """Build a training set in memory (see the module docstring for the chain).

    Parameters
    ----------
    pairs : sequence of ImagePair
        One or more images with their labels; ``image_id`` follows this order.
    opts : ClassOptions
        Class options applied to vector labels.
    cfg : DatasetConfig
    progress : callable(done, total), optional
        Called after each image is loaded and ruled (``total`` = number of images + 1 for sampling).

    Raises
    ------
    InputError, ClassNameError, RasterReadError, VectorReadError, ...
        Bad options or inputs; ``count`` above what the data can give (the message says how many).
    """
    if not pairs:
        raise InputError("no image given; pass IMAGE LABELS")
    rng = np.random.default_rng(int(cfg.seed))
    image_splits = image_split_codes(pairs, cfg.split, rng=rng)
    loaded: list[_Loaded] = []
    cands: list[Candidates] = []
    regions: list[np.ndarray] = []
    total = len(pairs) + 1
    for i, pair in enumerate(pairs):
        item = _load(pair, opts, cfg)
        if loaded and item.class_names != loaded[0].class_names:
            raise ClassNameError(f"{item.labels} has classes {list(item.class_names)} but {loaded[0].labels} has "
                                 f"{list(loaded[0].class_names)}; every image needs the same classes in the same order")
        if loaded and item.pixels.shape[0] != loaded[0].pixels.shape[0]:
            raise InputError(f"{item.path} gives {item.pixels.shape[0]} bands but {loaded[0].path} gives "
                             f"{loaded[0].pixels.shape[0]}; pick the same `bands` for every image")
        region = split_regions(item.grid.shape, cfg.split, rng=rng,
                               image_split=None if image_splits is None else int(image_splits[i]))
        if cfg.method == "A":
            c = candidates_method_a(item.masks, item.valid, region, patch_px=cfg.patch_px, min_pixels=cfg.min_pixels,
                                    unlabelled_max_share=cfg.unlabelled_share, max_nodata_share=cfg.max_nodata,
                                    image_id=i)
        else:
            c = candidates_method_b(item.masks, item.valid, region, patch_px=cfg.patch_px,
                                    background=cfg.background is not None, max_nodata_share=cfg.max_nodata, image_id=i)
        log.info("%s: %d candidates, %d eligible, discarded %s", item.path, c.n_candidates, c.n_eligible, c.discarded)
        loaded.append(item)
        cands.append(c)
        regions.append(region)
        if progress is not None:
            progress(i + 1, total)
    region_note = _check_regions(regions, cfg)
    class_names = loaded[0].class_names
    if len(loaded) > 1:
        for item in loaded:
            lacking = [n for k, n in enumerate(class_names) if not item.masks[k].any()]
            if lacking:
                log.warning("%s: class(es) %s cover no pixel of this image", item.path, ", ".join(lacking))
    empty = [n for k, n in enumerate(class_names) if not any(item.masks[k].any() for item in loaded)]
    if empty:
        raise ClassNameError(f"class(es) {', '.join(repr(n) for n in empty)} cover no pixel of "
                             f"{', '.join(item.path for item in loaded)}; drop them from `classes` or check the labels")
    if cfg.method == "B" and cfg.background is not None:
        if cfg.background in class_names:
            raise ClassNameError(f"`background` {cfg.background!r} is already a class name; pick another, e.g. other")
        class_names = class_names + (cfg.background,)
    if cfg.method == "B" and len(class_names) < 2:
        raise ClassNameError(f"Method B needs two or more classes, got only {list(class_names)}; add a class for the "
                             "unlabelled rest with `background` other, or use `method` A")
    if cfg.method == "A":
        sel = select_method_a(cands, int(cfg.count), rng=rng, class_names=class_names, balance=cfg.balance)
    else:
        sel = select_method_b(cands, int(cfg.count), rng=rng, class_names=class_names)
    if region_note:
        sel.notes.insert(0, region_note)
    ts = _assemble(sel, loaded, cands, class_names, cfg, image_splits)
    for note in sel.notes:
        log.info(note)
    if progress is not None:
        progress(total, total)
    return DatasetBuild(ts, [x.pixels for x in loaded], [x.valid for x in loaded], regions, list(sel.notes))


def _assemble(sel: Selection, loaded: list[_Loaded], cands: list[Candidates], class_names: tuple[str, ...],
              cfg: DatasetConfig, image_splits: np.ndarray | None) -> TrainingSet:
    from geonav.core.gsd import same_gsd
    from geonav.core.radiometry import merge_ranges, patch_dtype

    n, p = sel.rows.size, cfg.patch_px
    c = loaded[0].pixels.shape[0]
    dtype = patch_dtype([item.pixels.dtype for item in loaded])
    patches = np.empty((n, c, p, p), dtype=dtype)
    x = np.empty(n)
    y = np.empty(n)
    for i, item in enumerate(loaded):
        idx = np.flatnonzero(sel.image_id == i)
        pix = item.pixels
        if pix.dtype.kind == "f" or dtype.kind == "f":  # NaN never enters a patch: invalid pixels hold 0
            pix = np.where(item.valid, pix, 0).astype(dtype, copy=False)
        patches[idx] = cut_patches(pix, sel.rows[idx], sel.cols[idx], p)
        x[idx], y[idx] = item.grid.xy(sel.rows[idx], sel.cols[idx])
    mean, std = band_stats(patches[sel.split == 0])
    reasons = REASONS_A if cfg.method == "A" else REASONS_B
    discarded = {r: int(sum(cd.discarded.get(r, 0) for cd in cands)) for r in reasons}
    if cfg.method == "A" and cfg.unlabelled_share is None:
        discarded.pop("unlabelled")
    per_class = {s: {k: int(np.count_nonzero(sel.targets[sel.split == code, j] > 0)) for j, k in enumerate(class_names)}
                 for code, s in enumerate(SPLIT_NAMES)}
    counts = {
        "candidates": int(sum(cd.n_candidates for cd in cands)),
        "discarded": discarded,
        "eligible": int(sum(cd.n_eligible for cd in cands)),
        "possible": sel.possible,
        "sampled": {s: int(np.count_nonzero(sel.split == code)) for code, s in enumerate(SPLIT_NAMES)},
        "per_class": per_class,
        "per_image": [{"candidates": cd.n_candidates, "eligible": cd.n_eligible, "discarded": cd.discarded} for cd in cands],
        "notes": list(sel.notes),
    }
    images = [{"image": os.path.abspath(item.path), "labels": item.labels,
               "crs_wkt": item.grid.crs.to_wkt(), "transform": list(item.grid.transform)[:6],
               "pixel_size": list(item.grid.res), "height": item.grid.height, "width": item.grid.width,
               "split": None if image_splits is None else int(image_splits[i]),
               "dtype": str(item.pixels.dtype), "gsd_m": float(item.gsd_m),
               "value_range": _finite(item.value_range), "mean": [float(v) for v in item.mean],
               "std": [float(v) for v in item.std]}
              for i, item in enumerate(loaded)]
    gsds = [item.gsd_m for item in loaded]
    if cfg.gsd_m is not None:
        gsd = float(cfg.gsd_m)
    elif all(same_gsd(g, gsds[0]) for g in gsds):
        gsd = float(np.mean(gsds))
    else:
        gsd = None
        log.warning("the images have different GSDs (%s m) and no `gsd_m` was given: the set records no GSD, so "
                    "models trained on it will not resample images; give `gsd_m` to resample them all",
                    ", ".join(f"{g:.3g}" for g in gsds))
    meta = {
        "format": FORMAT, "version": VERSION, "geonav_version": geonav.__version__,
        "method": cfg.method, "class_names": list(class_names), "background": cfg.background,
        "patch_px": p, "min_pixels": cfg.min_pixels if cfg.method == "A" else None,
        "unlabelled": cfg.unlabelled, "max_nodata": cfg.max_nodata, "balance": cfg.balance,
        "bands": list(loaded[0].bands), "band_names": list(loaded[0].band_names),
        "mean": [float(v) for v in mean], "std": [float(v) for v in std],
        "dtype": dtype.name, "value_range": _finite(merge_ranges([item.value_range for item in loaded])),
        "gsd_m": gsd, "images": images, "split": cfg.split.describe(), "seed": int(cfg.seed),
        "count_requested": int(cfg.count), "counts": counts,
    }
    return TrainingSet(patches=patches, targets=sel.targets, rows=sel.rows.astype(np.int32),
                       cols=sel.cols.astype(np.int32), x=x, y=y, image_id=sel.image_id.astype(np.int32),
                       split=sel.split.astype(np.int8), meta=meta)


def _finite(rng: np.ndarray) -> list:
    """A (C, 2) range as JSON-safe nested lists (NaN -> None)."""
    return [[float(v) if np.isfinite(v) else None for v in row] for row in np.asarray(rng)]


def make_dataset(pairs: Sequence[ImagePair], opts: ClassOptions, cfg: DatasetConfig, output: str | os.PathLike, *,
                 quicklook: str | os.PathLike | None = None, progress: ProgressFn | None = None) -> DatasetBuild:
    """Build a training set (Method A or B, disjoint splits), write it to ``output`` (atomic) and, if
    asked, a quicklook PNG.

    Parameters
    ----------
    pairs : sequence of ImagePair
        Images and their labels (vector file, masks GeoTIFF, or None with ``opts.label_files``).
    opts : ClassOptions
        Class field and value map (or one file per class), buffers, ``labels_crs``.
    cfg : DatasetConfig
        Method, pattern count, split, seed, patch size and the discard rules.
    output : path-like
        The ``.npz`` training-set file.
    quicklook : path-like, optional
        A PNG of the split regions and sampled centres.
    progress : callable(done, total), optional

    Returns
    -------
    DatasetBuild
        ``.training_set`` (patches ``(N, C, P, P)`` uint8, targets ``(N, K)``, splits), ``.notes``.

    Raises
    ------
    InputError
        As :func:`build_dataset`, or an output folder that does not exist.

    Examples
    --------
    >>> import os, tempfile
    >>> from geonav import make_dataset
    >>> from geonav.io.samples import sample_path
    >>> from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair
    >>> ma = "massachusetts-buildings"
    >>> build = make_dataset([ImagePair(str(sample_path(ma, "22978945_15.tif")),
    ...                                 str(sample_path(ma, "buildings_22978945_15.gpkg")))],
    ...                      ClassOptions(class_field="class", classes="1=building"),
    ...                      DatasetConfig(method="B", background="other", count=200, seed=0),
    ...                      os.path.join(tempfile.mkdtemp(), "train.npz"))
    >>> ts = build.training_set
    >>> ts.class_names, ts.patches.shape[1:], len(ts) <= 200     # equal counts per class and split
    (('building', 'other'), (3, 29, 29), True)
    """
    output = os.fspath(output)
    if not os.path.isdir(os.path.dirname(os.path.abspath(output))):
        raise InputError(f"{output}: output folder does not exist; create it first")
    build = build_dataset(pairs, opts, cfg, progress=progress)
    write_dataset(output, build.training_set)
    if quicklook is not None:
        from geonav.io.dataset_quicklook import save_dataset_quicklook
        save_dataset_quicklook(quicklook, build.images, build.valid, build.regions, build.training_set)
    return build
