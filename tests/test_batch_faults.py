"""Faults a cluster really has, each on the real Massachusetts tile cut into tiles, through ``lrnav-geo batch``:

* a worker process SIGKILLed mid-tile (the temporary it is writing names its pid): Dask reruns the tile on
  the other worker; the outputs equal a clean run's byte for byte and the tile's record names the lost worker;
* the scheduler SIGKILLed mid-run: one line naming the scheduler and how to resume, exit 1; a rerun on a new
  cluster resumes from the manifest (the recorded tiles are skipped) and ends byte-identical to a clean run;
* a worker whose address space is limited (``RLIMIT_AS``) runs out of memory on the one large tile: that tile
  is recorded as failed with the reason, the others finish, exit 1; ``--retry-failed`` redoes just it;
* the output folder's disk fills up mid-run (a small tmpfs, root only): the run stops with one line naming
  the folder, the tiles finished are kept and recorded, the manifest is whole lines; after freeing space a
  rerun finishes the rest, byte-identical to a clean run;
* two runs on one folder: the second is refused, naming the first's pid and host, and changes nothing; a lock
  left by a killed run is taken over, said once;
* a scheduler that does not answer within ``--connect-timeout``: one line, exit 1, nothing written.

The oracle throughout is an uninterrupted run of the same tiles (in this process: the determinism promise makes
every worker layout give the same bytes, docs/architecture.md).
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from classify_helpers import write_calibrated_model
from conftest import MA_IMAGE
from test_batch import PROFILE, _start, _stop, tile_hashes

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "geonav_cli.main"]


def _tiles(folder: Path, rows: int, cols: int, *, scale: int = 1, shift_px: int = 0) -> list[str]:
    """The real tile (mirrored ``scale`` times each way, moved ``shift_px`` east) cut into ``rows x cols``
    GeoTIFF tiles."""
    folder.mkdir(parents=True, exist_ok=True)
    with rasterio.open(MA_IMAGE) as src:
        a, prof, t = np.minimum(src.read(), 254), src.profile, src.transform * rasterio.Affine.translation(shift_px, 0)
    if scale > 1:
        a = np.concatenate([a if i % 2 == 0 else a[:, :, ::-1] for i in range(scale)], axis=2)
        a = np.concatenate([a if i % 2 == 0 else a[:, ::-1] for i in range(scale)], axis=1)
    h, w = a.shape[1:]
    out = []
    for i in range(rows):
        for j in range(cols):
            r0, r1, c0, c1 = i * h // rows, (i + 1) * h // rows, j * w // cols, (j + 1) * w // cols
            p = dict(prof, height=r1 - r0, width=c1 - c0, transform=rasterio.windows.transform(Window(c0, r0, c1 - c0,
                                                                                                       r1 - r0), t),
                     tiled=False, nodata=255)
            for k in ("blockxsize", "blockysize", "compress"):
                p.pop(k, None)
            path = folder / f"r{i}c{j}.tif"
            with rasterio.open(path, "w", **p) as dst:
                dst.write(np.ascontiguousarray(a[:, r0:r1, c0:c1]))
            out.append(str(path))
    return out


def _cluster(folder: Path, n_workers: int = 1, *, worker_env: dict | None = None):
    """``dask scheduler`` and ``n_workers`` single-threaded ``dask worker --no-nanny`` processes on 127.0.0.1."""
    folder.mkdir(parents=True, exist_ok=True)
    sf = folder / "scheduler.json"
    sched = _start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sf)])
    deadline = time.monotonic() + 120
    while not sf.exists() and time.monotonic() < deadline and sched.poll() is None:
        time.sleep(0.2)
    if not sf.exists():
        _stop(sched)
        pytest.fail("dask scheduler did not start")
    time.sleep(0.3)
    addr = json.loads(sf.read_text())["address"]
    env = dict(os.environ, **(worker_env or {}))
    workers = [_start(["worker", addr, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                       "--local-directory", str(folder)], env=env) for _ in range(n_workers)]
    _wait_workers(addr, n_workers)
    return addr, sched, workers


def _wait_workers(addr: str, n: int, timeout: float = 180) -> None:
    from distributed import Client
    with Client(addr, timeout="60s") as c:
        c.wait_for_workers(n, timeout=timeout)


def _manifest(d: Path) -> list[dict]:
    lines = (d / "manifest.jsonl").read_bytes().split(b"\n")
    assert lines[-1] == b"", "the manifest must end with a whole line"
    return [json.loads(x) for x in lines[:-1]]


def _newest(d: Path) -> dict[str, dict]:
    return {r["name"]: r for r in _manifest(d) if r["kind"] == "tile"}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A model, the real tile cut into 2 x 3 tiles, and the clean run's outputs (in this process)."""
    from geonav.pipeline.batch import run_batch
    root = tmp_path_factory.mktemp("faults")
    model = str(write_calibrated_model(root / "model.lrnav"))
    tiles = _tiles(root / "in", 2, 3)
    clean = root / "clean"
    res = run_batch(model, [str(root / "in")], clean, profile=PROFILE, mode="dense", dtype="uint8",
                    precision="fp32", in_process=True)
    assert res.ok and len(res.done) == 6
    return root, model, tiles, clean


def _run(args, **kw) -> subprocess.Popen:
    return subprocess.Popen(CLI + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, **kw)


def test_a_worker_killed_mid_tile_is_rerun_elsewhere_and_the_outputs_are_identical(world, tmp_path):
    root, model, _, clean = world
    addr, sched, workers = _cluster(tmp_path / "dask", 2)
    pids = {p.pid for p in workers}
    try:
        d = tmp_path / "out"
        proc = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--scheduler", addr,
                     "--precision", "fp32"])
        killed = None
        deadline = time.monotonic() + 600
        while killed is None and time.monotonic() < deadline and proc.poll() is None:
            if (d / "tiles").is_dir():
                for name in os.listdir(d / "tiles"):  # a temporary names the process writing it: a worker mid-tile
                    m = re.match(r"^\.(.+)\.probs\.(\d+)-[0-9a-f]{6}\.tmp\.tif$", name)
                    if m and int(m.group(2)) in pids:
                        killed = (m.group(1), int(m.group(2)))
                        os.kill(killed[1], signal.SIGKILL)
                        break
            time.sleep(0.02)
        out, err = proc.communicate(timeout=900)
        assert killed is not None, "no worker was caught mid-tile"
        assert proc.returncode == 0, out + err
        assert "1 worker(s) lost and their tiles rerun" in out, out
        assert tile_hashes(d) == tile_hashes(clean)  # byte for byte, the rerun tile included
        rec = _newest(d)[killed[0]]
        assert rec["status"] == "ok" and rec["worker_pid"] != killed[1]
        assert rec["lost_workers"] and all(w.startswith("tcp://127.0.0.1:") for w in rec["lost_workers"])
        end = [r for r in _manifest(d) if r["kind"] == "run"][-1]
        assert end["event"] == "end" and end["status"] == "ok" and end["lost_workers"] >= 1
        assert not [p for p in (d / "tiles").iterdir() if ".tmp" in p.name]  # the dead worker's temporary is gone
    finally:
        _stop(*workers, sched)


def test_a_lost_scheduler_is_one_line_and_the_rerun_resumes_from_the_manifest(world, tmp_path):
    root, model, _, clean = world
    addr, sched, workers = _cluster(tmp_path / "dask1", 1)
    d = tmp_path / "out"
    try:
        proc = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--scheduler", addr,
                     "--precision", "fp32"])
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:  # the scheduler dies once a tile is recorded
            if (d / "manifest.jsonl").exists() and '"kind": "tile"' in (d / "manifest.jsonl").read_text():
                break
            time.sleep(0.05)
        sched.send_signal(signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        _stop(*workers, sched)
    lines = err.strip().splitlines()
    assert proc.returncode == 1, out + err
    assert lines[-1].startswith("error: lost the Dask scheduler " + addr) and "rerun the same command" in lines[-1]
    assert "Traceback" not in err, err
    done = [n for n, r in _newest(d).items() if r["status"] == "ok"]
    assert 1 <= len(done) < 6
    assert [r for r in _manifest(d) if r["kind"] == "run"][-1]["status"] == "stopped"
    # a new cluster (a new address): the same command resumes
    addr2, sched2, workers2 = _cluster(tmp_path / "dask2", 1)
    try:
        proc = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--scheduler", addr2,
                     "--precision", "fp32"])
        out, err = proc.communicate(timeout=900)
    finally:
        _stop(*workers2, sched2)
    assert proc.returncode == 0, out + err
    assert f"{6 - len(done)} tile(s) done, {len(done)} skipped" in out, out
    assert tile_hashes(d) == tile_hashes(clean)


def test_a_worker_out_of_memory_fails_that_tile_only_and_retry_failed_redoes_it(world, tmp_path):
    """Five small tiles and one large one; the one worker's address space is limited (after its warm-up) to
    what the small tiles need: the large tile's blocks do not fit."""
    _, model, _, _ = world
    src = tmp_path / "in"
    _tiles(src / "small", 1, 5)
    big = _tiles(src / "big", 1, 1, scale=3, shift_px=5000)  # 2703 x 3546 px east of the others, in one block
    addr, sched, workers = _cluster(tmp_path / "dask", 1, worker_env={"MALLOC_ARENA_MAX": "2"})
    d = tmp_path / "out"
    try:
        from distributed import Client

        def limit_to(extra: int) -> int:  # on the worker: RLIMIT_AS = what it maps now + extra bytes
            import resource
            with open("/proc/self/status") as f:
                vm = int(next(ln for ln in f if ln.startswith("VmSize:")).split()[1]) * 1024
            resource.setrlimit(resource.RLIMIT_AS, (vm + extra, resource.RLIM_INFINITY))
            return vm

        # warm the worker up (imports, model, GDAL, the COG writer) on the small tiles, then limit it
        code = subprocess.run(CLI + ["batch", model, str(src / "small"), "-o", str(tmp_path / "warm"), "--dtype",
                                     "uint8", "--scheduler", addr, "--precision", "fp32"], capture_output=True,
                              text=True, cwd=REPO, timeout=1800)
        assert code.returncode == 0, code.stderr
        with Client(addr, timeout="60s") as c:
            c.run(limit_to, 300 * 2 ** 20)
        r = subprocess.run(CLI + ["batch", model, str(src), "-o", str(d), "--dtype", "uint8", "--scheduler", addr,
                                  "--precision", "fp32", "--block", "4096"], capture_output=True, text=True, cwd=REPO,
                           timeout=1800)
        assert r.returncode == 1, r.stdout + r.stderr
        failed = [ln for ln in r.stderr.splitlines() if ln.startswith("failed:")]
        recs = _newest(d)
        bad = [n for n, rec in recs.items() if rec["status"] == "failed"]
        assert len(failed) == 1 and len(bad) == 1 and failed[0].startswith(f"failed: {bad[0]}: "), r.stderr
        assert "out of memory on worker tcp://127.0.0.1:" in failed[0] and "--retry-failed" in failed[0], failed
        assert recs[bad[0]]["input"] == big[0] and recs[bad[0]]["error_kind"] == "memory"
        assert sum(rec["status"] == "ok" for rec in recs.values()) == 5
        assert r.stderr.strip().splitlines()[-1].startswith("error: 1 of 6 tile(s) failed")
        with Client(addr, timeout="60s") as c:  # more memory: the same worker, its limit lifted
            import resource
            c.run(lambda: resource.setrlimit(resource.RLIMIT_AS, (resource.RLIM_INFINITY, resource.RLIM_INFINITY)))
        before = {n: rec for n, rec in recs.items() if rec["status"] == "ok"}
        r = subprocess.run(CLI + ["batch", model, str(src), "-o", str(d), "--dtype", "uint8", "--scheduler", addr,
                                  "--precision", "fp32", "--block", "4096", "--retry-failed"], capture_output=True,
                           text=True, cwd=REPO, timeout=1800)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "1 tile(s) done, 5 skipped" in r.stdout, r.stdout
        after = _newest(d)
        assert after[bad[0]]["status"] == "ok" and all(after[n] == before[n] for n in before)
    finally:
        _stop(*workers, sched)


# --- a full disk ---------------------------------------------------------------------------------------
def _mount(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_stops_the_run_keeps_the_finished_tiles_and_a_rerun_finishes(world, tmp_path):
    root, model, _, clean = world
    fs = tmp_path / "small"
    if not _mount(fs, 65536):
        pytest.skip("cannot mount a tmpfs here (needs root and mount); a full disk cannot be simulated otherwise")
    try:
        d = fs / "out"
        proc = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32",
                     "--workers", "1"])
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:  # the disk fills once a tile is recorded
            if (d / "manifest.jsonl").exists() and '"kind": "tile"' in (d / "manifest.jsonl").read_text():
                break
            time.sleep(0.02)
        fd = os.open(fs / "filler.bin", os.O_WRONLY | os.O_CREAT)
        try:  # to the last byte
            for size in (1 << 20, 4096, 1):
                try:
                    while True:
                        os.write(fd, b"\0" * size)
                except OSError:
                    pass
        finally:
            os.close(fd)
        out, err = proc.communicate(timeout=900)
        errors = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
        assert proc.returncode == 1, out + err
        assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0], err
        assert str(d) in errors[0] and "disk is full" in errors[0] and "rerun the same command" in errors[0]
        assert "Traceback" not in err, err
        recs = _newest(d)  # whole lines only
        assert recs and all(r["status"] == "ok" for r in recs.values()), recs  # a write failure is not a failed tile
        for r in recs.values():  # every recorded tile is there, as recorded
            for kind in ("probs", "cost"):
                o = r["outputs"][kind]
                assert (d / o["file"]).stat().st_size == o["bytes"]
        n_ok = len(recs)
        assert n_ok < 6
        (fs / "filler.bin").unlink()  # space freed: the same command finishes the rest
        proc = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32",
                     "--workers", "1"])
        out, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, out + err
        assert f"{6 - n_ok} tile(s) done, {n_ok} skipped" in out, out
        assert tile_hashes(d) == tile_hashes(clean)
        assert not [p for p in (d / "tiles").iterdir() if ".tmp" in p.name] and (d / "tiles.gpkg").exists()
    finally:
        subprocess.run(["umount", "-l", str(fs)], capture_output=True)


def test_manifest_records_that_do_not_fit_on_the_disk_are_cut_off(tmp_path):
    from geonav.errors import OutputError
    from geonav.io.manifest import ManifestWriter, read_manifest
    fs = tmp_path / "tiny"
    if not _mount(fs, 16):
        pytest.skip("cannot mount a tmpfs here (needs root and mount)")
    try:
        p = fs / "manifest.jsonl"
        with ManifestWriter(p) as m:
            m.start({"kind": "batch", "model": "x"})
            m.append({"kind": "tile", "name": "a", "status": "ok"})
            with pytest.raises(OutputError, match="disk is full"):
                for i in range(10_000):
                    m.append({"kind": "tile", "name": f"t{i}", "status": "ok", "pad": "x" * 3000})
        data = p.read_bytes()
        assert data.endswith(b"\n")
        header, tiles = read_manifest(p)
        assert header["model"] == "x" and tiles["a"]["status"] == "ok"
        assert all(r["pad"] == "x" * 3000 for n, r in tiles.items() if n != "a")
    finally:
        subprocess.run(["umount", "-l", str(fs)], capture_output=True)


# --- one writer per folder -----------------------------------------------------------------------------
def test_a_second_run_on_the_same_folder_is_refused_and_a_dead_runs_lock_is_taken_over(world, tmp_path, run_cli):
    root, model, _, clean = world
    d = tmp_path / "out"
    first = _run(["batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32", "--workers", "1"])
    try:
        deadline = time.monotonic() + 300
        while not (d / ".batch" / "lock").exists() and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert (d / ".batch" / "lock").exists(), first.communicate()
        code, out, err = run_cli("batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32")
        lines = err.strip().splitlines()
        assert first.poll() is None, "the first run ended before the second started: nothing was tested"
        assert code == 1 and len(lines) == 1, err
        assert f"pid {first.pid} on host {socket.gethostname()}" in lines[0] and "another lrnav-geo batch run" in lines[0]
        assert str(d / ".batch" / "lock") in lines[0]
        out1, err1 = first.communicate(timeout=900)
        assert first.returncode == 0, out1 + err1
    finally:
        if first.poll() is None:
            first.kill()
    assert tile_hashes(d) == tile_hashes(clean) and not (d / ".batch" / "lock").exists()
    # a run killed with its lock held: the next run takes the lock over, and says so once
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, %r)\n"
                               "from geonav.io.lock import RunLock\n"
                               "RunLock(%r, what='x').acquire(); print('held', flush=True); time.sleep(600)"
                               % (str(REPO), str(d / ".batch" / "lock"))], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    code, _, err = run_cli("batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32")
    assert code == 1 and f"pid {holder.pid}" in err
    holder.send_signal(signal.SIGKILL)
    holder.wait(10)
    assert (d / ".batch" / "lock").exists()  # left behind by the killed run
    code, out, err = run_cli("batch", model, root / "in", "-o", d, "--dtype", "uint8", "--precision", "fp32")
    assert code == 0, out + err
    said = [ln for ln in err.splitlines() if "took over the lock" in ln]
    assert len(said) == 1 and f"pid {holder.pid}" in said[0], err
    assert "0 tile(s) done, 6 skipped" in out


def test_a_scheduler_that_does_not_answer_is_refused_in_one_line_and_nothing_is_written(world, tmp_path, run_cli):
    _, model, tiles, _ = world
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = tmp_path / "out"
    t0 = time.monotonic()
    code, out, err = run_cli("batch", model, *tiles, "-o", d, "--scheduler", f"tcp://127.0.0.1:{port}",
                             "--connect-timeout", "3")
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1, err
    assert f"tcp://127.0.0.1:{port} did not answer within 3 s" in lines[0] and "--connect-timeout" in lines[0]
    assert not d.exists() and time.monotonic() - t0 < 120
    code, _, err = run_cli("batch", model, *tiles, "-o", d, "--connect-timeout", "0")
    assert code == 1 and "--connect-timeout 0 must be a positive number" in err and not d.exists()
