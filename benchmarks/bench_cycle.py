"""The cyclic update on real imagery: regret of update vs static vs oracle, and one cycle's seconds.

Data: the Massachusetts sample tile with its real building polygons as the truth (``building``; every
other pixel ``other``). Two starting classifiers, Method B, trained on the **top half** only
(``dataset --split halves``, ``--count`` patterns): a 1-epoch model and a trained one (``--epochs``).
Missions run in the **bottom half**, which neither model saw. Profile: ``building = 30``, ``other =
-20`` on ``c_unknown = 30`` (true cost 60 on buildings, 10 elsewhere; hazard = true cost >= 45).

Per model and mission: ``simulate_mission`` (sensor 30 m, a cycle every 100 m, fine-tuning
``--ft-epochs`` per cycle) and its summary: the regret of the update, perceive-only, static and
oracle drives, hazard pixels driven, hazard steps on already-perceived ground, and the per-cycle
seconds (patterns, fine-tune + recalibrate, re-cost, replan: full D* Lite search after the model
changed, incremental replans between).

    .venv/bin/python benchmarks/bench_cycle.py                 # 2 models x 3 missions, ~5-10 minutes on 2 cores
    .venv/bin/python benchmarks/bench_cycle.py --missions 1 --count 3000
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

IMAGE = ROOT / "sample_tiles" / "massachusetts-buildings" / "22978945_15.tif"
LABELS = ROOT / "sample_tiles" / "massachusetts-buildings" / "buildings_22978945_15.gpkg"
PROFILE = """[cost]
c_unknown = 30.0
c_min = 1.0
[cost.weights]
building = 30.0
other = -20.0
"""
#: missions in the bottom half (rows >= 451 of 901), pixel (row, col) start -> goal, through built-up ground
MISSIONS = [((516, 49), (640, 330)), ((469, 328), (703, 113)), ((640, 900), (880, 1150))]


def _xy(grid, rc):
    x, y = grid.xy(rc[0], rc[1])
    return float(x), float(y)


def _models(work: Path, count: int, epochs: int, threads: int) -> dict[str, Path]:
    from geonav.core.splits import SplitSpec
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.dataset import ClassOptions, DatasetConfig, ImagePair, make_dataset
    from geonav.pipeline.train import train_model

    ds = work / "top.npz"
    opts = ClassOptions(class_field="class", classes="1=building")
    make_dataset([ImagePair(str(IMAGE), str(LABELS))], opts,
                 DatasetConfig(method="B", count=count, split=SplitSpec.parse("halves"), background="other", seed=0),
                 ds)
    out = {}
    for name, ep in (("1-epoch", 1), (f"trained ({epochs} epochs)", epochs)):
        path = work / f"model_{ep}.lrnav"
        t = time.perf_counter()
        s = train_model(ds, path, config=TrainConfig(epochs=ep, optimizer="adam", patience=ep, threads=threads, seed=0))
        print(f"model {name}: {time.perf_counter() - t:.0f} s, test (bottom half) balanced accuracy "
              f"{s.evaluation.report.balanced_accuracy:.3f}", flush=True)
        out[name] = path
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=6000, help="patterns of the starting models' dataset")
    ap.add_argument("--epochs", type=int, default=6, help="epochs of the trained starting model")
    ap.add_argument("--missions", type=int, default=len(MISSIONS))
    ap.add_argument("--ft-epochs", type=int, default=2, help="fine-tuning epochs per cycle")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--figure", default=None, help="copy the trained model's first mission figure here (PNG)")
    args, _ = ap.parse_known_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    from geonav.io.rasters import open_raster
    from geonav.ml.train import TrainConfig
    from geonav.pipeline.dataset import ClassOptions
    from geonav.pipeline.simulate import SimulateConfig, simulate_mission

    with open_raster(str(IMAGE)) as src:
        grid = src.grid
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "mission.toml").write_text(PROFILE)
        models = _models(work, args.count, args.epochs, args.threads)
        cfg = SimulateConfig(train=TrainConfig(epochs=args.ft_epochs, optimizer="adam", patience=1,
                                               threads=args.threads))
        opts = ClassOptions(class_field="class", classes="1=building")
        for name, path in models.items():
            for k, (a, b) in enumerate(MISSIONS[:args.missions]):
                t = time.perf_counter()
                res = simulate_mission(path, IMAGE, LABELS, opts, profile=work / "mission.toml", start=_xy(grid, a),
                                       goal=_xy(grid, b), crs=grid.crs.to_wkt(), out_dir=work / f"sim_{k}",
                                       background="other", config=cfg)
                s = res.summary
                s["wall_s"] = time.perf_counter() - t
                s["cycle_rows"] = res.drives["update"].cycles
                results.append((name, k, s))
                if args.figure and k == 0 and name.startswith("trained"):
                    import shutil
                    shutil.copyfile(res.outputs["figure"], args.figure)
                print(f"{name:<22} mission {k + 1}: regret update {s['regret']['update']:6.1%}  perceive-only "
                      f"{s['regret']['perceive_only']:6.1%}  static {s['regret']['static']:6.1%}  oracle "
                      f"{s['regret']['oracle']:.1%};  hazard px update/perceive/static/oracle "
                      f"{s['hazard_pixels']['update']}/{s['hazard_pixels']['perceive_only']}/"
                      f"{s['hazard_pixels']['static']}/{s['hazard_pixels']['oracle']};  on perceived ground "
                      f"{s['hazard_steps_on_perceived_ground']['update']};  {s['cycles']} cycles, {s['wall_s']:.0f} s",
                      flush=True)
    print()
    print(f"{'model':<22} {'mean regret update':>18} {'perceive-only':>13} {'static':>8} {'cut vs static':>13} "
          f"{'hazard px upd/static':>20} {'on perceived':>12}")
    for name in models:
        rs = [s for n, _, s in results if n == name]
        ru = float(np.mean([s["regret"]["update"] for s in rs]))
        rp = float(np.mean([s["regret"]["perceive_only"] for s in rs]))
        rst = float(np.mean([s["regret"]["static"] for s in rs]))
        hu = sum(s["hazard_pixels"]["update"] for s in rs)
        hs = sum(s["hazard_pixels"]["static"] for s in rs)
        hp = sum(s["hazard_steps_on_perceived_ground"]["update"] for s in rs)
        cut = 1 - ru / rst if rst > 0 else float("nan")
        print(f"{name:<22} {ru:>18.1%} {rp:>13.1%} {rst:>8.1%} {cut:>13.0%} {f'{hu}/{hs}':>20} {hp:>12}")
    keys = ("patterns_s", "train_s", "calibrate_s", "recost_s", "full_replan_s", "incremental_replan_s")
    rows = [c for _, _, s in results for c in s["cycle_rows"] if "finetune_s" in c]
    if rows:
        means = {k: float(np.mean([c.get(k, 0.0) for c in rows])) for k in keys}
        inc = [c["incremental_replan_s"] / max(c["incremental_replans"], 1) for c in rows]
        print(f"\none learning cycle, mean of {len(rows)} ({args.threads} torch threads): "
              + ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in means.items())
              + f"; total {sum(means.values()):.2f} s; one incremental replan {np.mean(inc) * 1000:.1f} ms vs one "
              f"full (re)plan {means['full_replan_s'] * 1000:.1f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps([{"model": n, "mission": k, **s} for n, k, s in results], indent=1,
                                              default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
