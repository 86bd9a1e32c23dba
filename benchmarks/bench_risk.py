"""Routes that know what they risk: risk λ x hazard limit on ground the model never saw.

Usage::

    .venv/bin/python benchmarks/bench_risk.py [--model MODEL.lrnav | --train chips|patches] [--targets atlanta]
        [--pairs 20] [--lambdas 0,0.5,1,2] [--limits none,0.9,0.8,0.7,0.5,0.35,0.2] [--seed 0]
        [--save-model M.lrnav] [--json out.json]

Without ``--model`` the model is trained first with the **current defaults** of ``lrnav-geo dataset``
and ``lrnav-geo train`` (the commands of README "Training sets" / "Train, evaluate, calibrate": a chips
set of 128 px chips, buildings vs ``other``, and the network ``train`` picks for it — the context
network, with ``train``'s own epochs and early stop (no ``--time-budget``: a wall-clock budget would
train less on a loaded machine); ``--train patches``: the reference CNN on a Method B patch set of
30 000 patterns, halves, seed 0) on ``../shared/data/massachusetts-buildings`` — so the figures follow
the defaults as they change. The target areas are others of ``../shared/data``:

* ``atlanta``: SpaceNet Atlanta (0.5 m RGBA, UTM 16N; ``classify`` resamples it to the model's 1 m),
  64 building polygons;
* ``nairobi_0``, ``kampala_0``, ``tanzania_0``: openaerialmap mosaics (0.3 m Web Mercator, resampled the
  same way); their OSM labels miss some buildings, so "hazard pixels crossed" undercounts there;
* ``ma_test`` (a reference, not unseen ground): the bottom half of the training tile, the dataset's
  test split (``--split halves``, the default of both kinds of set) — never trained on. It shows what
  the settings do where the model knows the kind of ground.

On each target: classify once (``classify_image``, float32), burn the true buildings on the output
grid (pixel centres), draw ``--pairs`` start/goal pairs (seeded) on valid ground that is truly not a
building and whose building probability is below the strictest limit (so every setting can start
there), at least ``--min-apart-m`` apart, and route each pair under every setting with the demo
profile's weights (building 30, other −25, c_unknown 30, c_min 1), 8-connected. Per setting, over all
pairs:

* **hazard px**: route pixels (vertices) on a true building, summed;
* **length**: summed route length, and its ratio to the λ = 0, no-limit baseline;
* **regret**: true cost of the route over the least true cost − 1 (true cost: the profile's cost with
  probability 1 for the labelled class, :func:`geonav.core.mission.true_cost_map`), mean and median;
* **no route**: pairs the setting cannot connect (hazard pixels wall them off).

Prints a Markdown table per target and over all targets, and the best setting meeting the target
(hazard pixels cut by >= 80 % at <= 10 % more length), picking the least regret among those.
"""
from __future__ import annotations

import argparse
import json
import subprocess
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

SOURCE = (DATA / "massachusetts-buildings" / "22978945_15.tif", DATA / "massachusetts-buildings" / "buildings_22978945_15.gpkg")
TARGETS = {
    "atlanta": (DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_rgba.tif",
                DATA / "spacenet-atlanta" / "SN4_AOI_6_Atlanta_732701_3729639_buildings.geojson", "building", "yes"),
    **{n: (DATA / "openaerialmap-buildings" / f"{n}.tif", DATA / "openaerialmap-buildings" / f"{n}_buildings.gpkg",
           "class", "1") for n in ("nairobi_0", "kampala_0", "tanzania_0", "nairobi_1", "tanzania_1")},
    "ma_test": (SOURCE[0], SOURCE[1], "class", "1"),
}
WEIGHTS = {"building": 30.0, "other": -25.0}
C_UNKNOWN, C_MIN = 30.0, 1.0


def train_default_model(work: Path, threads: int, *, kind: str = "chips", budget_min: float | None = None) -> Path:
    """Train with the current defaults of ``lrnav-geo dataset`` / ``train`` (README's commands).

    ``kind`` "chips": a chips set and the network ``train`` picks for it (the context network), with
    ``--time-budget budget_min`` if given; "patches": the reference CNN's
    patch set (Method B, 30 000 patterns, halves) and ``train``'s defaults.
    """
    exe = str(ROOT / ".venv" / "bin" / "lrnav-geo")
    img, labels = SOURCE
    if kind == "chips":
        data, model = work / "ma.lrchips", work / "ma.lrnav"
        subprocess.run([exe, "--progress", "none", "dataset", str(img), str(labels), "--class-field", "class",
                        "--classes", "1=building", "--background", "other", "--chip-px", "128", "-o", str(data),
                        "--no-quicklook"], check=True, stdout=subprocess.DEVNULL)
        extra = [] if budget_min is None else ["--time-budget", f"{budget_min:g}"]
    else:
        data, model = work / "ma_b.npz", work / "ma_b.lrnav"
        subprocess.run([exe, "--progress", "none", "dataset", str(img), str(labels), "--class-field", "class",
                        "--classes", "1=building", "--method", "B", "--background", "other", "--count", "30000",
                        "--split", "halves", "--seed", "0", "-o", str(data), "--no-quicklook"],
                       check=True, stdout=subprocess.DEVNULL)
        extra = []
    subprocess.run([exe, "--progress", "none", "train", str(data), "-o", str(model), "--seed", "0", "--threads",
                    str(threads)] + extra, check=True, stdout=subprocess.DEVNULL)
    return model


def prepare_target(name: str, model_path: Path, work: Path):
    """Probabilities (K, H, W), grid and true building mask of a target, at the model's GSD."""
    from geonav import load_model
    from geonav.core.masks import burn_labels
    from geonav.io.rasters import open_raster
    from geonav.io.vectors import read_labels
    from geonav.pipeline.classify import classify_image

    img, labels, field, value = TARGETS[name]
    if name == "ma_test":                       # the bottom half of the training tile (the test split)
        import rasterio
        from rasterio.windows import Window as RioWindow
        with rasterio.open(img) as ds:
            win = RioWindow(0, ds.height // 2, ds.width, ds.height - ds.height // 2)
            prof = ds.profile
            prof.update(height=win.height, width=win.width, transform=ds.window_transform(win))
            data = ds.read(window=win)
        img = work / "ma_test.tif"
        with rasterio.open(img, "w", **prof) as dst:
            dst.write(data)
    bundle = load_model(model_path)
    probs_path = work / f"{name}_probs.tif"
    res = classify_image(bundle, img, probs_path, device="cpu", precision="fp32", quicklook=False)
    with open_raster(probs_path) as src:
        probs, _ = src.read()
        grid = src.grid
    probs = probs.astype(np.float32)
    lab = read_labels(grid, path=labels, class_field=field, classes=[(value, "building")])
    truth = burn_labels(lab, grid).masks[0]
    return probs, grid, truth, tuple(res.class_names)


def draw_pairs(probs, names, truth, grid, n: int, min_apart_m: float, p_max: float, rng) -> list:
    b = probs[names.index("building")]
    ok = np.isfinite(b) & ~truth & (b < p_max)
    from scipy.ndimage import binary_erosion
    ok &= binary_erosion(ok, iterations=2)          # not on the edge of a doubtful or true building
    rr, cc = np.nonzero(ok)
    dx = float(np.mean(grid.step_lengths_m()[0]))
    pairs = []
    tries = 0
    while len(pairs) < n and tries < 100_000:
        tries += 1
        i, j = rng.integers(0, rr.size, 2)
        if np.hypot(rr[i] - rr[j], cc[i] - cc[j]) * dx >= min_apart_m:
            pairs.append(((int(rr[i]), int(cc[i])), (int(rr[j]), int(cc[j]))))
    if len(pairs) < n:
        raise SystemExit(f"only {len(pairs)} pairs at least {min_apart_m} m apart")
    return pairs


def run_target(name, probs, grid, truth, names, pairs, lambdas, limits, connectivity):
    from geonav.core.cost import Pricing
    from geonav.core.mission import true_cost_map, truth_index
    from geonav.core.risk import path_steps
    from geonav.core.route import measure_path
    from geonav.errors import NoRouteError
    from geonav.pipeline.route import route_on_array

    valid = np.isfinite(probs).all(axis=0)
    w = np.array([WEIGHTS[n] for n in names], np.float32)
    masks = np.zeros((len(names),) + truth.shape, bool)
    masks[names.index("building")] = truth
    tcost = true_cost_map(truth_index(masks, w, names.index("other"), valid), w, C_UNKNOWN, C_MIN, valid)
    dx, dy = grid.step_lengths_m()
    optimal = []
    for a, b in pairs:
        r = route_on_array(tcost, grid, [grid.xy(*a), grid.xy(*b)], connectivity=connectivity)
        optimal.append(r.total("cost"))
    rows = {}
    for lam in lambdas:
        for lim in limits:
            hz = None if lim is None else np.array([lim if n == "building" else np.inf for n in names])
            pricing = Pricing(names, w, C_UNKNOWN, C_MIN, risk=lam, method="B", hazard_limits=hz)
            cost = pricing.cost(probs)
            hazard_px, length, regrets, lengths, failed = 0, 0.0, [], [], 0
            for (a, b), opt in zip(pairs, optimal):
                try:
                    route = route_on_array(cost, grid, [grid.xy(*a), grid.xy(*b)], connectivity=connectivity)
                except NoRouteError:
                    failed += 1
                    lengths.append(np.nan)
                    regrets.append(np.nan)
                    continue
                leg = route.legs[0]
                r, c, _ = path_steps(leg.rows, leg.cols)
                cells = np.unique(np.stack([r, c], 1), axis=0)
                hazard_px += int(truth[cells[:, 0], cells[:, 1]].sum())
                true = measure_path(tcost, leg.rows, leg.cols, dx_m=dx, dy_m=dy,
                                    mobility=__import__("geonav.config", fromlist=["MobilityProfile"]).MobilityProfile(),
                                    c_unknown=C_UNKNOWN, step_m=grid.segment_lengths_m(leg.rows, leg.cols))
                regrets.append(true.cost / opt - 1)
                lengths.append(leg.length_m)
                length += leg.length_m
            rows[(lam, lim)] = dict(hazard_px=hazard_px, length_m=length, lengths=lengths, regrets=regrets,
                                    failed=failed)
    return rows


def summarise(rows, lambdas, limits):
    base = rows[(lambdas[0], limits[0])] if (0.0, None) not in rows else rows[(0.0, None)]
    out = []
    for (lam, lim), r in rows.items():
        both = [(x, y) for x, y in zip(r["lengths"], base["lengths"]) if np.isfinite(x) and np.isfinite(y)]
        ratio = sum(x for x, _ in both) / sum(y for _, y in both) if both else float("nan")
        cut = 1 - r["hazard_px"] / base["hazard_px"] if base["hazard_px"] else float("nan")
        reg = np.array([v for v in r["regrets"] if np.isfinite(v)])
        out.append(dict(risk=lam, limit=lim, hazard_px=r["hazard_px"], cut=cut, length_m=r["length_m"],
                        length_ratio=ratio, regret_mean=float(reg.mean()) if reg.size else float("nan"),
                        regret_median=float(np.median(reg)) if reg.size else float("nan"), failed=r["failed"],
                        routes=len(r["lengths"])))
    return out


def print_table(title, summary):
    print(f"\n{title}\n")
    print("| risk λ | hazard limit | hazard px crossed | cut vs λ=0, none | length (m) | length vs baseline | "
          "regret mean | regret median | no route |")
    print("|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        cut = "n/a" if not np.isfinite(s["cut"]) else f"{s['cut']:.0%}"
        print(f"| {s['risk']:g} | {'none' if s['limit'] is None else s['limit']} | {s['hazard_px']} | "
              f"{cut} | {s['length_m']:,.0f} | {s['length_ratio'] - 1:+.1%} | {s['regret_mean']:.3f} | "
              f"{s['regret_median']:.3f} | {s['failed']} of {s['routes']} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="a trained model (default: train one with the current defaults)")
    ap.add_argument("--targets", default="atlanta", help=f"comma-separated, of {sorted(TARGETS)}")
    ap.add_argument("--pairs", type=int, default=20, help="start/goal pairs per target")
    ap.add_argument("--lambdas", default="0,0.5,1,2")
    ap.add_argument("--limits", default="none,0.9,0.8,0.7,0.5,0.35,0.2",
                    help="building probability limits ('none': no hazard); the issue's grid is none,0.5,0.35,0.2")
    ap.add_argument("--min-apart-m", type=float, default=100.0)
    ap.add_argument("--connectivity", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train", choices=("chips", "patches"), default="chips",
                    help="without --model: train the context network on a chips set (the default) or the "
                         "reference CNN on a patch set")
    ap.add_argument("--train-budget", type=float, default=0.0,
                    help="minutes of context-network training (--time-budget; wall clock, so a loaded machine "
                         "trains less); 0 (default): train's own stopping rule, the same on any machine")
    ap.add_argument("--save-model", default=None, help="keep the trained model at this path")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    lambdas = [float(v) for v in args.lambdas.split(",")]
    limits = [None if v == "none" else float(v) for v in args.limits.split(",")]
    strict = min([v for v in limits if v is not None] or [1.0])
    t0 = time.perf_counter()
    all_rows = {}
    result = {"targets": {}, "args": vars(args)}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        model = Path(args.model) if args.model else train_default_model(
            work, args.threads, kind=args.train, budget_min=args.train_budget or None)
        if args.save_model and not args.model:
            import shutil
            shutil.copyfile(model, args.save_model)
        print(f"model: {model if args.model else 'trained with the current defaults'}", flush=True)
        for t in args.targets.split(","):
            probs, grid, truth, names = prepare_target(t, model, work)
            pairs = draw_pairs(probs, names, truth, grid, args.pairs, args.min_apart_m, strict,
                               np.random.default_rng(args.seed))
            rows = run_target(t, probs, grid, truth, names, pairs, lambdas, limits, args.connectivity)
            summ = summarise(rows, lambdas, limits)
            print_table(f"{t}: {grid.height}x{grid.width} px at {float(np.mean(grid.step_lengths_m()[0])):.2f} m, "
                        f"{args.pairs} pairs, true building share {truth.mean():.1%}", summ)
            result["targets"][t] = summ
            for k, r in rows.items():
                acc = all_rows.setdefault(k, dict(hazard_px=0, length_m=0.0, lengths=[], regrets=[], failed=0))
                for f in ("hazard_px", "length_m", "failed"):
                    acc[f] += r[f]
                acc["lengths"] += r["lengths"]
                acc["regrets"] += r["regrets"]
    overall = summarise(all_rows, lambdas, limits)
    if len(result["targets"]) > 1:
        print_table("all targets", overall)
    result["all"] = overall
    ok = [s for s in overall if s["cut"] >= 0.8 and s["length_ratio"] - 1 <= 0.10 and s["failed"] == 0]
    if ok:
        best = min(ok, key=lambda s: (s["regret_mean"], s["length_ratio"]))
        print(f"\nmeets the target (>= 80 % fewer hazard pixels, <= 10 % longer, every pair routed): "
              + ", ".join(f"λ {s['risk']:g} / limit {s['limit']}" for s in ok)
              + f"; least mean regret: λ {best['risk']:g}, limit {best['limit']}")
    else:
        print("\nno setting meets the target (>= 80 % fewer hazard pixels at <= 10 % more length, every pair routed)")
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
