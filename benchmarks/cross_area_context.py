"""Cross-area quality of both architectures, pixel by pixel: pairs and leave-one-area-out.

Usage::

    .venv/bin/python benchmarks/bench_cross_area.py --loao [--archs context,reference] [--seeds 0,1,2]
        [--gsd 0.6] [--minutes 5] [--json out.json]
    .venv/bin/python benchmarks/bench_cross_area.py --pixel-pairs ma->atlanta [--archs context,reference] ...

(``bench_cross_area.py`` forwards ``--loao`` and ``--pixel-pairs`` here.) The building areas of
``../shared/data``: each OpenAerialMap city (Tanzania coast, Kampala, Nairobi: two mosaics each), Inria
Austin (a label raster), Massachusetts and SpaceNet Atlanta. For each area left out, a model is trained on
all the others, every image resampled to ``--gsd``, and tested on the area left out:

* context network: a chips set of the training areas (``--split none``: every chip trains, a seeded share
  validates and calibrates), ``train`` with the defaults and a time budget of ``--minutes``;
* reference network: a Method B patch set of the same images (``--count`` patterns, ``--background
  other``, 128 px blocks: a fifth early-stop the training, 15 % of the rest calibrate), ``train`` with
  the defaults (SDLM, dihedral + photometric).

The test: every labelled, valid pixel of the area left out, classified through the engine exactly as
``classify`` would (``classify_array`` on each image at the model's GSD), truth burned from the labels at
that GSD (buildings vs everything else; OpenStreetMap misses some roofs, so "other" holds a few).
Reported per area: the balanced accuracy (mean recall of the two classes; decisions are the argmax of
the raw outputs, as both networks are trained class-balanced), and the ECE after
calibrating on at most 500 labelled pixels of the area's calibration half (the test counts only the
other half: the area is cut in 64 px blocks, alternate blocks for calibration and test), with the
noise floor of an ECE measured on that many test pixels.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"
if not DATA.exists():
    DATA = Path("/work/shared/data")
OAM = DATA / "openaerialmap-buildings"

#: area -> list of (image, labels, class field, value map)
AREAS = {
    "tanzania": [(OAM / f"tanzania_{i}.tif", OAM / f"tanzania_{i}_buildings.gpkg", "class", "1=building") for i in (0, 1)],
    "kampala": [(OAM / f"kampala_{i}.tif", OAM / f"kampala_{i}_buildings.gpkg", "class", "1=building") for i in (0, 1)],
    "nairobi": [(OAM / f"nairobi_{i}.tif", OAM / f"nairobi_{i}_buildings.gpkg", "class", "1=building") for i in (0, 1)],
    "austin": [(DATA / "inria-austin" / "austin_sample.tif", DATA / "inria-austin" / "austin_sample_buildings_mask.tif",
                None, "255=building")],
    "massachusetts": [(DATA / "massachusetts-buildings" / "22978945_15.tif",
                       DATA / "massachusetts-buildings" / "buildings_22978945_15.gpkg", "class", "1=building")],
    "atlanta": [(DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_rgba.tif",
                 DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_buildings.geojson", "building",
                 "yes=building")],
}


def truth(image, labels, field, classes, gsd):
    """(pixels (C, H, W), valid, labels (H, W) int: 0 building, 1 other, -1 not counted) at ``gsd``."""
    from geonav.core.chips import IGNORE, class_index
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, _load
    item = _load(ImagePair(str(image), str(labels)), ClassOptions(class_field=field, classes=classes),
                 DatasetConfig(method="B", patch_px=5, gsd_m=gsd, bands="1,2,3"))
    lab = class_index(item.masks, item.valid, background=True).astype(np.int64)
    lab[lab >= IGNORE] = -1
    return item.pixels, item.valid, lab


def _pairs(areas):
    from geonav.pipeline.dataset import ImagePair
    return [ImagePair(str(i), str(l), a, f, c) for a in areas for i, l, f, c in AREAS[a]]


def chips_for(areas: list[str], gsd: float, out: Path, *, chip_px: int, seed: int) -> Path:
    from geonav.core.splits import SplitSpec
    from geonav.pipeline.chips import ChipsConfig, make_chips
    from geonav.pipeline.dataset import ClassOptions
    path = out / f"chips-{'-'.join(areas)}-{gsd}-{chip_px}.lrchips"
    if not path.exists():  # every pair carries its own class field and value map
        make_chips(_pairs(areas), ClassOptions(), ChipsConfig(chip_px=chip_px, background="other", gsd_m=gsd, seed=seed,
                                                              split=SplitSpec("none", calibration_share=0.1)), path)
    return path


def patches_for(areas, gsd, out: Path, *, count: int, seed: int) -> Path:
    from geonav.core.splits import SplitSpec
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, make_dataset
    path = out / f"patches-{'-'.join(areas)}-{gsd}.npz"
    if not path.exists():
        # the test split here only early-stops the training (the test is the area left out)
        split = SplitSpec("blocks", split_block_px=128, test_share=0.2, calibration_share=0.15)
        make_dataset(_pairs(areas), ClassOptions(), DatasetConfig(method="B", background="other", count=count, gsd_m=gsd,
                                                                  seed=seed, split=split), path)
    return path


def histogram_match(px: np.ndarray, valid: np.ndarray, reference: list[np.ndarray]) -> np.ndarray:
    """Each band's values mapped so that their distribution over the valid pixels matches the pooled
    distribution of the ``reference`` images' bands (quantile mapping, 1024 quantiles)."""
    q = np.linspace(0, 1, 1025)
    out = px.astype(np.float32).copy()
    for b in range(px.shape[0]):
        ref = np.concatenate([r[b].ravel() for r in reference]).astype(np.float64)
        src_q = np.quantile(px[b][valid].astype(np.float64), q)
        ref_q = np.quantile(ref, q)
        out[b] = np.interp(px[b].astype(np.float64), src_q, ref_q)
    return np.clip(np.rint(out), 0, 255).astype(px.dtype)


def _reference_pixels(areas: list[str], gsd: float, max_px: int = 200_000) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    out = []
    for a in areas:
        for img, lab, field, classes in AREAS[a]:
            px, valid, _ = truth(img, lab, field, classes, gsd)
            v = px[:, valid]
            out.append(v[:, rng.choice(v.shape[1], size=min(max_px, v.shape[1]), replace=False)])
    return out


def test_area(bundle, area: str, gsd: float, *, seed: int = 0, adapt: str = "none",
              train_areas: list[str] | None = None) -> dict:
    """Balanced accuracy and calibrated ECE of ``bundle`` on every image of ``area``."""
    from geonav import classify_array
    from geonav.core.calibration import expected_calibration_error, fit_calibration
    from geonav.ml.train_chips import balanced_accuracy, confusion
    conf = np.zeros((2, 2), np.int64)
    cal_raw, cal_t, test_p, test_t = [], [], [], []
    import dataclasses
    # decisions: the argmax of the raw outputs (both networks are trained class-balanced), i.e. the calibration's
    # Bayes prior (the training areas' class shares) does not tilt them towards the common class
    raw_model = dataclasses.replace(bundle, calibration=None)
    data = [truth(img, lab, field, classes, gsd) for img, lab, field, classes in AREAS[area]]
    if "histmatch" in adapt:  # the target's band histograms matched to the training areas' pooled ones
        ref = _reference_pixels(train_areas, gsd)
        data = [(histogram_match(px, valid, ref), valid, y) for px, valid, y in data]
    from geonav.pipeline.classify import is_context
    if "adabn" in adapt and is_context(bundle):
        raw_model = dataclasses.replace(raw_model, net=adabn(bundle, [(px, valid) for px, valid, _ in data]))
    for px, valid, y in data:
        kw = dict(device="cpu", rescale="auto" if bundle.normalisation == "dataset" else None)
        if "tta" in adapt:  # the 8 symmetries of the square, probabilities averaged
            acc = None
            for k in range(8):
                t_px = np.rot90(px, k % 4, axes=(1, 2))
                t_ok = np.rot90(valid, k % 4)
                if k >= 4:
                    t_px, t_ok = t_px[:, :, ::-1], t_ok[:, ::-1]
                q = classify_array(raw_model, np.ascontiguousarray(t_px), np.ascontiguousarray(t_ok), **kw).values
                if k >= 4:
                    q = q[:, :, ::-1]
                q = np.rot90(q, -(k % 4), axes=(1, 2))
                acc = q if acc is None else acc + q
            p = acc / 8
        else:
            p = classify_array(raw_model, px, valid, **kw).values
        ok = (y >= 0) & np.isfinite(p[0])
        conf += confusion(np.argmax(np.nan_to_num(p), 0)[ok], y[ok], 2)
        # calibration half / test half: alternate 64 px blocks
        rr, cc = np.indices(y.shape)
        half = ((rr // 64 + cc // 64) % 2 == 0)
        raw = 1.7159 * (2 * p - 1)  # the raw outputs (uncalibrated probabilities are their linear map)
        for sel, r_out, t_out in ((ok & half, cal_raw, cal_t), (ok & ~half, test_p, test_t)):
            r_out.append(np.moveaxis(raw[:, sel], 0, 1))
            t_out.append(y[sel])
    ba = balanced_accuracy(conf)
    rng = np.random.default_rng(seed)
    cr, ct = np.concatenate(cal_raw), np.concatenate(cal_t)
    pick = rng.choice(len(ct), size=min(500, len(ct)), replace=False)
    tgt = lambda y: np.where(np.arange(2)[None] == y[:, None], 1.0, -1.0)  # noqa: E731
    ece = floor = ba_cal = ba_half = None
    try:
        cal = fit_calibration(cr[pick], tgt(ct[pick]), exclusive=True)
        tr, tt = np.concatenate(test_p), np.concatenate(test_t)
        pc = cal.apply(tr, axis=1)
        ece = float(np.mean(expected_calibration_error(pc, tgt(tt))))
        # with those <= 500 target pixels: decisions by the calibrated posteriors divided by the class shares of the
        # 500 (the balanced-accuracy-optimal rule), and the raw decisions, both on the test half
        prior = np.maximum(np.bincount(ct[pick], minlength=2) / len(pick), 1e-6)
        ba_cal = balanced_accuracy(confusion(np.argmax(pc / prior, 1), tt, 2))
        ba_half = balanced_accuracy(confusion(np.argmax(tr, 1), tt, 2))
        # the ECE a perfectly calibrated model would show on this many pixels: labels drawn from its own probabilities
        floor = float(np.mean([np.mean(expected_calibration_error(pc, tgt(np.where(rng.random(len(pc)) < pc[:, 0], 0, 1))))
                               for _ in range(20)]))
    except Exception as exc:  # noqa: BLE001 - a class missing from 500 pixels: reported, not fatal
        print(f"    no target calibration: {exc}")
    return {"balanced_accuracy": ba, "ece_target_cal": ece, "ece_floor": floor, "pixels": int(conf.sum()),
            "ba_test_half": ba_half, "ba_target_cal": ba_cal,
            "recall_building": float(conf[0, 0] / max(conf[0].sum(), 1)), "recall_other": float(conf[1, 1] / max(conf[1].sum(), 1))}


def adabn(bundle, images):
    """A copy of a context network whose batch-norm statistics are recomputed on the target images (AdaBN):
    every image standardised as the model reads it, in 256 px crops, cumulative averages."""
    import copy
    import torch
    from geonav.core.radiometry import band_stats
    net = copy.deepcopy(bundle.net)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None
    net.train()
    with torch.no_grad():
        for px, valid in images:
            mean, std = band_stats(px, valid) if bundle.normalisation == "per-image" else (bundle.mean, bundle.std)
            z = (px.astype(np.float32) - np.asarray(mean, np.float32)[:, None, None]) / np.asarray(std, np.float32)[:, None, None]
            z[:, ~valid] = 0
            for r in range(0, z.shape[1] - 255, 256):
                for c in range(0, z.shape[2] - 255, 256):
                    net(torch.from_numpy(np.ascontiguousarray(z[None, :, r:r + 256, c:c + 256])))
    return net.eval()


def run_loao(args) -> list[dict]:
    from geonav import load_model
    from geonav.ml.train import TrainConfig
    from geonav.ml.train_chips import ChipTrainConfig
    from geonav.pipeline.train import train_model
    from geonav.pipeline.train_context import train_context_model
    rows = []
    work = Path(args.work or tempfile.mkdtemp(prefix="loao-"))
    work.mkdir(parents=True, exist_ok=True)
    areas = args.areas.split(",")
    for held in (args.held.split(",") if args.held else areas):
        train_areas = [a for a in AREAS if a != held and a in areas]
        for arch in args.archs.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                t0 = time.perf_counter()
                model = work / f"{arch}-{held}-{seed}.lrnav"
                if not model.exists() and args.evaluate_only:
                    continue
                if not model.exists():
                    if arch == "context":
                        chips = chips_for(train_areas, args.gsd, work, chip_px=args.chip_px, seed=0)
                        cfg = ChipTrainConfig(seed=seed, device="cpu", threads=args.threads,
                                              time_budget_s=60 * args.minutes, epochs=args.epochs_context,
                                              photometric=args.photometric, scale=args.scale, loss=args.loss,
                                              crop_px=args.crop_px)
                        train_context_model(chips, model, config=cfg)
                    else:
                        patches = patches_for(train_areas, args.gsd, work, count=args.count, seed=0)
                        train_model(patches, model, config=TrainConfig(seed=seed, device="cpu", threads=args.threads,
                                                                       epochs=args.epochs_reference))
                secs = time.perf_counter() - t0
                b = load_model(model)
                res = test_area(b, held, args.gsd, seed=seed, adapt=args.adapt, train_areas=train_areas)
                row = {"left_out": held, "arch": arch, "seed": seed, "gsd": args.gsd, "train_s": secs,
                       "adapt": args.adapt, **res}
                rows.append(row)
                print(f"{held:<14} {arch:<9} seed {seed}  BA {res['balanced_accuracy']:.3f}  "
                      f"(building {res['recall_building']:.3f}, other {res['recall_other']:.3f})  "
                      f"ECE tgt-cal {res['ece_target_cal'] if res['ece_target_cal'] is None else round(res['ece_target_cal'], 3)}"
                      f"  BA tgt-cal {res['ba_target_cal'] if res['ba_target_cal'] is None else round(res['ba_target_cal'], 3)}"
                      f"  {secs:.0f} s", flush=True)
    return rows


def run_same_image(args) -> list[dict]:
    """Train on the top half of one image (halves split; calibration and validation drawn from it) and test on
    every labelled pixel of the bottom half, both architectures."""
    import dataclasses
    from geonav import classify_array, load_model
    from geonav.core.splits import SplitSpec
    from geonav.ml.train import TrainConfig
    from geonav.ml.train_chips import ChipTrainConfig, balanced_accuracy, confusion
    from geonav.pipeline.chips import ChipsConfig, make_chips
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, make_dataset
    from geonav.pipeline.train import train_model
    from geonav.pipeline.train_context import train_context_model
    area = args.same_image
    work = Path(args.work or tempfile.mkdtemp(prefix="same-"))
    work.mkdir(parents=True, exist_ok=True)
    (img, lab, field, classes), = AREAS[area]
    px, valid, y = truth(img, lab, field, classes, args.gsd)
    half = px.shape[1] // 2
    rows = []
    for arch in args.archs.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            model = work / f"same-{arch}-{area}-{seed}.lrnav"
            t0 = time.perf_counter()
            if not model.exists():
                if arch == "context":
                    chips = work / f"same-{area}.lrchips"
                    if not chips.exists():
                        make_chips(_pairs([area]), ClassOptions(), ChipsConfig(chip_px=args.chip_px, background="other",
                                                                              gsd_m=args.gsd, split=SplitSpec("halves")), chips)
                    train_context_model(chips, model, config=ChipTrainConfig(seed=seed, device="cpu", threads=args.threads,
                                                                              epochs=args.epochs_context,
                                                                              time_budget_s=60 * args.minutes))
                else:
                    patches = work / f"same-{area}.npz"
                    if not patches.exists():
                        make_dataset(_pairs([area]), ClassOptions(), DatasetConfig(method="B", background="other",
                                                                                  count=args.count, gsd_m=args.gsd,
                                                                                  split=SplitSpec("halves")), patches)
                    train_model(patches, model, config=TrainConfig(seed=seed, device="cpu", threads=args.threads,
                                                                   epochs=args.epochs_reference))
            secs = time.perf_counter() - t0
            b = load_model(model)
            p = classify_array(dataclasses.replace(b, calibration=None), px, valid, device="cpu",
                               rescale="auto" if b.normalisation == "dataset" else None).values
            ok = (y >= 0) & np.isfinite(p[0])
            ok[:half] = False  # the bottom half only (the reference loses its 14 px edge there, as it would)
            conf = confusion(np.argmax(np.nan_to_num(p), 0)[ok], y[ok], 2)
            row = {"same_image": area, "arch": arch, "seed": seed, "gsd": args.gsd, "train_s": secs,
                   "balanced_accuracy": balanced_accuracy(conf), "pixels": int(conf.sum())}
            rows.append(row)
            print(f"same image {area}: {arch:<9} seed {seed}  BA {row['balanced_accuracy']:.3f}  {secs:.0f} s", flush=True)
    return rows


def summary(rows: list[dict]) -> str:
    if rows and "same_image" in rows[0]:
        return "\n".join(f"| {r['same_image']} bottom half | {r['arch']} | seed {r['seed']} | {r['balanced_accuracy']:.3f} |"
                         for r in rows)
    out = ["| left out | " + " | ".join(sorted({r['arch'] for r in rows})) + " |", "|---|" + "---|" * len({r['arch'] for r in rows})]
    archs = sorted({r["arch"] for r in rows})
    areas = list(dict.fromkeys(r["left_out"] for r in rows))
    means = {a: [] for a in archs}
    for area in areas:
        cells = []
        for a in archs:
            v = [r["balanced_accuracy"] for r in rows if r["arch"] == a and r["left_out"] == area]
            means[a].append(np.mean(v) if v else np.nan)
            cells.append(f"{np.mean(v):.3f} ({min(v):.3f}-{max(v):.3f})" if v else "-")
        out.append(f"| {area} | " + " | ".join(cells) + " |")
    out.append("| **mean** | " + " | ".join(f"**{np.nanmean(means[a]):.3f}**" for a in archs) + " |")
    out.append("| **worst area** | " + " | ".join(f"{np.nanmin(means[a]):.3f}" for a in archs) + " |")
    for a in archs:
        e = [r["ece_target_cal"] for r in rows if r["arch"] == a and r["ece_target_cal"] is not None]
        if e:
            out.append(f"| ECE after <= 500 target px, {a} | mean {np.mean(e):.3f}, max {np.max(e):.3f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loao", action="store_true")
    ap.add_argument("--areas", default=",".join(AREAS))
    ap.add_argument("--held", default=None, help="areas to leave out (default: each of --areas in turn); e.g. "
                                                 "--areas massachusetts,atlanta --held atlanta: the MA -> Atlanta pair")
    ap.add_argument("--same-image", default=None, metavar="AREA",
                    help="instead: train on the top half of AREA's image, test every pixel of its bottom half")
    ap.add_argument("--archs", default="context,reference")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--gsd", type=float, default=0.6)
    ap.add_argument("--chip-px", type=int, default=128)
    ap.add_argument("--minutes", type=float, default=5.0, help="context: training time budget per model")
    ap.add_argument("--epochs-context", type=int, default=40)
    ap.add_argument("--photometric", type=float, default=0.3, help="context: photometric augmentation strength")
    ap.add_argument("--scale", type=float, default=0.0, help="context: scale augmentation")
    ap.add_argument("--loss", default="balanced", help="context: balanced, plain or focal")
    ap.add_argument("--crop-px", type=int, default=128, help="context: training crop side")
    ap.add_argument("--epochs-reference", type=int, default=20)
    ap.add_argument("--count", type=int, default=20000, help="reference: patterns per set")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", default=None, help="folder for the sets and models (kept: a rerun reuses them)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--evaluate-only", action="store_true", help="test the models already in --work, train none")
    ap.add_argument("--adapt", default="none", help="adaptation to the target area: none, tta (8 flips averaged), "
                                                   "histmatch (band histograms matched to the training areas'), "
                                                   "adabn (context: batch-norm statistics of the target) or combinations")
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    rows = run_same_image(args) if args.same_image else run_loao(args)
    print()
    print(summary(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
