"""``dataset`` with ``method`` chips: images + labels -> dense training chips for the context network.

Per image (one in memory at a time): :func:`geonav.pipeline.dataset._load` reads the pixels at the set's
GSD and burns (or reads) the labels on that grid — vector labels, a masks GeoTIFF from ``rasterize``, or a
label raster with a value map; :func:`geonav.core.chips.class_index` turns the class masks into one label
per pixel; :func:`geonav.core.splits.split_regions` gives every pixel its region (halves, blocks, whole
images or whole areas); :func:`geonav.core.chips.plan_chips` and :func:`~geonav.core.chips.cut_chip` cut
the chips, which :class:`geonav.io.chipfile.ChipWriter` streams to disk. Then a seeded share of each
area's training chips becomes the validation split (early stopping), and the file is completed
atomically.

**GSD.** Every image is resampled (GDAL) to the set's GSD: ``gsd_m`` when given, else the median of the
images' ground GSDs (said once); images whose GSDs differ by more than 4x are refused without
``gsd_m`` (a 0.3 m and a 1.5 m image should not be mixed silently).

**Areas.** Each image belongs to an area (``ImagePair.area``, default its file name); the file records per
area its footprint (EPSG:4326 polygon, the union of its images' extents) and its pixels per class, which
the trained model keeps (``classify`` compares new images with them) and area-balanced training uses.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from geonav.core.chips import CHIP_SPLITS, IGNORE, NODATA, VALIDATION, assign_validation, class_index, cut_chip, \
    plan_chips
from geonav.core.splits import SplitSpec, split_regions
from geonav.errors import ClassNameError, InputError
from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, _load, image_split_codes

log = logging.getLogger(__name__)

__all__ = ["ChipsConfig", "ChipsBuild", "make_chips", "decide_gsd"]

ProgressFn = Callable[[float, float], None]
#: images whose ground GSDs differ by more than this factor need an explicit ``gsd_m``
MAX_GSD_RATIO = 4.0


@dataclass(frozen=True)
class ChipsConfig:
    """How to cut a chips set (validated on creation).

    ``chip_px`` is the chip side in pixels at the set's GSD; ``count`` caps the number of chips (a seeded
    random choice; None: every chip the images give); ``validation_share`` of each area's training chips
    become validation chips; ``background`` names a class for valid pixels no label covers (otherwise they
    are ignored); ``min_labelled`` is the least share of labelled pixels a chip needs to be kept.
    """

    chip_px: int = 256
    count: int | None = None
    split: SplitSpec = field(default_factory=lambda: SplitSpec("halves"))
    validation_share: float = 0.15
    seed: int = 0
    background: str | None = None
    gsd_m: float | None = None
    bands: str | None = None
    raster_crs: str | None = None
    min_labelled: float = 0.05

    def __post_init__(self) -> None:
        if not 32 <= int(self.chip_px) <= 4096 or int(self.chip_px) % 16:
            raise InputError(f"`chip_px` {self.chip_px} must be a multiple of 16 between 32 and 4096, e.g. 256",
                             param="chip_px")
        if self.count is not None and int(self.count) < 2:
            raise InputError(f"`count` {self.count} chips is too few; give at least 2 (training and validation)",
                             param="count")
        if not 0 <= self.validation_share < 1:
            raise InputError(f"`validation_share` {self.validation_share} must lie in [0, 1), e.g. 0.15",
                             param="validation_share")
        if self.gsd_m is not None and not (float(self.gsd_m) > 0 and np.isfinite(float(self.gsd_m))):
            raise InputError(f"`gsd_m` {self.gsd_m!r} must be a positive number of ground metres per pixel, e.g. 0.5",
                             param="gsd_m")
        if not 0 <= self.min_labelled < 1:
            raise InputError(f"`min_labelled` {self.min_labelled} must lie in [0, 1)")


@dataclass
class ChipsBuild:
    """What :func:`make_chips` wrote: the file's document and per split the chip counts."""

    path: str
    meta: dict
    notes: list[str]

    @property
    def counts(self) -> dict:
        return self.meta["counts"]


def decide_gsd(pairs: Sequence[ImagePair], gsd_m: float | None, *, raster_crs: str | None = None) -> tuple[float, str | None]:
    """``(gsd, note)``: the set's GSD (metres) and, when it was chosen here, the note that says so.

    Raises
    ------
    InputError
        GSDs that differ by more than :data:`MAX_GSD_RATIO` and no ``gsd_m``.
    """
    from geonav.core.gsd import ground_gsd_m, same_gsd
    from geonav.io.rasters import open_raster
    gsds = []
    for p in pairs:
        with open_raster(p.image, crs=raster_crs) as src:
            gsds.append(ground_gsd_m(src.grid))
    if gsd_m is not None:
        return float(gsd_m), None
    lo, hi = int(np.argmin(gsds)), int(np.argmax(gsds))
    if gsds[hi] > MAX_GSD_RATIO * gsds[lo]:
        raise InputError(f"the images' ground GSDs differ by more than {MAX_GSD_RATIO:g}x ({pairs[lo].image}: "
                         f"{gsds[lo]:.3g} m, {pairs[hi].image}: {gsds[hi]:.3g} m); choose the set's GSD with "
                         f"`gsd_m`, e.g. `gsd_m` {float(np.median(gsds)):.2g}", param="gsd_m")
    gsd = float(np.median(gsds))
    if all(same_gsd(g, gsds[0]) for g in gsds):
        return float(np.mean(gsds)), None
    return gsd, (f"the images' GSDs differ ({min(gsds):.3g}-{max(gsds):.3g} m): every image is resampled to their "
                 f"median, {gsd:.3g} m (choose another with `gsd_m`)")


def _footprint_lonlat(grid) -> list[list[float]]:
    """The image extent as a closed lon/lat ring (densified edges)."""
    from pyproj import Transformer
    x0, y0, x1, y1 = grid.bounds
    t = np.linspace(0, 1, 9)
    xs = np.r_[x0 + (x1 - x0) * t, np.full(9, x1), x1 - (x1 - x0) * t, np.full(9, x0)]
    ys = np.r_[np.full(9, y0), y0 + (y1 - y0) * t, np.full(9, y1), y1 - (y1 - y0) * t]
    tr = Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(xs, ys)
    ring = [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lon, lat)]
    return ring + [ring[0]]


def _area_footprint(rings: list[list[list[float]]]) -> dict:
    import shapely
    from shapely.geometry import Polygon, mapping
    geom = shapely.union_all([Polygon(r) for r in rings]).simplify(1e-6)
    return mapping(geom)


def make_chips(pairs: Sequence[ImagePair], opts: ClassOptions, cfg: ChipsConfig, output: str | os.PathLike, *,
               quicklook: str | os.PathLike | None = None, progress: ProgressFn | None = None) -> ChipsBuild:
    """Cut a chips set from images and labels and write it (streamed, atomic).

    Parameters
    ----------
    pairs : sequence of ImagePair
        Images with their labels (vector files, masks GeoTIFFs or label rasters) and areas.
    opts : ClassOptions
        Class field and value map (for vector labels and label rasters), buffers, ``labels_crs``.
    cfg : ChipsConfig
    output : path-like
        The chips file to write (safetensors; see :mod:`geonav.io.chipfile`).
    quicklook : path-like, optional
        A PNG of the chips over the images, coloured by split.
    progress : callable(done, total), optional
        Images done / total.

    Returns
    -------
    ChipsBuild

    Raises
    ------
    InputError
        Chips larger than an image, an image or area with no pixel of a class, GSDs more than 4x apart
        without ``gsd_m``, a label raster on another grid or with a value it lacks, too little disk space.
    ClassNameError
        Images whose labels give different classes.

    Examples
    --------
    >>> import os, tempfile
    >>> from geonav.io.samples import sample_path
    >>> from geonav.pipeline.dataset import ClassOptions, ImagePair
    >>> ma = "massachusetts-buildings"
    >>> out = os.path.join(tempfile.mkdtemp(), "chips.lrchips")
    >>> build = make_chips([ImagePair(str(sample_path(ma, "22978945_15.tif")),
    ...                               str(sample_path(ma, "buildings_22978945_15.gpkg")))],
    ...                    ClassOptions(class_field="class", classes="1=building"),
    ...                    ChipsConfig(chip_px=128, background="other"), out)
    >>> build.meta["class_names"], build.counts["chips"]["train"] > 0, build.counts["chips"]["test"] > 0
    (['building', 'other'], True, True)
    """
    from geonav.core.radiometry import merge_ranges, patch_dtype
    from geonav.io.chipfile import ChipWriter

    if not pairs:
        raise InputError("no image given; pass IMAGE LABELS")
    output = os.fspath(output)
    if not os.path.isdir(os.path.dirname(os.path.abspath(output))):
        raise InputError(f"{output}: output folder does not exist; create it first")
    notes: list[str] = []
    gsd, note = decide_gsd(pairs, cfg.gsd_m, raster_crs=cfg.raster_crs)
    if note:
        notes.append(note)
        log.warning(note)
    rng = np.random.default_rng(int(cfg.seed))
    image_splits = image_split_codes(pairs, cfg.split, rng=rng)
    # halves and blocks: calibration chips are drawn whole from the training chips (a strip narrower than a
    # chip would give none); images and areas splits may hold whole calibration images
    by_chip_cal = cfg.split.kind in ("halves", "blocks", "none")
    region_spec = replace(cfg.split, calibration_share=0.0) if by_chip_cal else cfg.split
    area_names = list(dict.fromkeys(p.area_name for p in pairs))
    dcfg = DatasetConfig(method="B", patch_px=5, gsd_m=gsd, bands=cfg.bands, raster_crs=cfg.raster_crs,
                         background=cfg.background)
    s = int(cfg.chip_px)
    total = 2 * len(pairs) + 1
    # pass 1: read, label and plan every image (nothing kept but the plans); pass 2 cuts and writes
    plans, infos, regions_seed = [], [], []
    class_names: tuple[str, ...] | None = None
    dtypes, ranges = [], []
    n_channels = None
    for i, pair in enumerate(pairs):
        state = rng.bit_generator.state
        item, labels, region = _labelled(pair, opts, dcfg, region_spec, cfg, rng, image_splits, i)
        regions_seed.append(state)
        if item.grid.height < s or item.grid.width < s:
            raise InputError(f"{pair.image} is {item.grid.width}x{item.grid.height} px at {gsd:.3g} m, smaller than "
                             f"one {s} px chip; use a smaller `chip_px` (at most {min(item.grid.shape) // 16 * 16}) "
                             f"or a finer `gsd_m`", param="chip_px")
        if class_names is None:
            class_names, n_channels = item.class_names, item.pixels.shape[0]
        elif item.class_names != class_names:
            raise ClassNameError(f"{item.labels} has classes {list(item.class_names)} but {infos[0]['labels']} has "
                                 f"{list(class_names)}; every image needs the same classes in the same order")
        elif item.pixels.shape[0] != n_channels:
            raise InputError(f"{item.path} gives {item.pixels.shape[0]} bands but {infos[0]['image']} gives "
                             f"{n_channels}; pick the same `bands` for every image")
        k_all = len(class_names) + (1 if cfg.background else 0)
        per_class = np.bincount(labels[labels < IGNORE].ravel(), minlength=k_all)[:k_all]
        lacking = [n for n, c in zip(class_names, per_class) if c == 0]
        if lacking:
            log.warning("%s: class(es) %s cover no pixel of this image", pair.image, ", ".join(lacking))
        plan = plan_chips(labels, region, chip_px=s, min_labelled=cfg.min_labelled)
        plans.append(plan)
        dtypes.append(item.pixels.dtype)
        ranges.append(item.value_range)
        infos.append({"image": os.path.abspath(item.path), "labels": item.labels, "area": pair.area_name,
                      "label_kind": _label_kind(pair), "crs_wkt": item.grid.crs.to_wkt(),
                      "transform": list(item.grid.transform)[:6], "height": item.grid.height,
                      "width": item.grid.width, "gsd_m": float(item.gsd_m), "native_gsd_m": _native_gsd(pair, cfg),
                      "dtype": str(item.pixels.dtype), "mean": [float(v) for v in item.mean],
                      "std": [float(v) for v in item.std], "value_range": _finite(item.value_range),
                      "split": None if image_splits is None else int(image_splits[i]),
                      "pixels_per_class": [int(v) for v in per_class], "footprint": _footprint_lonlat(item.grid)})
        del item, labels, region
        if progress is not None:
            progress(i + 1, total)
    assert class_names is not None
    names = class_names + ((cfg.background,) if cfg.background else ())
    if cfg.background and cfg.background in class_names:
        raise ClassNameError(f"`background` {cfg.background!r} is already a class name; pick another, e.g. other")
    if len(names) < 2:
        raise ClassNameError(f"the context network needs two or more classes, got only {list(names)}; add a class "
                             f"for the unlabelled rest with `background` other")
    # areas: every area must hold every class; footprints and pixel counts per area
    areas = []
    for a in area_names:
        members = [inf for inf in infos if inf["area"] == a]
        counts = np.sum([inf["pixels_per_class"] for inf in members], axis=0)
        lacking = [n for n, c in zip(names, counts) if c == 0]
        if lacking:
            what = (f"{members[0]['image']}: class(es) {', '.join(repr(n) for n in lacking)} cover no pixel of this "
                    f"image" if len(area_names) == 1 and len(members) == 1 else
                    f"area {a!r} ({', '.join(os.path.basename(m['image']) for m in members)}) has no pixel of class(es) "
                    f"{', '.join(repr(n) for n in lacking)}")
            raise InputError(f"{what}; give labels that cover the class there, drop the class from `classes`, or "
                             f"put the image in another area (`area`)", param="classes")
        areas.append({"name": a, "images": [infos.index(m) for m in members],
                      "footprint": _area_footprint([m["footprint"] for m in members]),
                      "pixels_per_class": [int(v) for v in counts]})
    # which chips: all, or a seeded choice of ``count``
    owner = np.concatenate([np.full(len(p), i, np.int32) for i, p in enumerate(plans)]) if plans else np.zeros(0)
    if owner.size == 0:
        raise InputError(f"no {s} px chip holds {cfg.min_labelled:.0%} labelled pixels; check the labels or use a "
                         f"smaller `chip_px`")
    keep = np.ones(owner.size, dtype=bool)
    if cfg.count is not None and int(cfg.count) < owner.size:
        keep[:] = False
        keep[rng.choice(owner.size, size=int(cfg.count), replace=False)] = True
    split_all = np.concatenate([p.split for p in plans])
    area_all = np.array([area_names.index(infos[i]["area"]) for i in owner], np.int32)
    split_all = split_all.copy()
    if by_chip_cal and cfg.split.calibration_share > 0:
        split_all[keep] = assign_validation(split_all[keep], area_all[keep], share=cfg.split.calibration_share,
                                            rng=rng, code=2)
    split_all[keep] = assign_validation(split_all[keep], area_all[keep], share=cfg.validation_share, rng=rng)
    for code, name in ((0, "train"), (VALIDATION, "validation")):
        if not np.any(split_all[keep] == code):
            raise InputError(f"no chip falls in the {name} split ({int(keep.sum())} chips of {s} px); use a smaller "
                             f"`chip_px`, more images, or another `split`", param="split")
    dtype = patch_dtype(dtypes)
    expected = int(keep.sum()) * s * s * (n_channels * dtype.itemsize + 1)
    counts = {"chips": {n: int(np.count_nonzero(split_all[keep] == c)) for c, n in enumerate(CHIP_SPLITS)},
              "pixels_per_split_class": {}, "planned": int(owner.size), "kept": int(keep.sum())}
    per_split_class = np.zeros((len(CHIP_SPLITS), len(names)), np.int64)
    train_sum = np.zeros(n_channels)
    train_sq = np.zeros(n_channels)
    train_n = 0
    with ChipWriter(output, n_channels, s, dtype.name, expected_bytes=expected) as w:
        first = 0
        for i, pair in enumerate(pairs):
            plan = plans[i]
            sel = np.flatnonzero(keep[first:first + len(plan)])
            codes = split_all[first:first + len(plan)]
            first += len(plan)
            if sel.size:
                rng_i = np.random.default_rng()
                rng_i.bit_generator.state = regions_seed[i]
                item, labels, region = _labelled(pair, opts, dcfg, region_spec, cfg, rng_i, image_splits, i)
                pix = item.pixels
                if pix.dtype.kind == "f" or dtype.kind == "f":
                    pix = np.where(item.valid, pix, 0).astype(dtype, copy=False)
                for j in sel:
                    reg_code = int(plan.split[j])
                    cp, cl = cut_chip(pix, labels, region, int(plan.rows[j]), int(plan.cols[j]), s, reg_code)
                    code = int(codes[j])
                    w.add(cp, cl, image_id=i, area_id=area_names.index(pair.area_name), split=code,
                          row=int(plan.rows[j]), col=int(plan.cols[j]))
                    lab = cl[cl < IGNORE]
                    per_split_class[code] += np.bincount(lab, minlength=len(names))[:len(names)]
                    if code == 0:
                        ok = cl != NODATA
                        v = cp[:, ok].astype(np.float64)
                        train_sum += v.sum(1)
                        train_sq += (v * v).sum(1)
                        train_n += v.shape[1]
                del item, labels, region, pix
            if progress is not None:
                progress(len(pairs) + i + 1, total)
        mean = train_sum / max(train_n, 1)
        std = np.sqrt(np.maximum(train_sq / max(train_n, 1) - mean ** 2, 1e-12))
        counts["pixels_per_split_class"] = {n: [int(v) for v in per_split_class[c]] for c, n in enumerate(CHIP_SPLITS)}
        meta = {"format": "lrnav-geo-chips", "method": "chips", "class_names": list(names),
                "background": cfg.background, "chip_px": s, "gsd_m": gsd, "bands": _bands(pairs, cfg),
                "band_names": None, "dtype": dtype.name, "value_range": _finite(merge_ranges(ranges)),
                "mean": [float(v) for v in mean], "std": [float(v) for v in std], "images": infos, "areas": areas,
                "split": {**cfg.split.describe(), "validation_share": cfg.validation_share}, "seed": int(cfg.seed),
                "count_requested": cfg.count, "counts": counts, "notes": notes}
        meta["band_names"] = _band_names(pairs[0], dcfg)
        w.meta = meta
    for code, name in ((1, "test"), (2, "calibration")):
        if counts["chips"][name] == 0:
            n = (f"no chip falls in the {name} split: the model cannot be "
                 f"{'tested' if code == 1 else 'calibrated'} on this set")
            notes.append(n)
            log.warning(n)
    if quicklook is not None:
        from geonav.io.dataset_quicklook import save_chips_quicklook
        save_chips_quicklook(quicklook, output)
    if progress is not None:
        progress(total, total)
    return ChipsBuild(path=output, meta=meta, notes=notes)


def _labelled(pair, opts, dcfg, region_spec, cfg, rng, image_splits, i):
    """One image at the set's GSD: ``(loaded, labels (H, W) uint8, region (H, W) int8)``."""
    item = _load(pair, opts, dcfg)
    labels = class_index(item.masks, item.valid, background=cfg.background is not None)
    region = split_regions(item.grid.shape, region_spec, rng=rng,
                           image_split=None if image_splits is None else int(image_splits[i]))
    return item, labels, region


def _label_kind(pair: ImagePair) -> str:
    from geonav.io.labelraster import is_label_raster
    from geonav.pipeline.dataset import is_mask_file
    if pair.labels is None:
        return "label-files"
    if is_mask_file(pair.labels):
        return "label-raster" if is_label_raster(pair.labels) else "masks"
    return "vector"


def _native_gsd(pair: ImagePair, cfg: ChipsConfig) -> float:
    from geonav.core.gsd import ground_gsd_m
    from geonav.io.rasters import open_raster
    with open_raster(pair.image, crs=cfg.raster_crs) as src:
        return float(ground_gsd_m(src.grid))


def _bands(pairs, cfg) -> list[int]:
    from geonav.io.rasters import open_raster
    with open_raster(pairs[0].image, bands=cfg.bands, crs=cfg.raster_crs) as src:
        return [int(b) for b in src.bands]


def _band_names(pair, dcfg) -> list[str]:
    from geonav.io.rasters import open_raster
    with open_raster(pair.image, bands=dcfg.bands, crs=dcfg.raster_crs) as src:
        return [str(n) for n in src.band_names]


def _finite(rng: np.ndarray) -> list:
    return [[float(v) if np.isfinite(v) else None for v in row] for row in np.asarray(rng)]
