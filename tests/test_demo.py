"""The demo pipeline end to end on the bundled Massachusetts tile (small settings)."""
import dataclasses
import json
import re

import numpy as np
import pytest
import rasterio
from shapely.geometry import LineString, shape

from geonav.pipeline.demo import DemoPlan, default_samples_dir, run_demo


@pytest.mark.slow
def test_demo_runs_end_to_end_and_resumes(tmp_path, run_cli, capsys):
    plan = dataclasses.replace(DemoPlan(), epochs=1, minutes=0.2)
    out = tmp_path / "demo"
    res = run_demo(out, plan=plan, device="cpu")
    for key in ("masks", "dataset", "model", "probs", "cost", "route", "figure"):
        assert (out / res.files[key].split("/")[-1]).exists(), key
    with rasterio.open(res.files["cost"]) as ds:
        assert ds.crs.to_epsg() == 26986 and ds.count == 1
        cost = ds.read(1, masked=True)
    assert float(cost.min()) >= 1.0  # the profile's c_min floor
    fc = json.loads((out / "route.geojson").read_text())
    assert fc["type"] == "FeatureCollection"
    lon, lat = np.array(fc["features"][0]["geometry"]["coordinates"]).T
    assert (-71.2 < lon).all() and (lon < -71.1).all() and (42.2 < lat).all() and (lat < 42.4).all()
    assert res.route["length_m"] > 0 and res.route["energy_kj"] > 0 and len(res.legs) == 2

    # the route never touches the exclusion zone
    zone_file = default_samples_dir() / plan.exclusion
    zone = shape(json.loads(zone_file.read_text())["features"][0]["geometry"])
    line = LineString(np.c_[lon, lat])
    assert not line.intersects(zone)

    # the summary the command prints: cli/units.py's one format
    from geonav_cli.demo import render_demo
    from table_format import assert_route_table, table
    capsys.readouterr()
    render_demo(res)
    text = capsys.readouterr().out
    assert [r[0] for r in assert_route_table(text)][-1] == "route"
    assert all(re.fullmatch(r"\d{1,3}(,\d{3})*\.\d|kept", r[1]) for r in table(text, ["step", "time s"]))
    assert re.search(r"^battery: [\d,]+\.\d kJ needed of [\d,]+\.\d kJ usable \([\d,]+\.\d kJ minus reserve\): "
                     r"(suffices|DOES NOT suffice)$", text, re.M)

    # a rerun keeps every finished step
    steps = []
    run_demo(out, plan=plan, device="cpu", on_step=lambda name, what: steps.append((name, what)))
    assert all(what == "skip" for _, what in steps) and len(steps) == 5
