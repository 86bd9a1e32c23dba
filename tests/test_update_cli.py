"""``lrnav-geo update``: fine-tune from new labels with a memory; the refusals, through the CLI."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cycle_helpers import write_ma_model
from conftest import MA_IMAGE, MA_LABELS

LABEL_OPTS = ("--class-field", "class", "--classes", "1=building", "--background", "other")
FAST = ("--count", "400", "--epochs", "1", "--per-class", "50", "--device", "cpu")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return write_ma_model(tmp_path_factory.mktemp("m") / "ma.lrnav")


def test_update_writes_model_memory_and_rates(run_cli, model, tmp_path):
    from geonav.io.memoryfile import load_memory
    from geonav.ml.bundle import load_model
    from geonav.pipeline.update import bundle_fingerprint_for_memory

    mem = tmp_path / "mem.npz"
    out = tmp_path / "ma2.lrnav"
    code, stdout, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *LABEL_OPTS, *FAST,
                                "-o", out, "--memory", mem, "--json", tmp_path / "r.json")
    assert code == 0, err
    assert "classification rates before and after" in stdout and "memory" in stdout
    b = load_model(out)
    assert b.class_names == ("building", "other") and len(b.meta["updates"]) == 1
    m = load_memory(mem, fingerprint=bundle_fingerprint_for_memory(b))
    counts = m.counts()
    assert counts["building"]["short"] > 0 and counts["other"]["short"] > 0
    doc = json.loads((tmp_path / "r.json").read_text())
    new = doc["rates"]["new_labels"]
    assert new["before"]["patterns"] == new["after"]["patterns"] > 0
    assert doc["rates"]["memory"]["before"] is None  # the memory was empty before the first update
    # a second update from the new model with the same memory: the memory is now rated before and after
    out3 = tmp_path / "ma3.lrnav"
    code, stdout, err = run_cli("update", out, MA_LABELS, "--image", MA_IMAGE, *LABEL_OPTS, *FAST, "--seed", "1",
                                "-o", out3, "--memory", mem, "--json", tmp_path / "r3.json")
    assert code == 0, err
    doc3 = json.loads((tmp_path / "r3.json").read_text())
    assert doc3["rates"]["memory"]["before"]["patterns"] == len(m)
    m3 = load_memory(mem)
    assert m3.meta["updates"] == 2 and len(m3) >= len(m)


def test_refuses_labels_outside_the_image(run_cli, model, tmp_path):
    far = tmp_path / "far.geojson"
    far.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"class": 1},
         "geometry": {"type": "Polygon", "coordinates": [[[-60.0, 10.0], [-60.0, 10.001], [-59.999, 10.001],
                                                          [-60.0, 10.0]]]}}]}))
    code, _, err = run_cli("update", model, far, "--image", MA_IMAGE, *LABEL_OPTS, *FAST, "-o", tmp_path / "x.lrnav")
    assert code == 1 and "do not overlap" in err and "Traceback" not in err
    assert not (tmp_path / "x.lrnav").exists()


def test_reports_labels_partly_outside_the_image(run_cli, model, tmp_path):
    import geopandas as gpd
    import shapely
    gdf = gpd.read_file(MA_LABELS)
    b = gdf.total_bounds
    extra = gpd.GeoDataFrame({"class": [1]}, geometry=[shapely.box(b[2] + 500, b[3] + 500, b[2] + 520, b[3] + 520)],
                             crs=gdf.crs)
    path = tmp_path / "more.gpkg"
    gpd.GeoDataFrame(np.concatenate([gdf[["class"]].values, extra[["class"]].values]).ravel(),
                     columns=["class"], geometry=list(gdf.geometry) + list(extra.geometry), crs=gdf.crs).to_file(path)
    code, _, err = run_cli("update", model, path, "--image", MA_IMAGE, *LABEL_OPTS, *FAST, "-o", tmp_path / "x.lrnav")
    assert code == 0 and "1 of 406 'building' label feature(s) lie outside" in err and "not used" in err


def test_refuses_memory_of_another_model(run_cli, model, tmp_path):
    from geonav.core.memory import PatternMemory
    from geonav.io.memoryfile import save_memory
    mem = tmp_path / "other.npz"
    save_memory(mem, PatternMemory.empty(class_names=["building", "other"], method="B", fingerprint="0123456789abcdef",
                                         channels=3, patch_px=29))
    code, _, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *LABEL_OPTS, *FAST,
                           "-o", tmp_path / "x.lrnav", "--memory", mem)
    assert code == 1 and "belongs to another model" in err
    assert not (tmp_path / "x.lrnav").exists()


def test_refuses_unknown_class_unless_added(run_cli, model, tmp_path):
    opts = ("--class-field", "class", "--classes", "1=roof", "--background", "other")
    code, _, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *opts, *FAST, "-o", tmp_path / "x.lrnav")
    assert code == 1 and "'roof'" in err and "does not have" in err
    code, _, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *opts, *FAST, "--add-classes",
                           "-o", tmp_path / "y.lrnav")
    assert code == 0, err
    from geonav.ml.bundle import load_model
    b = load_model(tmp_path / "y.lrnav")
    assert b.class_names == ("building", "other", "roof") and b.net.arch.n_classes == 3
