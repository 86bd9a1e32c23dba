"""CNN precision: fp32 stays the reference, bf16 agrees with it on real tiles, falls back where unsupported."""
from __future__ import annotations

import logging

import geopandas as gpd
import numpy as np
import pytest
import rasterio
import rasterio.features

from classify_helpers import make_bundle, smooth_image, write_image
from conftest import MA_IMAGE, MA_LABELS, NB1
from geonav.core.calibration import OUTPUT_RANGE, expected_calibration_error, fit_calibration
from geonav.errors import InputError
from geonav.ml import precision as prec
from geonav.pipeline.classify import BlockEngine, classify_image

BF16, WHY = prec.bf16_support("cpu")
needs_bf16 = pytest.mark.skipif(not BF16, reason=f"no fast bf16 on this machine: {WHY}")


def test_resolve_precision_requests_and_refusals():
    assert prec.resolve_precision("fp32", "cpu").name == "fp32"
    assert prec.resolve_precision("auto", "cpu").name == ("bf16" if BF16 else "fp32")
    with pytest.raises(InputError, match="precision 'fp16' is unknown; use fp32, bf16 or auto"):
        prec.resolve_precision("fp16", "cpu")


def test_bf16_without_hardware_support_falls_back_to_fp32_and_says_so_once(monkeypatch, caplog):
    monkeypatch.setattr(prec, "_cpu_flags", lambda: frozenset({"avx2", "fma"}))
    monkeypatch.setattr(prec, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="geonav.ml.precision"):
        a = prec.resolve_precision("bf16", "cpu")
        b = prec.resolve_precision("bf16", "cpu")
        c = prec.resolve_precision("auto", "cpu")
    assert (a.name, b.name, c.name) == ("fp32", "fp32", "fp32") and a.fell_back and not c.fell_back
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "neither AMX-BF16 nor AVX512-BF16" in msgs[0] and "running in fp32" in msgs[0]


def _probs(path):
    with rasterio.open(path) as ds:
        return ds.read(), ds.tags()


@pytest.mark.parametrize("mode", ["dense", "fast"])
@pytest.mark.parametrize("precision", ["fp32", needs_bf16("bf16")] if not BF16 else ["fp32", "bf16"])
def test_block_size_independence_in_every_precision(tmp_path, mode, precision):
    """Blocks of 128 or 384 px give the same bytes, in fp32 and in bf16 (fixed-shape compute tiles)."""
    img = write_image(tmp_path / "img.tif", smooth_image(300 if mode == "dense" else 900, 260 if mode == "dense" else 780))
    b = make_bundle(1)
    out = []
    for block in (128, 384):
        p = tmp_path / f"p{block}.tif"
        res = classify_image(b, img, p, mode=mode, block_px=block, precision=precision, device="cpu")
        assert res.precision == precision
        data, tags = _probs(p)
        assert tags["lrnav_precision"] == precision
        out.append(data)
    assert np.array_equal(out[0], out[1], equal_nan=True)


@needs_bf16
def test_bf16_keys_its_own_cache_entries(tmp_path):
    img = write_image(tmp_path / "img.tif", smooth_image(200, 180))
    b = make_bundle(2)
    e32, e16 = BlockEngine(b, device="cpu", precision="fp32"), BlockEngine(b, device="cpu", precision="bf16")
    from geonav.grid import Window
    w = Window(0, 0, 128, 128)
    assert e32.block_key("abc", w) != e16.block_key("abc", w)
    cache = tmp_path / "cache"
    r32 = classify_image(b, img, tmp_path / "a.tif", cache_dir=cache, precision="fp32", device="cpu")
    r16 = classify_image(b, img, tmp_path / "b.tif", cache_dir=cache, precision="bf16", device="cpu")
    assert r32.computed_blocks == r16.computed_blocks == r16.n_blocks  # bf16 never reuses fp32 blocks
    again = classify_image(b, img, tmp_path / "c.tif", cache_dir=cache, precision="bf16", device="cpu")
    assert again.cached_blocks == again.n_blocks
    assert np.array_equal(_probs(tmp_path / "b.tif")[0], _probs(tmp_path / "c.tif")[0], equal_nan=True)


def _building_mask(shape, transform, crs) -> np.ndarray:
    gdf = gpd.read_file(MA_LABELS).to_crs(crs)
    return rasterio.features.rasterize(((g, 1) for g in gdf.geometry), out_shape=shape, transform=transform,
                                       fill=0, dtype="uint8").astype(bool)


@needs_bf16
def test_bf16_agrees_with_fp32_on_real_tiles(tmp_path):
    """Dense probabilities on the real Massachusetts and New Brunswick tiles: |dp| <= 0.02, the
    building/other decision agrees on >= 99.9 % of pixels, ECE against the real building labels moves
    by < 0.005. The model's calibration is fitted (Bayes, real labels) on its own fp32 outputs."""
    b = make_bundle(0, classes=("building", "other"))
    b.calibration = None  # raw outputs first: the calibration is fitted on the fp32 ones below
    lo, hi = OUTPUT_RANGE
    raw = {}
    for name, img in (("ma", MA_IMAGE), ("nb", NB1)):
        for precision in ("fp32", "bf16"):
            p = tmp_path / f"{name}_{precision}.tif"
            classify_image(b, img, p, mode="dense", precision=precision, device="cpu")
            unit, _ = _probs(p)
            raw[name, precision] = unit * (hi - lo) + lo
    with rasterio.open(MA_IMAGE) as ds:
        labels = _building_mask(ds.shape, ds.transform, ds.crs)
    ok = ~np.isnan(raw["ma", "fp32"][0])
    assert np.array_equal(ok, ~np.isnan(raw["ma", "bf16"][0]))
    y = labels[ok]
    targets = np.stack([np.where(y, 1.0, -1.0), np.where(y, -1.0, 1.0)], axis=1)
    cal = fit_calibration(raw["ma", "fp32"][:, ok].T, targets, method="bayes")
    for name in ("ma", "nb"):
        valid = ~np.isnan(raw[name, "fp32"][0])
        p32 = cal.apply(raw[name, "fp32"][:, valid].T, axis=1)
        p16 = cal.apply(raw[name, "bf16"][:, valid].T, axis=1)
        assert np.abs(p16 - p32).max() <= 0.02, name
        agree = np.mean(np.argmax(p32, axis=1) == np.argmax(p16, axis=1))
        assert agree >= 0.999, (name, agree)
        assert not np.array_equal(p16, p32)  # bf16 really ran
        if name == "ma":
            e32 = expected_calibration_error(p32, targets)
            e16 = expected_calibration_error(p16, targets)
            assert np.all(np.abs(e16 - e32) <= 0.005), (e32, e16)
