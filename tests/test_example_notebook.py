"""docs/example-notebook.md runs: its python cells, in order, in one namespace (as a notebook would)."""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from PIL import Image

DOC = Path(__file__).resolve().parents[1] / "docs" / "example-notebook.md"


def test_the_worked_example_runs_and_plots(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cells = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    assert len(cells) == 7
    ns: dict = {"__name__": "example"}
    for i, cell in enumerate(cells, 1):
        exec(compile(cell, f"{DOC.name} cell {i}", "exec"), ns)
    probs, cost, route, grid = ns["probs"], ns["cost"], ns["route"], ns["window_grid"]
    assert probs.shape == (2, 320, 400) and np.isnan(probs.values[:, :14]).all()
    inner = probs.values[:, 14:-14, 14:-14]
    assert np.isfinite(inner).mean() > 0.9
    assert np.nanmin(cost) >= ns["profile"].cost.c_min
    leg = route.legs[0]
    assert (leg.rows[0], leg.cols[0], leg.rows[-1], leg.cols[-1]) == (20, 20, 300, 380)
    assert np.all(np.isfinite(cost[leg.rows, leg.cols]))          # never through nodata
    straight = float(np.hypot(280, 360))                           # ~1 m pixels
    assert straight * 0.95 < leg.length_m < straight * 1.6
    risk = ns["risk"].route
    assert risk.hazard_classes == ("building",) and 0.0 <= risk.hazard_p_max <= 1.0
    assert not np.isposinf(cost).any()                              # priced without the limit
    assert 0.0 < risk.expected_m["building"] < leg.length_m           # a 3-epoch net's scores need not sum to 1
    png = Path(ns["figure"])
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] >= 400
    assert os.path.isfile(os.path.join(ns["work"], "route.geojson"))
