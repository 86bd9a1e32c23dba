"""geonav.io.outputs: stale temporaries, side files, folder checks, write-failure messages, read-back check."""
from __future__ import annotations

import errno
import os
import subprocess
import sys

import numpy as np
import pytest
import rasterio
from affine import Affine

from geonav.errors import InputError, OutputError
from geonav.io.outputs import (check_output_folder, remove_stale_temporaries, side_files, temp_name, verify_raster,
                               write_failure, BrokenOutput)


def _dead_pid() -> int:
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(p.stdout)


def test_stale_temporaries_of_a_dead_run_are_removed_live_ones_and_others_kept(tmp_path):
    target = tmp_path / "probs.tif"
    dead = _dead_pid()
    stale = [tmp_path / f".probs.{dead}-abc123.tmp.tif", tmp_path / f".probs.{dead}-abc123.tmp.tif.aux.xml",
             tmp_path / f".probs.{dead}-abc123.tmp.tif.cog.tif"]
    live = tmp_path / f".probs.{os.getpid()}-def456.tmp.tif"      # a run still going (this one)
    other = [tmp_path / f".cost.{dead}-abc123.tmp.tif",           # another output's: not ours to judge here
             tmp_path / "probs.tif.bak", tmp_path / ".probs.notes"]
    for p in stale + [live] + other:
        p.write_bytes(b"x")
    removed = remove_stale_temporaries(target)
    assert sorted(removed) == sorted(map(str, stale))
    assert live.exists() and all(p.exists() for p in other)
    assert os.path.basename(temp_name(target)).startswith(f".probs.{os.getpid()}-")


def test_cache_temporaries_of_a_dead_run_are_removed(tmp_path):
    from geonav.io.blockcache import BlockCache
    d = tmp_path / "cache"
    BlockCache(d)
    sub = d / "ab"
    sub.mkdir()
    dead = sub / f"abcd.blk.{_dead_pid()}-123abc.tmp"
    live = sub / f"abce.blk.{os.getpid()}-123abc.tmp"
    dead.write_bytes(b"x")
    live.write_bytes(b"x")
    BlockCache(d)
    assert not dead.exists() and live.exists()


def test_side_files():
    assert set(side_files("out/cost.tif", cost=True)) >= {"out/cost.qml", "out/cost.png", "out/cost.tif.aux.xml"}
    assert "out/q.pgw" in side_files("out/q.png")
    assert "out/r.gpkg-wal" in side_files("out/r.gpkg")


def test_missing_folder_and_folder_as_output(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        check_output_folder(tmp_path / "nope" / "x.tif")
    with pytest.raises(InputError, match="is a folder"):
        check_output_folder(tmp_path)


def test_read_only_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(ro)], capture_output=True).returncode == 0
    if not mounted:
        if os.geteuid() == 0:
            pytest.skip("root without mount: permission bits do not stop root")
        ro.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="read-only|permission denied") as ei:
            check_output_folder(ro / "x.tif")
        assert str(ro) in str(ei.value)
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(ro)], capture_output=True)
        else:
            ro.chmod(0o755)


@pytest.mark.parametrize("err, words", [(errno.ENOSPC, "disk is full"), (errno.EFBIG, "too large"),
                                        (errno.EROFS, "read-only"), (errno.EACCES, "permission denied")])
def test_write_failure_names_cause_and_folder(tmp_path, err, words):
    exc = write_failure(tmp_path / "a.tif", OSError(err, os.strerror(err)))
    assert isinstance(exc, OutputError) and words in str(exc) and str(tmp_path) in str(exc)
    assert "\n" not in str(exc)


def test_gdal_messages_give_the_cause_and_gdal_error_numbers_are_not_errno(tmp_path):
    from rasterio.errors import RasterioIOError
    exc = write_failure(tmp_path / "a.tif", RasterioIOError("Write failed."),
                        messages=["GDAL signalled an error: err_no=1, msg='_tiffWriteProc: No space left on device'"])
    assert "disk is full" in str(exc)

    class CPLE_OpenFailedError(Exception):  # stands for rasterio's, which carry a GDAL class number in errno
        errno = 4
    CPLE_OpenFailedError.__module__ = "rasterio._err"
    exc = write_failure(tmp_path / "a.tif", CPLE_OpenFailedError("IReadBlock failed"))
    assert "interrupted" not in str(exc) and "IReadBlock failed" in str(exc)


def test_verify_raster_rejects_a_truncated_file_and_accepts_a_good_one(tmp_path):
    p = tmp_path / "a.tif"
    data = np.random.default_rng(0).integers(0, 255, (2, 300, 260)).astype("uint8")
    with rasterio.open(p, "w", driver="GTiff", height=300, width=260, count=2, dtype="uint8", crs="EPSG:32633",
                       transform=Affine(1, 0, 0, 0, -1, 0), tiled=True, blockxsize=64, blockysize=64) as dst:
        dst.write(data)
    verify_raster(str(p), height=300, width=260, count=2)
    with pytest.raises(BrokenOutput):
        verify_raster(str(p), height=300, width=260, count=3)
    blob = p.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(blob[: len(blob) * 2 // 3])  # the last tiles are gone
    with pytest.raises(BrokenOutput):
        verify_raster(str(cut), height=300, width=260, count=2)
