"""The context network in the cyclic update: ``update`` with a memory of chips, the memory refused by the other
architecture, and ``simulate`` re-costing through the engine."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import MA_IMAGE, MA_LABELS

TRUTH = ("--class-field", "class", "--classes", "1=building", "--background", "other")


@pytest.fixture(scope="module")
def ctx_model(tmp_path_factory):
    from geonav.ml.train_chips import ChipTrainConfig
    from geonav.pipeline.chips import ChipsConfig, make_chips
    from geonav.pipeline.dataset import ClassOptions, ImagePair
    from geonav.pipeline.train_context import train_context_model
    d = tmp_path_factory.mktemp("ctx")
    chips = d / "ma.lrchips"
    make_chips([ImagePair(str(MA_IMAGE), str(MA_LABELS))], ClassOptions(class_field="class", classes="1=building"),
               ChipsConfig(chip_px=128, background="other"), chips)
    model = d / "ctx.lrnav"
    train_context_model(chips, model, widths=(8, 16, 32, 32),
                        config=ChipTrainConfig(epochs=2, steps_per_epoch=4, device="cpu", threads=1))
    return d, model


def test_update_learns_the_new_labels_and_keeps_a_memory_of_chips(ctx_model, run_cli, tmp_path):
    from geonav.io.memoryfile import load_memory
    d, model = ctx_model
    mem = tmp_path / "memory.npz"
    out1 = tmp_path / "u1.lrnav"
    code, out, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", out1, "--memory", mem,
                             "--device", "cpu", "--epochs", "1", "--json", tmp_path / "u1.json")
    assert code == 0, err
    assert "pixel recall before and after the update" in out and "new train chips" in out
    import json
    rates = json.loads((tmp_path / "u1.json").read_text())["rates"]["new_labels"]
    assert rates["after"]["balanced_accuracy"] >= rates["before"]["balanced_accuracy"]  # never worse on held-out chips
    m = load_memory(mem)
    assert m.meta["architecture"] == "context" and len(m) > 0
    assert m.patches.shape[-1] == 128 and m.patches.shape[2] == 4  # 3 standardised bands + the labels
    # a second update draws from the memory
    code, out, err = run_cli("update", out1, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", tmp_path / "u2.lrnav",
                             "--memory", mem, "--device", "cpu", "--epochs", "1")
    assert code == 0, err
    assert "from memory" in out and " 0 from memory" not in out


def test_memory_of_the_other_architecture_is_refused_by_name(ctx_model, run_cli, tmp_path):
    from cycle_helpers import write_ma_model
    d, model = ctx_model
    mem = tmp_path / "ctxmem.npz"
    code, _, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", tmp_path / "u.lrnav",
                           "--memory", mem, "--device", "cpu", "--epochs", "1")
    assert code == 0, err
    # the reference network given the context network's memory
    ref = write_ma_model(tmp_path / "ref.lrnav")
    out = tmp_path / "r.lrnav"
    code, _, err = run_cli("update", ref, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", out, "--memory", mem,
                           "--device", "cpu")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "context network (chips)" in lines[0] and "reference network" in lines[0]
    assert not out.exists()
    # and the other way round
    refmem = tmp_path / "refmem.npz"
    code, _, err = run_cli("update", ref, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", out, "--memory", refmem,
                           "--device", "cpu", "--epochs", "1", "--count", "400")
    assert code == 0, err
    out2 = tmp_path / "c.lrnav"
    code, _, err = run_cli("update", model, MA_LABELS, "--image", MA_IMAGE, *TRUTH, "-o", out2, "--memory", refmem,
                           "--device", "cpu", "--epochs", "1")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "reference network (patches)" in lines[0]
    assert not out2.exists()


def test_simulate_with_the_context_network(ctx_model, run_cli, tmp_path):
    import json
    d, model = ctx_model
    prof = tmp_path / "mission.toml"
    prof.write_text("[cost]\nc_unknown = 30.0\nc_min = 1.0\n[cost.weights]\nbuilding = 30.0\nother = -20.0\n")
    out = tmp_path / "sim"
    code, stdout, err = run_cli("simulate", model, MA_IMAGE, MA_LABELS, *TRUTH, "--profile", prof, "--waypoints-crs", "EPSG:26986",
                                "--start", "229118.8,894540.3", "--goal", "229318.8,894470.3", "--epochs", "1",
                                "--cycle-m", "90", "--device", "cpu", "-o", out)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached"]["update"] and summary["cycles"] >= 1
    import csv
    cycles = list(csv.DictReader(open(out / "cycles.csv")))
    assert any(int(float(c["blocks_reclassified"])) > 0 for c in cycles)  # the new model re-costed the window
    from geonav import load_model
    from geonav.ml.context import ContextNet
    assert isinstance(load_model(out / "model_final.lrnav").net, ContextNet)


def test_update_on_an_image_smaller_than_its_chips_names_the_size_not_a_missing_option(ctx_model, run_cli, tmp_path):
    import rasterio
    from rasterio.windows import Window
    d, model = ctx_model
    small = tmp_path / "small.tif"
    with rasterio.open(MA_IMAGE) as src:
        win = Window(400, 400, 300, 60)  # 60 rows at 1 m, with buildings: under one 128 px chip
        with rasterio.open(small, "w", **(src.profile | {"width": 300, "height": 60, "transform": src.window_transform(win)})) as dst:
            dst.write(src.read(window=win))
    out = tmp_path / "u.lrnav"
    code, _, err = run_cli("update", model, MA_LABELS, "--image", small, *TRUTH, "-o", out, "--device", "cpu")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert "small.tif" in lines[0] and "128 px chips" in lines[0] and "--chip-px" not in lines[0]
    assert not out.exists()
    # one row of chips: too few to hold training, validation and test chips apart
    with rasterio.open(MA_IMAGE) as src:
        win = Window(400, 400, 260, 140)
        with rasterio.open(small, "w", **(src.profile | {"width": 260, "height": 140, "transform": src.window_transform(win)})) as dst:
            dst.write(src.read(window=win))
    code, _, err = run_cli("update", model, MA_LABELS, "--image", small, *TRUTH, "-o", out, "--device", "cpu")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert "too few 128 px chips" in lines[0] and "--chip-px" not in lines[0]
    assert not out.exists()
