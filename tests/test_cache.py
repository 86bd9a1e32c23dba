"""Block cache: checksums, LRU eviction, resume after a kill (geonav.pipeline.cache + classify)."""
import os

import numpy as np
import pytest

from classify_helpers import make_bundle, smooth_image, write_image
from geonav.errors import CacheError
from geonav.grid import Window
from geonav.pipeline.cache import BlockCache, block_key
from geonav.pipeline.classify import BlockEngine, classify_image


class Killed(KeyboardInterrupt):
    pass


def _assert_same_file(a, b):
    import rasterio
    with rasterio.open(a) as x, rasterio.open(b) as y:
        xa, ya = x.read(), y.read()
        diff = np.argwhere((xa != ya) & ~(np.isnan(xa) & np.isnan(ya)))
        assert len(diff) == 0, f"{len(diff)} pixels differ, first {diff[:5].tolist()}"
        assert x.tags() == y.tags() and repr(x.profile) == repr(y.profile)
    assert open(a, "rb").read() == open(b, "rb").read()


def _key(i=0):
    return block_key(model_fp="m", input_fp=f"in{i}", window=Window(0, 0, 4, 5), mode="dense", tile_px=32)


def test_round_trip_and_key_depends_on_everything():
    base = dict(model_fp="m", input_fp="i", window=Window(0, 0, 4, 5), mode="dense", tile_px=32)
    keys = {block_key(**base), block_key(**dict(base, model_fp="m2")), block_key(**dict(base, input_fp="i2")),
            block_key(**dict(base, window=Window(0, 32, 4, 5))), block_key(**dict(base, mode="fast")),
            block_key(**dict(base, tile_px=64))}
    assert len(keys) == 6


def test_corrupt_or_truncated_entry_is_detected_and_removed(tmp_path):
    cache = BlockCache(tmp_path / "c")
    a = np.arange(2 * 4 * 5, dtype=np.float32).reshape(2, 4, 5)
    cache.put(_key(), a)
    assert np.array_equal(cache.get(_key(), shape=(2, 4, 5)), a)
    path = cache._path(_key())
    blob = bytearray(open(path, "rb").read())
    blob[-3] ^= 0xFF
    open(path, "wb").write(bytes(blob))
    assert cache.get(_key(), shape=(2, 4, 5)) is None and cache.stats.corrupt == 1
    assert not os.path.exists(path)
    cache.put(_key(), a)
    open(path, "r+b").truncate(100)
    assert cache.get(_key(), shape=(2, 4, 5)) is None and cache.stats.corrupt == 2
    cache.put(_key(), a)
    assert cache.get(_key(), shape=(3, 4, 5)) is None  # wrong shape is never used


def test_lru_eviction_keeps_recently_used(tmp_path):
    a = np.zeros((1, 64, 64), dtype=np.float32)
    cache = BlockCache(tmp_path / "c", limit_bytes=3 * 64 * 64 * 4 + 3 * 300)
    for i in range(3):
        cache.put(_key(i), a)
        t = 1_000_000 + i
        os.utime(cache._path(_key(i)), (t, t))
    assert cache.get(_key(0), shape=a.shape) is not None   # touch 0: now 1 is the oldest
    cache.put(_key(3), a)
    assert cache.stats.evicted == 1
    assert cache.get(_key(1), shape=a.shape) is None
    for i in (0, 2, 3):
        assert cache.get(_key(i), shape=a.shape) is not None
    assert cache.size_bytes <= cache.limit_bytes


def test_stale_temporary_of_a_killed_writer_is_removed(tmp_path):
    cache = BlockCache(tmp_path / "c")
    cache.put(_key(), np.zeros((1, 2, 2), np.float32))
    stale = cache._path(_key()) + ".dead.tmp"
    fresh = cache._path(_key()) + ".live.tmp"
    for p in (stale, fresh):
        open(p, "wb").write(b"half")
    os.utime(stale, (1_000_000, 1_000_000))
    BlockCache(tmp_path / "c")
    assert not os.path.exists(stale) and os.path.exists(fresh)


def test_unwritable_cache_folder_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(CacheError, match="`cache_dir`"):
        BlockCache(tmp_path / "file" / "sub")


def test_killed_run_resumes_from_finished_blocks_byte_identical(tmp_path):
    bundle = make_bundle(1)
    data = smooth_image(100, 120, seed=2)
    img = write_image(tmp_path / "img.tif", data)
    engine = BlockEngine(bundle, mode="dense", device="cpu", tile_px=32)
    ref = classify_image(bundle, img, tmp_path / "ref.tif", block_px=32, engine=engine)
    assert ref.n_blocks == 16 and ref.computed_blocks == 16
    cache_dir = tmp_path / "cache"

    calls = []

    def kill_after_5(done, total):
        calls.append(done)
        if len(calls) == 5:
            raise Killed()

    with pytest.raises(Killed):
        classify_image(bundle, img, tmp_path / "out.tif", block_px=32, engine=engine, cache_dir=cache_dir,
                       progress=kill_after_5)
    assert not (tmp_path / "out.tif").exists()
    assert [p for p in os.listdir(tmp_path) if "tmp" in p] == []   # no half-written file left behind
    n_cached = sum(len(files) for _, _, files in os.walk(cache_dir))
    assert 5 <= n_cached <= 6   # the five reported blocks, plus at most the one being written
    res = classify_image(bundle, img, tmp_path / "out.tif", block_px=32, engine=engine, cache_dir=cache_dir)
    assert res.cached_blocks == n_cached and res.computed_blocks == 16 - n_cached
    _assert_same_file(tmp_path / "out.tif", tmp_path / "ref.tif")

    # a fully cached rerun computes nothing; a corrupted entry is recomputed, never used
    victim = next(os.path.join(d, f) for d, _, fs in os.walk(cache_dir) for f in fs)
    blob = bytearray(open(victim, "rb").read())
    blob[len(blob) // 2] ^= 0x55
    open(victim, "wb").write(bytes(blob))
    res = classify_image(bundle, img, tmp_path / "out2.tif", block_px=32, engine=engine, cache_dir=cache_dir)
    assert res.computed_blocks == 1 and res.cached_blocks == 15 and res.corrupt_blocks == 1
    _assert_same_file(tmp_path / "out2.tif", tmp_path / "ref.tif")


def test_changed_pixels_or_model_miss_the_cache(tmp_path):
    bundle = make_bundle(1)
    data = smooth_image(100, 120, seed=2)
    img = write_image(tmp_path / "img.tif", data)
    engine = BlockEngine(bundle, mode="dense", device="cpu", tile_px=32)
    cache_dir = tmp_path / "cache"
    classify_image(bundle, img, tmp_path / "a.tif", block_px=64, engine=engine, cache_dir=cache_dir)
    data[:, 10, 10] += 1   # touches only the top-left block's input
    img2 = write_image(tmp_path / "img2.tif", data)
    res = classify_image(bundle, img2, tmp_path / "b.tif", block_px=64, engine=engine, cache_dir=cache_dir)
    assert res.computed_blocks == 1 and res.cached_blocks == 3
    other = make_bundle(2)
    res = classify_image(other, img2, tmp_path / "c.tif", block_px=64, cache_dir=cache_dir, device="cpu", tile_px=32)
    assert res.computed_blocks == 4


_CHILD = """
import sys
sys.path.insert(0, {tests!r})
import torch
torch.set_num_threads(1)
from classify_helpers import make_bundle
from geonav.pipeline.classify import classify_image
classify_image(make_bundle(1), {img!r}, {out!r}, block_px=32, tile_px=32, device="cpu", cache_dir={cache!r})
"""


def test_sigkill_mid_run_then_rerun_is_byte_identical(tmp_path):
    """A real kill (SIGKILL, no clean-up at all) while blocks are being computed and cached."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    data = smooth_image(160, 192, seed=4)
    img = write_image(tmp_path / "img.tif", data)
    cache_dir = tmp_path / "cache"
    code = _CHILD.format(tests=str(Path(__file__).parent), img=img, out=str(tmp_path / "out.tif"),
                         cache=str(cache_dir))
    proc = subprocess.Popen([sys.executable, "-c", code])
    n = 0
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        n = sum(f.endswith(".blk") for _, _, fs in os.walk(cache_dir) for f in fs) if cache_dir.exists() else 0
        if n >= 3:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    if proc.returncode != -signal.SIGKILL:
        pytest.skip("the child finished before it could be killed")
    assert not (tmp_path / "out.tif").exists()
    bundle = make_bundle(1)
    engine = BlockEngine(bundle, mode="dense", device="cpu", tile_px=32)
    n_cached = sum(f.endswith(".blk") for _, _, fs in os.walk(cache_dir) for f in fs)
    res = classify_image(bundle, img, tmp_path / "out.tif", block_px=32, engine=engine, cache_dir=cache_dir)
    assert res.n_blocks == 30 and res.cached_blocks == n_cached >= 3 and res.corrupt_blocks == 0
    classify_image(bundle, img, tmp_path / "ref.tif", block_px=32, engine=engine)
    _assert_same_file(tmp_path / "out.tif", tmp_path / "ref.tif")
