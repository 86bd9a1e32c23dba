"""Generic classes: several label values mapped to one class through rasterize, dataset and update."""
from __future__ import annotations

import geopandas as gpd
import numpy as np
import rasterio
import rasterio.features

from conftest import NB1, NB_LABELS
from cycle_helpers import write_ma_model
from geonav.io.datasetfile import read_dataset
from geonav.io.maskfile import read_masks_tif

GENERIC = ("--class-field", "Cinqclasses", "--classes", "2=obstacle,4=obstacle,1=clearance,3=clearance")


def _reference(values):
    with rasterio.open(NB1) as ds:
        tr, shape, crs = ds.transform, ds.shape, ds.crs
    g = gpd.read_file(NB_LABELS).to_crs(crs)
    sel = g[g["Cinqclasses"].astype(str).str.strip().isin(values)]
    return rasterio.features.rasterize([(geom, 1) for geom in sel.geometry], out_shape=shape, transform=tr) == 1


def test_rasterize_merges_values_into_generic_classes(run_cli, tmp_path):
    out = tmp_path / "m.tif"
    code, _, err = run_cli("rasterize", NB1, NB_LABELS, *GENERIC, "-o", out, "--quicklook", tmp_path / "q.png")
    assert code == 0, err
    lm, _ = read_masks_tif(out)
    assert lm.class_names == ("obstacle", "clearance")
    obstacle = _reference({"2", "4"})
    assert obstacle.any() and np.array_equal(lm.masks[0], obstacle & lm.valid)  # GDAL's burn of water ∪ building
    assert np.array_equal(lm.masks[1], _reference({"1", "3"}) & lm.valid)


def test_dataset_and_update_take_generic_classes(run_cli, tmp_path):
    ds = tmp_path / "g.npz"
    code, _, err = run_cli("dataset", NB1, NB_LABELS, *GENERIC, "--method", "B", "--background", "other",
                           "--count", "300", "--split", "blocks:64", "-o", ds, "--no-quicklook")
    assert code == 0, err
    ts = read_dataset(ds)
    assert ts.class_names == ("obstacle", "clearance", "other")
    model = write_ma_model(tmp_path / "g.lrnav", classes=("obstacle", "clearance", "other"))
    code, _, err = run_cli("update", model, NB_LABELS, "--image", NB1, *GENERIC, "--background", "other",
                           "--count", "300", "--epochs", "1", "--per-class", "20", "--device", "cpu",
                           "-o", tmp_path / "g2.lrnav", "--memory", tmp_path / "mem.npz")
    assert code == 0, err
    from geonav.io.memoryfile import load_memory
    counts = load_memory(tmp_path / "mem.npz").counts()
    assert counts["obstacle"]["short"] > 0 and counts["clearance"]["short"] > 0
