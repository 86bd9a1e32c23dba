"""Cross-area quality: train on one area, test on another, for every labelled pair in ../shared/data.

Usage::

    .venv/bin/python benchmarks/bench_cross_area.py [--configs default,plain,photo,...] [--count 10000]
        [--epochs 12] [--threads 2] [--json out.json]
    .venv/bin/python benchmarks/bench_cross_area.py --loao [--archs context,reference] [--seeds 0,1,2] ...

``--loao``: leave-one-area-out over every shared building area, both architectures, every pixel of the area
left out (``benchmarks/cross_area_context.py``; its docstring says how). Without it: the reference network's
pattern-level pairs below.

Pairs (Method B, every image classified at the source model's GSD):

* ``ma->atlanta``: Massachusetts tile (1 m, EPSG:26986) -> SpaceNet Atlanta (0.5 m RGBA, EPSG:32616,
  resampled to the model's 1 m by GDAL), buildings vs other.
* ``nb1->nb2``: nb-aerial 1of2 -> 2of2 (0.5 m), forest / water / building (road: too few centres
  whose 29 px window lies in one split on these small clips).

(The Las Vegas band files have 3 unlabelled polygons: they exercise the 4-band path in the tests,
not accuracy. The "other Massachusetts tile" of issue 11 is not in ../shared/data.)

For each pair and training configuration: the source's own other half (the source dataset's test
split: ``same-image``; nb 1of2 is split in 64 px blocks instead, as its top half has no forest), the target's test half before any target calibration (``cross``: balanced
accuracy and ECE with the source calibration) and after calibrating on at most 500 patterns of the
target's calibration region (``ECE cal``). The source dataset splits its image in halves (train top,
test bottom for early stopping, a calibration share of the top); the target dataset splits its
image into 64 px (nb: 32 px) blocks, half of them test; at most 500 patterns of the other half calibrate
the model for the target (the targets are small), so target calibration and target test patterns never
share a pixel.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"
if not DATA.exists():
    DATA = Path("/work/shared/data")

from geonav.errors import InputError  # noqa: E402

PAIRS = {
    "ma->atlanta": dict(
        source=(DATA / "massachusetts-buildings" / "22978945_15.tif",
                DATA / "massachusetts-buildings" / "buildings_22978945_15.gpkg", "class", "1=building"),
        target=(DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_rgba.tif",
                DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_buildings.geojson", "building",
                "yes=building"),
        background="other", gsd=1.0, split="halves", target_split="blocks:64", cal_share=(0.15, 0.0)),
    "nb1->nb2": dict(
        source=(DATA / "nb-aerial" / "23322E759967N_clipped_1m_1of2.tif", DATA / "nb-aerial" / "BakerLake_2017_clipped.gpkg",
                "Cinqclasses", "1=forest,2=water,4=building"),
        target=(DATA / "nb-aerial" / "23322E759967N_clipped_1m_2of2.tif", DATA / "nb-aerial" / "BakerLake_2017_clipped.gpkg",
                "Cinqclasses", "1=forest,2=water,4=building"),
        background=None, gsd=None, split="blocks:64", target_split="blocks:32", cal_share=(0.15, 0.0)),
}

#: name -> (TrainConfig overrides, train_model keyword arguments)
# the same pair with every image at 2 m: the 29 px window then sees 58 m of ground (4x the area),
# the cheapest "more context" there is within the reference network's dense evaluation
PAIRS["ma->atlanta@2m"] = dict(PAIRS["ma->atlanta"], gsd=2.0, target_split="blocks:32")

CONFIGS = {
    "default-old": (dict(optimizer="sdlm", augment="dihedral"), {}),          # the defaults before issue 11
    "plain-adam": (dict(optimizer="adam", augment="none"), {}),
    "sdlm-none": (dict(optimizer="sdlm", augment="none"), {}),
    "sdlm-photo": (dict(optimizer="sdlm", augment="none", photometric=0.2), {}),
    "sdlm-perimage": (dict(optimizer="sdlm", augment="none"), dict(normalisation="per-image")),
    "sdlm-photo-perimage": (dict(optimizer="sdlm", augment="none", photometric=0.2), dict(normalisation="per-image")),
    "adam-photo-perimage": (dict(optimizer="adam", augment="none", photometric=0.2), dict(normalisation="per-image")),
    "sdlm-photo-perimage-w2": (dict(optimizer="sdlm", augment="none", photometric=0.2),
                               dict(normalisation="per-image", width=2.0)),
    "sdlm-d4-photo-perimage": (dict(optimizer="sdlm", augment="dihedral", photometric=0.2),
                               dict(normalisation="per-image")),
    "sdlm-d4-photo": (dict(optimizer="sdlm", augment="dihedral", photometric=0.2), {}),
    "sdlm-d4-photo1": (dict(optimizer="sdlm", augment="dihedral", photometric=0.1), {}),
    "sdlm-d4-photo3": (dict(optimizer="sdlm", augment="dihedral", photometric=0.3), {}),
    "sdlm-d4-photo-w2": (dict(optimizer="sdlm", augment="dihedral", photometric=0.2), dict(width=2.0)),
    "sdlm-photo35": (dict(optimizer="sdlm", augment="none", photometric=0.35), {}),
    "sdlm-photo-w2": (dict(optimizer="sdlm", augment="none", photometric=0.2), dict(width=2.0)),
    "sdlm-photo35-w2": (dict(optimizer="sdlm", augment="none", photometric=0.35), dict(width=2.0)),
    "sdlm-photo5": (dict(optimizer="sdlm", augment="none", photometric=0.5), {}),
    "sdlm-d4-perimage": (dict(optimizer="sdlm", augment="dihedral"), dict(normalisation="per-image")),
    "sdlm-photo35-ema": (dict(optimizer="sdlm", augment="none", photometric=0.35, ema=0.998), {}),
    "adam-photo35": (dict(optimizer="adam", augment="none", photometric=0.35), {}),
    "sdlm-photo35-perimage": (dict(optimizer="sdlm", augment="none", photometric=0.35), dict(normalisation="per-image")),
    "sdlm-photo35-perimage-w2": (dict(optimizer="sdlm", augment="none", photometric=0.35),
                                 dict(normalisation="per-image", width=2.0)),
    "sdlm-photo5-w2": (dict(optimizer="sdlm", augment="none", photometric=0.5), dict(width=2.0)),
    # photometric without colour changes (gamma, contrast, brightness, noise; every band alike)
    "sdlm-luma35": (dict(optimizer="sdlm", augment="none", photometric=0.35, photometric_colour=False), {}),
    "sdlm-d4-luma35": (dict(optimizer="sdlm", augment="dihedral", photometric=0.35, photometric_colour=False), {}),
    "sdlm-luma5": (dict(optimizer="sdlm", augment="none", photometric=0.5, photometric_colour=False), {}),
    "sdlm-d4-luma5": (dict(optimizer="sdlm", augment="dihedral", photometric=0.5, photometric_colour=False), {}),
}


def build(image, labels, field, classes, *, background, gsd, count, seed, calibration_share, out, split="halves"):
    from geonav.core.splits import SplitSpec
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, make_dataset
    opts = ClassOptions(class_field=field, classes=classes)
    for n in (count, count // 2, count // 4, count // 8, count // 16):
        cfg = DatasetConfig(method="B", count=max(n, 50), background=background, seed=seed, gsd_m=gsd,
                            split=SplitSpec.parse(split, test_share=0.5, calibration_share=calibration_share))
        try:
            return make_dataset([ImagePair(str(image), str(labels))], opts, cfg, out).training_set
        except InputError as exc:
            if "more than the data can give" not in str(exc):
                raise
    raise RuntimeError(f"no dataset possible from {image}")


def ece_noise_floor(prob: np.ndarray, draws: int = 200, seed: int = 0) -> float:
    """The ECE a perfectly calibrated model with these probabilities would show on this many patterns:
    labels drawn as Bernoulli(p) (the mean over classes and ``draws`` draws). A measured ECE near it
    is as good as this test set can tell."""
    from geonav.core.calibration import expected_calibration_error
    rng = np.random.default_rng(seed)
    return float(np.mean([np.mean(expected_calibration_error(prob, (rng.random(prob.shape) < prob).astype(int)))
                          for _ in range(draws)]))


def run_pair(name, spec, configs, args, work: Path) -> list[dict]:
    from geonav.core.metrics import classification_report
    from geonav.ml.evaluate import raw_outputs
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.evaluate import calibrate_bundle, check_dataset_range, evaluate_bundle, model_inputs
    from geonav.pipeline.train import train_model

    t0 = time.perf_counter()
    src = build(*spec["source"], background=spec["background"], gsd=spec["gsd"], count=args.count, seed=0,
                calibration_share=spec["cal_share"][0], out=work / f"{name}-src.npz", split=spec["split"])
    gsd = src.gsd_m
    tgt = build(*spec["target"], background=spec["background"], gsd=gsd, count=4000, seed=1,
                calibration_share=spec["cal_share"][1], out=work / f"{name}-tgt.npz", split=spec["target_split"])
    from geonav.pipeline.evaluate import subsample_split
    # the target's non-test blocks (its "train" split) give the calibration sample: never the test pixels
    tgt_test, tgt_cal = tgt.select("test"), subsample_split(tgt.select("train"), 500, seed=2)
    print(f"{name}: source {len(src)} patterns ({src.meta['counts']['sampled']}), target test {len(tgt_test)}, "
          f"target calibration {len(tgt_cal)}, GSD {gsd}, {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for cname in configs:
        over, kw = CONFIGS[cname]
        cfg = TrainConfig(epochs=args.epochs, patience=args.patience, seed=args.seed, device="cpu", threads=args.threads, **over)
        t1 = time.perf_counter()
        res = train_model(work / f"{name}-src.npz", work / f"{name}-{cname}.lrnav", config=cfg, **kw)
        b = res.bundle
        same = res.evaluation
        if b.normalisation == "dataset":
            try:
                check_dataset_range(b, tgt, path="target")
            except InputError as exc:
                print(f"  note: {exc}")
        # cross-area: the target's per-image statistics come with its dataset (image-level, label-free)
        raw_t = raw_outputs(b.net, model_inputs(b, tgt_test), mean=b.mean, std=b.std, device="cpu")
        cross = evaluate_bundle(b, tgt_test, device="cpu", raw=raw_t)
        ba_cal = ece_floor = None
        try:
            cal = calibrate_bundle(b, tgt_cal, device="cpu", source="target calibration")
            after = evaluate_bundle(replace(b, calibration=cal), tgt_test, device="cpu", raw=raw_t)
            # decisions after target calibration: argmax of the target-calibrated probabilities (priors shift)
            p_cal = cal.apply(raw_t, axis=1)
            ba_cal = classification_report(2 * p_cal - 1, tgt_test.targets,
                                           class_names=b.class_names, method=b.method).balanced_accuracy
            ece_floor = ece_noise_floor(p_cal)
        except InputError as exc:
            print(f"  note: no target calibration: {exc}")
            after = None
        row = {"pair": name, "config": cname, "same_image_balanced": same.report.balanced_accuracy,
               "cross_balanced": cross.report.balanced_accuracy, "cross_balanced_target_cal": ba_cal,
               "cross_ece_source_cal": None if cross.ece is None else float(np.mean(cross.ece)),
               "cross_ece_raw": float(np.mean(cross.ece_raw)),
               "cross_ece_target_cal": None if after is None else float(np.mean(after.ece)), "target_cal_patterns": len(tgt_cal),
               "ece_floor_target_cal": ece_floor, "target_test_patterns": len(tgt_test),
               "epochs": len(res.history), "best_epoch": res.best_epoch, "patterns_per_s": res.patterns_per_s,
               "seconds": time.perf_counter() - t1}
        rows.append(row)
        print(f"  {cname:<26} same {row['same_image_balanced']:.3f}  cross {row['cross_balanced']:.3f}  "
              f"(tgt-cal {ba_cal or float('nan'):.3f})  ECE src-cal {row['cross_ece_source_cal'] or float('nan'):.3f}  ECE tgt-cal {row['cross_ece_target_cal'] or float('nan'):.3f}  "
              f"({row['epochs']} ep, {row['seconds']:.0f} s)", flush=True)
    return rows


def main() -> None:
    if "--loao" in sys.argv[1:]:  # leave-one-area-out, both architectures, pixel by pixel
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from cross_area_context import main as loao_main
        raise SystemExit(loao_main(sys.argv[1:]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default=",".join(PAIRS))
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--count", type=int, default=20000, help="source patterns (all splits)")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--patience", type=int, default=4, help="early-stopping patience (epochs)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for name in args.pairs.split(","):
            rows += run_pair(name, PAIRS[name], args.configs.split(","), args, Path(d))
    print("\n| pair | config | same-image balanced acc. | cross-area balanced acc. | cross ECE (source cal.) "
          "| cross ECE (target cal., <=500) |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['pair']} | {r['config']} | {r['same_image_balanced']:.3f} | {r['cross_balanced']:.3f} | "
              f"{r['cross_ece_source_cal'] if r['cross_ece_source_cal'] is None else round(r['cross_ece_source_cal'], 3)} | "
              f"{r['cross_ece_target_cal'] if r['cross_ece_target_cal'] is None else round(r['cross_ece_target_cal'], 3)} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
