"""Merge ``bench_cross_area.py --json`` files (one per seed) into the cross-area table of guide-training §8.

Usage: ``.venv/bin/python benchmarks/cross_area_table.py cross-s0.json cross-s1.json ...``

One row per configuration, one column group per pair: the mean over the files (seeds) and, in brackets,
the range; the last column is the mean over pairs of the cross-area balanced accuracy, the figure the
defaults are chosen by.
"""
from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np

METRICS = [("same_image_balanced", "same-image"), ("cross_balanced", "cross"),
           ("cross_ece_target_cal", "ECE, target cal.")]
#: printed once per pair under the table: the ECE a perfectly calibrated model shows on that test set
FLOOR = "ece_floor_target_cal"


def fmt(v: list[float]) -> str:
    v = [x for x in v if x is not None]
    if not v:
        return "—"
    return f"{np.mean(v):.3f} ({min(v):.2f}–{max(v):.2f})" if len(v) > 1 else f"{v[0]:.3f}"


def main(paths: list[str]) -> int:
    cells: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    pairs: list[str] = []
    configs: list[str] = []
    for p in paths:
        for r in json.load(open(p)):
            pairs += [r["pair"]] if r["pair"] not in pairs else []
            configs += [r["config"]] if r["config"] not in configs else []
            for key in [k for k, _ in METRICS] + [FLOOR]:
                cells[(r["config"], r["pair"], key)].append(r.get(key))
    head = ["configuration"] + [f"{pair}: {label}" for pair in pairs for _, label in METRICS] + ["mean cross"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    rows = []
    for c in configs:
        means = [np.mean(cells[(c, p, "cross_balanced")]) for p in pairs if cells[(c, p, "cross_balanced")]]
        rows.append((float(np.mean(means)) if len(means) == len(pairs) else float("nan"), c))
    for mean_cross, c in sorted(rows, key=lambda t: -np.nan_to_num(t[0], nan=-1)):
        vals = [fmt(cells[(c, p, k)]) for p in pairs for k, _ in METRICS]
        mc = f"**{mean_cross:.3f}**" if np.isfinite(mean_cross) else "— (not every pair)"
        print("| " + " | ".join([f"`{c}`"] + vals + [mc]) + " |")
    for p in pairs:
        floor = [v for c in configs for v in cells[(c, p, FLOOR)] if v is not None]
        if floor:
            print(f"\n{p}: a perfectly calibrated model would show an ECE of {np.mean(floor):.3f} on its test set "
                  f"(sampling noise alone; mean over {len(floor)} runs)")
    print(f"\n({len(paths)} files: {', '.join(paths)})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
