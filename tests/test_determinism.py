"""The engine's promise: a compute tile's bytes depend only on its pixels, the model and the precision.

Never on the process's torch thread count (``classify --threads``, a Dask worker's one thread), the
number of tiles run at once, the block size, or where the caller's buffer lies in memory. On an AMD
EPYC (AVX-512, AVX512-BF16, no AMX) plain 2-thread oneDNN kernels broke this in fast mode (the output
layer, a 1 x 1 convolution at batch 1, gave other bits with 2 threads than with 1); the engine now runs
each tile on single-threaded kernels (:func:`geonav.ml.device.tile_pool`). Each test below sets the
*process's* thread count as a user or a Dask worker would, so it fails on code that lets oneDNN use them.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from classify_helpers import make_bundle, smooth_image, write_image
from geonav.core.blocks import plan_blocks
from geonav.ml.device import set_cpu_threads, tile_pool
from geonav.ml.precision import bf16_support
from geonav.pipeline.classify import BlockEngine, BlockTask

BF16, BF16_WHY = bf16_support("cpu")
PRECISIONS = ["fp32", pytest.param("bf16", marks=pytest.mark.skipif(not BF16, reason=f"no fast bf16: {BF16_WHY}"))]


@pytest.fixture
def restore_threads():
    keep = torch.get_num_threads()
    yield
    torch.set_num_threads(keep)


def _misaligned(a: np.ndarray) -> np.ndarray:
    """A copy of ``a`` whose data starts one byte past a 64-byte boundary (a C-contiguous view)."""
    raw = np.empty(a.nbytes + 65, dtype=np.uint8)
    start = (-raw.ctypes.data) % 64 + 1
    out = raw[start:start + a.nbytes].view(a.dtype).reshape(a.shape) if a.dtype.itemsize == 1 else \
        np.lib.stride_tricks.as_strided(raw[start:], shape=a.shape, strides=a.strides)
    out[...] = a
    assert out.ctypes.data % 64 == 1 and np.array_equal(out, a)
    return out


def _block(engine: BlockEngine, image: np.ndarray) -> tuple[BlockTask, np.ndarray, np.ndarray]:
    """The first processing block of ``image`` (whole compute tiles, boundless halo read by hand)."""
    g = engine.geometry
    (win, pad), = list(plan_blocks(*_out_shape(image, g), block_px=4096, tile_px=g.tile_px))[:1]
    task = BlockTask(0, win, pad, g.input_window(pad), g)
    iw = task.in_window
    px = np.zeros((image.shape[0], iw.height, iw.width), image.dtype)
    ok = np.zeros((iw.height, iw.width), bool)
    h, w = min(iw.height, image.shape[1]), min(iw.width, image.shape[2])
    px[:, :h, :w], ok[:h, :w] = image[:, :h, :w], True
    return task, px, ok


def _out_shape(image, g):
    from geonav.core.blocks import output_shape
    return output_shape(image.shape[1], image.shape[2], g)


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("mode", ["dense", "fast"])
def test_block_bytes_do_not_depend_on_threads_or_buffer_alignment(mode, precision, restore_threads):
    bundle = make_bundle(3)
    side = 300 if mode == "dense" else 640  # at least 2 x 2 compute tiles at the default tile sizes
    image = smooth_image(side, side, seed=5)
    outs = {}
    for threads in (1, 2):
        set_cpu_threads(threads)  # what `classify --threads N` and a Dask worker's OMP_NUM_THREADS=1 do
        engine = BlockEngine(bundle, mode=mode, device="cpu", precision=precision)
        task, px, ok = _block(engine, image)
        assert len(range(0, task.padded.height, engine.geometry.tile_px)) ** 2 >= 2  # tiles run side by side
        outs[threads, "aligned"] = engine.compute(task, px, ok)
        outs[threads, "misaligned"] = engine.compute(task, _misaligned(px), ok)
        outs[threads, "float32-misaligned"] = engine.compute(task, _misaligned(px.astype(np.float32)), ok)
    ref = outs[1, "aligned"]
    assert np.isfinite(ref).mean() > 0.5
    for k, v in outs.items():
        assert v.tobytes() == ref.tobytes(), f"{mode}/{precision}: {k} differs from 1 thread, aligned"


@pytest.mark.parametrize("mode", ["dense", "fast"])
def test_tiles_at_once_and_block_size_do_not_change_bytes(mode, restore_threads):
    """``threads`` (tiles at once) 1, 2 and 3, and processing blocks of 1 and of several tiles."""
    from geonav import classify_array
    bundle = make_bundle(4)
    image = smooth_image(280, 330, seed=2)
    ref = None
    for threads, block_px in ((1, 4096), (2, 4096), (3, 64), (2, 16)):
        set_cpu_threads(threads)
        probs = classify_array(bundle, image, mode=mode, device="cpu", block_px=block_px,
                               rescale="auto").values
        if ref is None:
            ref = probs
        assert probs.tobytes() == ref.tobytes(), (threads, block_px)


def test_pool_threads_run_single_threaded_kernels_and_leave_the_caller_alone(restore_threads):
    torch.set_num_threads(2)
    pool = tile_pool(3)
    assert set(pool.map(lambda _: torch.get_num_threads(), range(12))) == {1}
    assert torch.get_num_threads() == 2          # the calling thread keeps its own count
    assert tile_pool(3) is pool                  # one pool per size and process
    engine = BlockEngine(make_bundle(0), mode="fast", device="cpu", threads=3)
    assert engine.pool is pool


def test_classify_cli_threads_1_and_2_write_identical_bytes(tmp_path, run_cli, restore_threads):
    """The issue's own check, through the CLI: dense and fast, fp32 and (where supported) bf16."""
    import rasterio
    from geonav import save_model
    bundle = make_bundle(1, classes=("building", "other"))
    bundle.calibration = None
    model = tmp_path / "m.lrnav"
    save_model(model, bundle)
    img = write_image(tmp_path / "img.tif", smooth_image(260, 300, seed=9))
    precisions = ["fp32"] + (["bf16"] if BF16 else [])
    for mode in ("dense", "fast"):
        for precision in precisions:
            bits = []
            for threads in ("1", "2"):
                out = tmp_path / f"{mode}-{precision}-{threads}.tif"
                code, _, err = run_cli("classify", model, img, "-o", out, "--mode", mode, "--precision", precision,
                                       "--threads", threads, "--device", "cpu", "--no-quicklook", "--rescale", "auto")
                assert code == 0, err
                with rasterio.open(out) as src:
                    bits.append(src.read().tobytes())
            assert bits[0] == bits[1], (mode, precision)
