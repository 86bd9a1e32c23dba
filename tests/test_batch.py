"""``lrnav-geo batch`` end to end on the real Massachusetts tile cut into tiles.

Oracles: ``classify`` of the merged image (byte for byte, seams included), GDAL reading our VRTs, the
route on the merged cost raster, an uninterrupted run (for kill-and-resume). One external Dask cluster
(``dask scheduler`` + ``dask worker`` processes on 127.0.0.1, started and ended here) serves the module;
one test uses the default LocalCluster and one a TLS cluster with self-made certificates.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from classify_helpers import write_calibrated_model
from conftest import MA_IMAGE, NB1
from geonav.config import CostProfile, THESIS_URBAN_WEIGHTS
from geonav import load_model
from geonav.pipeline.batch import run_batch
from geonav.pipeline.classify import classify_image

CROP = (300, 250, 160, 200)  # row, col, height, width of the Massachusetts tile (1 m, nodata 255)
CUTS = (70, 90)              # row and column where the crop is cut into 4 tiles (not on a compute-tile edge)
PROFILE = CostProfile(weights=dict(THESIS_URBAN_WEIGHTS))
PROFILE2 = CostProfile(weights={"building": 50.0, "road": -10.0, "grass": -5.0, "debris": 5.0}, c_unknown=20.0)
REPO = Path(__file__).resolve().parents[1]


def _write(path, data, transform, prof):
    p = dict(prof, height=data.shape[1], width=data.shape[2], transform=transform, tiled=False)
    for k in ("blockxsize", "blockysize", "compress"):
        p.pop(k, None)
    with rasterio.open(path, "w", **p) as dst:
        dst.write(data)
    return str(path)


def cut_tiles(folder: Path, rcut: int = CUTS[0], ccut: int = CUTS[1]):
    """The crop as one file and as 4 tiles (GDAL windows of the real tile)."""
    folder.mkdir(parents=True, exist_ok=True)
    r0, c0, h, w = CROP
    with rasterio.open(MA_IMAGE) as src:
        prof = src.profile
        win = Window(c0, r0, w, h)
        data, t = src.read(window=win), src.window_transform(win)
    merged = _write(folder / "merged.tif", data, t, prof)
    (folder / "tiles").mkdir(exist_ok=True)
    tiles = []
    for i, (a, b) in enumerate([(0, rcut), (rcut, h)]):
        for j, (c, d) in enumerate([(0, ccut), (ccut, w)]):
            tw = Window(c, a, d - c, b - a)
            tiles.append(_write(folder / "tiles" / f"t{i}{j}.tif", data[:, a:b, c:d],
                                rasterio.windows.transform(tw, t), prof))
    return merged, tiles


def sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def tile_hashes(outdir) -> dict[str, str]:
    return {p.name: sha(p) for p in sorted((Path(outdir) / "tiles").glob("*.tif"))}


def read_bits(path):
    with rasterio.open(path) as ds:
        return ds.read().view(np.uint32 if ds.dtypes[0] == "float32" else np.uint8), ds.transform, ds.crs


def _start(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, **kw)


def _stop(*procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _start_cluster(folder: Path, tls_args=()):
    """``dask scheduler`` + one ``dask worker`` on 127.0.0.1; returns (address, processes)."""
    sf = folder / "scheduler.json"
    sched = _start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sf),
                    *tls_args])
    deadline = time.monotonic() + 90
    while not sf.exists() and time.monotonic() < deadline and sched.poll() is None:
        time.sleep(0.2)
    if not sf.exists():
        _stop(sched)
        pytest.fail("dask scheduler did not start")
    time.sleep(0.2)
    addr = json.loads(sf.read_text())["address"]
    worker = _start(["worker", "--scheduler-file", str(sf), "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                     "--host", "127.0.0.1", "--local-directory", str(folder), *tls_args])
    return addr, (worker, sched)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    addr, procs = _start_cluster(tmp_path_factory.mktemp("dask"))
    try:
        yield addr
    finally:
        _stop(*procs)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    model = write_calibrated_model(root / "model.lrnav")
    merged, tiles = cut_tiles(root / "in")
    return root, str(model), merged, tiles


#: run name -> (mode, dtype, compute tile): the default tiles do not fit the small tiles' seams, so their
#: edges stay where the tiles are; with 32-px compute tiles the seams move to compute-tile edges
CONFIGS = {"dense": ("dense", "float32", None), "fast": ("fast", "uint8", None), "dense32": ("dense", "float32", 32)}


@pytest.fixture(scope="module")
def oracle(data):
    """classify of the merged crop, with cost, in each configuration."""
    root, model, merged, _ = data
    bundle = load_model(model)
    out = {}
    for run, (mode, dtype, tile_px) in CONFIGS.items():
        p, c = root / f"merged_{run}.probs.tif", root / f"merged_{run}.cost.tif"
        classify_image(bundle, merged, p, mode=mode, dtype=dtype, cost_path=c, cost_profile=PROFILE, device="cpu",
                       quicklook=False, tile_px=tile_px)
        out[run] = (p, c)
    return out


@pytest.fixture(scope="module")
def batches(data, cluster):
    """The 4 tiles through batch on the external cluster, both modes."""
    root, model, _, tiles = data
    out = {}
    for run, (mode, dtype, tile_px) in CONFIGS.items():
        d = root / f"out_{run}"
        res = run_batch(model, [str(root / "in" / "tiles")], d, profile=PROFILE, mode=mode, dtype=dtype,
                        scheduler=cluster, tile_px=tile_px)
        assert res.ok and sorted(res.done) == ["t00", "t01", "t10", "t11"], res.failed
        out[run] = d
    return out


@pytest.mark.parametrize("run", list(CONFIGS))
def test_tiles_equal_the_merged_image_byte_for_byte_seams_included(oracle, batches, run):
    mode = CONFIGS[run][0]
    probs, cost = oracle[run]
    d = batches[run]
    for merged, vrt in ((probs, d / "probs.vrt"), (cost, d / "cost.vrt")):
        a, ta, ca = read_bits(merged)
        b, tb, cb = read_bits(vrt)  # GDAL mosaics the tiles
        assert ta == tb and ca == cb and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    with rasterio.open(probs) as m:
        assert (m.read_masks(1) > 0).mean() > 0.3  # most of the crop is classified: the seams are really compared
        for name in ("t00", "t11"):  # each tile is a COG on its part of the merged output grid
            with rasterio.open(d / "tiles" / f"{name}.probs.tif") as t:
                assert t.crs == m.crs and t.res == m.res and t.descriptions == m.descriptions
                assert t.tags()["lrnav_mode"] == mode
                r, c = (~m.transform) @ (t.transform.c, t.transform.f)
                assert abs(r - round(r)) < 1e-9 and abs(c - round(c)) < 1e-9
    recs = [json.loads(x) for x in (d / "manifest.jsonl").read_text().splitlines()]
    assert recs[0]["kind"] == "batch" and recs[0]["mode"] == mode
    tile = {r["name"]: r for r in recs[1:] if r["kind"] == "tile"}
    assert [r["kind"] for r in recs[1:]].count("run") == 2  # the run's start and end
    assert set(tile) == {"t00", "t01", "t10", "t11"}
    # where a tile's edge is (dense: output pixel = input pixel): at the cut, or moved to a compute-tile edge
    want = {"dense": [0, 0, 70, 90], "fast": [0, 0, 14, 19], "dense32": [0, 0, 64, 96]}[run]
    assert tile["t00"]["out_window"] == want
    for r in tile.values():
        assert r["status"] == "ok" and r["input"].endswith(f"{r['name']}.tif") and r["input_bytes"] > 0
        assert r["outputs"]["probs"]["sha256"] == sha(d / r["outputs"]["probs"]["file"])
        assert r["model"] == recs[0]["model"] and len(r["input_fingerprint"]) == 64 and r["seconds"] > 0
    assert (d / "cost.qml").exists() and (d / "cost.png").exists()


def test_route_across_tiles_equals_the_route_on_the_merged_raster(oracle, batches, run_cli, tmp_path):
    _, cost = oracle["dense"]
    with rasterio.open(cost) as ds:
        t = ds.transform
    start, goal = t @ (20, 20), t @ (180, 140)  # corner to corner: crosses both seams
    routes, risk = {}, {}
    for name, raster in (("merged", cost), ("tiles", batches["dense"] / "cost.vrt")):
        out = tmp_path / f"{name}.geojson"
        code, _, err = run_cli("route", raster, "--waypoints-crs", "EPSG:26986", "--start", f"{start[0]},{start[1]}",
                               "--goal", f"{goal[0]},{goal[1]}", "-o", out)
        assert code == 0, err
        fc = json.loads(out.read_text())
        routes[name] = [f["geometry"]["coordinates"] for f in fc["features"]]
        risk[name] = {k: v for k, v in fc["features"][-1]["properties"].items() if k.startswith("expected_m_")}
    assert routes["tiles"] == routes["merged"] and len(routes["merged"][-1]) > 50
    # cost.vrt names probs.vrt as its probabilities (not a tile's), so the route on the mosaic has the same
    # risk report as the route on the merged raster
    assert risk["tiles"] and risk["tiles"] == pytest.approx(risk["merged"], rel=1e-6)


def test_rerun_skips_dry_run_and_costmap_only(data, oracle, batches, cluster, run_cli, tmp_path):
    root, model, _, _ = data
    d = tmp_path / "out"
    shutil.copytree(batches["dense"], d)
    before = tile_hashes(d)
    code, out, err = run_cli("batch", model, root / "in" / "tiles", "-o", d, "--dry-run", "--precision", "fp32")
    assert code == 0 and "0 tile(s) to classify" in out and "4 to skip" in out, out + err
    res = run_batch(model, [str(root / "in" / "tiles")], d, profile=PROFILE, scheduler=cluster)
    assert sorted(res.skipped) == ["t00", "t01", "t10", "t11"] and not res.done
    assert tile_hashes(d) == before
    # new mission weights: cost tiles only, equal to costmap over the merged probabilities
    prof = tmp_path / "p2.toml"
    prof.write_text("[cost]\nc_unknown = 20.0\nc_min = 1.0\n[cost.weights]\nbuilding = 50\nroad = -10\n"
                    "grass = -5\ndebris = 5\n")
    log = tmp_path / "events.jsonl"
    code, out, err = run_cli("batch", model, root / "in" / "tiles", "-o", d, "--costmap-only", "--profile", prof,
                             "--scheduler", cluster, "--log-json", log, "--precision", "fp32")
    assert code == 0, err
    after = tile_hashes(d)
    assert all(after[n] == before[n] for n in before if n.endswith(".probs.tif"))
    assert all(after[n] != before[n] for n in before if n.endswith(".cost.tif"))
    from geonav.pipeline.costmap import recompute_cost
    recompute_cost(oracle["dense"][0], tmp_path / "want.tif", PROFILE2, quicklook=False)
    np.testing.assert_array_equal(read_bits(tmp_path / "want.tif")[0], read_bits(d / "cost.vrt")[0])
    events = [json.loads(x) for x in log.read_text().splitlines()]
    assert [e["event"] for e in events][0] == "plan" and events[-1]["event"] == "done"
    assert sum(e["event"] == "tile" and e["status"] == "ok" for e in events) == 4
    recs = [json.loads(x) for x in (d / "manifest.jsonl").read_text().splitlines()]
    newest = {r["name"]: r for r in recs if r["kind"] == "tile"}
    assert {r["action"] for r in newest.values()} == {"cost"}
    # appended, never rewritten: the first run's records are still there, ahead of the new ones
    assert (batches["dense"] / "manifest.jsonl").read_bytes() == (d / "manifest.jsonl").read_bytes()[
        :len((batches["dense"] / "manifest.jsonl").read_bytes())]


def test_a_rerun_without_a_tile_keeps_the_batchs_compute_tile(data, batches, cluster, tmp_path):
    """A batch started with another compute tile (e.g. an older default) resumes with it: nothing to redo,
    no refusal; naming another tile is still refused."""
    root, model, _, _ = data
    d = tmp_path / "out"
    shutil.copytree(batches["dense32"], d)
    before = tile_hashes(d)
    res = run_batch(model, [str(root / "in" / "tiles")], d, profile=PROFILE, mode="dense", dtype="float32",
                    scheduler=cluster, precision="fp32")
    assert sorted(res.skipped) == ["t00", "t01", "t10", "t11"] and not res.done
    assert tile_hashes(d) == before
    from geonav.errors import InputError
    with pytest.raises(InputError, match="tile_px 32"):
        run_batch(model, [str(root / "in" / "tiles")], d, profile=PROFILE, mode="dense", dtype="float32",
                  scheduler=cluster, tile_px=64, precision="fp32")


def test_kill_then_rerun_gives_identical_outputs(data, batches, cluster, tmp_path):
    root, model, _, _ = data
    d = tmp_path / "out"
    cmd = [sys.executable, "-m", "geonav_cli.main", "batch", model, str(root / "in" / "tiles"), "-o", str(d),
           "--mode", "fast", "--dtype", "uint8", "--scheduler", cluster, "--precision", "fp32"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    man = d / "manifest.jsonl"
    deadline = time.monotonic() + 900  # a bound on the wait, not a timing: a busy machine starts slowly
    while time.monotonic() < deadline and proc.poll() is None:  # kill once the first tile is recorded
        if man.exists() and '"kind": "tile"' in man.read_text():
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert man.exists(), "the batch recorded no tile before it was killed"
    n_before = len([x for x in man.read_text().splitlines() if '"tile"' in x])
    res = run_batch(model, [str(root / "in" / "tiles")], d, profile=PROFILE, mode="fast", dtype="uint8",
                    scheduler=cluster)
    assert res.ok and len(res.skipped) == n_before and len(res.done) + len(res.skipped) == 4
    assert tile_hashes(d) == tile_hashes(batches["fast"])
    assert not [p for p in (d / "tiles").iterdir() if ".tmp" in p.name]


def test_default_local_cluster_reports_a_failed_tile_and_retries_it(data, run_cli, tmp_path):
    root, model, _, tiles = data
    src = tmp_path / "in"
    src.mkdir()
    for t in tiles[:2]:
        shutil.copy(t, src)
    bad = src / "broken.tif"
    bad.write_bytes(b"II*\x00" + os.urandom(3000))  # a TIFF signature, then garbage
    d = tmp_path / "out"
    code, out, err = run_cli("batch", model, src, "-o", d, "--mode", "fast", "--workers", "1")
    assert code == 1 and "failed: broken:" in err and "1 of 3 tile(s) failed" in err, out + err
    assert sorted(p.name for p in (d / "tiles").iterdir()) == [
        "t00.cost.tif", "t00.probs.tif", "t01.cost.tif", "t01.probs.tif"]
    code, out, err = run_cli("batch", model, src, "-o", d, "--mode", "fast", "--workers", "1")
    assert code == 1 and "failed: broken:" in err and "0 tile(s) done, 2 skipped" in out, out + err
    bad.unlink()
    with rasterio.open(NB1) as nb:  # the tile repaired (another area, another grid: its own group)
        _write(bad, nb.read(), nb.transform, nb.profile)
    code, out, err = run_cli("batch", model, src, "-o", d, "--mode", "fast", "--workers", "1", "--retry-failed")
    assert code == 0 and "1 tile(s) done, 2 skipped" in out and "2 tile(s)" in out, out + err
    assert (d / "probs-g2.vrt").exists() or (d / "probs-g1.vrt").exists()


def test_bad_inputs_are_one_line_and_leave_everything_as_it_was(data, batches, run_cli, tmp_path, make_geotiff):
    root, model, _, tiles = data
    d = tmp_path / "out"
    code, _, err = run_cli("batch", model, str(tmp_path / "nothing" / "*.tif"), "-o", d)
    assert code == 1 and "matches no file" in err and len(err.strip().splitlines()) == 1 and not d.exists()
    four = make_geotiff(np.full((4, 60, 60), 100, np.uint8), crs="EPSG:26986", name="four.tif")
    code, _, err = run_cli("batch", model, tiles[0], four, "-o", d)
    assert code == 1 and "different band counts" in err and len(err.strip().splitlines()) == 1 and not d.exists()
    nocrs = make_geotiff(np.full((3, 60, 60), 100, np.uint8), crs=None, name="nocrs.tif")
    code, _, err = run_cli("batch", model, tiles[0], nocrs, "-o", d)
    assert code == 1 and "nocrs.tif has no CRS" in err and len(err.strip().splitlines()) == 1 and not d.exists()
    other = write_calibrated_model(tmp_path / "other.lrnav", seed=1)
    d2 = tmp_path / "out2"
    shutil.copytree(batches["dense"], d2)
    before = {p: sha(p) for p in d2.rglob("*") if p.is_file()}
    code, _, err = run_cli("batch", other, root / "in" / "tiles", "-o", d2)
    assert code == 1 and "another model" in err and len(err.strip().splitlines()) == 1
    assert {p: sha(p) for p in d2.rglob("*") if p.is_file()} == before


def test_list_files_globs_and_vrt_inputs_name_outputs_inside_outdir(data, tmp_path):
    from geonav.core.blocks import ModeGeometry
    from geonav.io.manifest import expand_inputs
    from geonav.pipeline.batch_plan import plan_groups, write_group_mosaic
    root, _, merged, tiles = data
    lst = tmp_path / "sub" / "list.txt"
    lst.parent.mkdir()
    lst.write_text("# tiles\n" + "\n".join(os.path.relpath(t, lst.parent) for t in tiles[:2]) + "\n\n")
    got = expand_inputs([f"@{lst}", str(Path(tiles[0]).parent / "t1*.tif"), tiles[0]])
    assert got == [tiles[0], tiles[1], tiles[2], tiles[3]]
    # our VRT of the tiles reads, through GDAL, exactly as the merged file
    groups, bad = plan_groups(tiles, ModeGeometry("dense", 29, 128))
    assert len(groups) == 1 and not bad
    vrt = write_group_mosaic(groups[0], str(tmp_path / "m.vrt"))
    with rasterio.open(vrt) as v, rasterio.open(merged) as m:
        assert v.transform == m.transform and np.array_equal(v.read(), m.read())
        assert np.array_equal(v.read_masks(1), m.read_masks(1))
    # a VRT given as INPUT: its sources are the tiles; names from it never leave OUTDIR/tiles
    text = Path(vrt).read_text().replace(tiles[3], "../../" + "evil name.tif")
    shutil.copy(tiles[3], tmp_path / "evil name.tif")
    (tmp_path / "a" / "b").mkdir(parents=True)
    user = tmp_path / "a" / "b" / "user.vrt"
    user.write_text(text.replace('relativeToVRT="0">../../', 'relativeToVRT="1">../../'))
    groups, _ = plan_groups([str(user)], ModeGeometry("dense", 29, 128))
    assert [t.name for t in groups[0].tiles] == ["t00", "t01", "t10", "evil_name"]
    with rasterio.open(user) as v, rasterio.open(merged) as m:
        assert np.array_equal(v.read(), m.read())


def _certificates(folder: Path) -> tuple[str, str, str]:
    """A throw-away CA and one certificate for 127.0.0.1 signed by it (openssl CLI)."""
    ca_key, ca, key, csr, cert = (str(folder / n) for n in ("ca.key", "ca.pem", "node.key", "node.csr", "node.pem"))
    ext = folder / "ext.cnf"
    ext.write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    run = lambda *a: subprocess.run(["openssl", *a], check=True, capture_output=True)  # noqa: E731
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", ca_key, "-out", ca, "-days", "2", "-subj", "/CN=lrnav test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1")
    run("x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert, "-days", "2",
        "-extfile", str(ext))
    return ca, cert, key


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_tls_cluster_gives_the_same_tiles(data, batches, run_cli, tmp_path):
    root, model, _, _ = data
    ca, cert, key = _certificates(tmp_path)
    tls = ["--tls-ca-file", ca, "--tls-cert", cert, "--tls-key", key]
    addr, procs = _start_cluster(tmp_path, ["--protocol", "tls", *tls])
    try:
        assert addr.startswith("tls://127.0.0.1:")
        d = tmp_path / "out"
        code, out, err = run_cli("batch", model, root / "in" / "tiles", "-o", d, "--mode", "fast", "--dtype", "uint8",
                                 "--scheduler", addr, "--precision", "fp32", *tls)
        assert code == 0 and "4 tile(s) done" in out and addr in out, out + err
        assert tile_hashes(d) == tile_hashes(batches["fast"])
        # without the certificates the client is refused, in one line
        code, _, err = run_cli("batch", model, root / "in" / "tiles", "-o", tmp_path / "o2", "--scheduler", addr)
        assert code == 1 and "--tls-ca-file" in err and len(err.strip().splitlines()) == 1
    finally:
        _stop(*procs)
