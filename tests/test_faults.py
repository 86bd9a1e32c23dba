"""Faults during the long commands: SIGKILL / SIGTERM at several points, a full disk, a file-size limit.

Each kill runs the real CLI in a subprocess (``fault_driver.py`` delivers the signal at the N-th progress
update, or just before the N-th rename of a finished temporary onto its output); then:
* no output is ever half-written: each output is absent or equal to an uninterrupted run's;
* after SIGTERM no temporary is left (the handler unwinds and removes it);
* a rerun (in-process) succeeds, removes what a SIGKILL left, and writes outputs byte-identical to an
  uninterrupted run's (the model file records its training time, so for ``train`` the weights, the
  calibration and everything but the timings are compared).
A full disk is a small tmpfs mounted for the test (root only); otherwise, and in addition for two
commands, ``RLIMIT_FSIZE`` in a subprocess. Either way: exit 1, one line naming the folder and the cause,
no temporary left, and an existing good output left exactly as it was.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from corpus_inputs import build_inputs, lonlat, run

HERE = Path(__file__).resolve().parent
NB = ["--class-field", "cls", "--classes", "1=building,2=road"]

#: command -> (argv with {o} for the output folder and {name} for inputs, the outputs to compare)
COMMANDS = {
    "rasterize": (["rasterize", "{img}", "{labels}", *NB, "-o", "{o}/m.tif", "--quicklook", "{o}/m.png"],
                  ["m.tif", "m.png"]),
    "dataset": (["dataset", "{img}", "{labels}", *NB, "--method", "B", "--background", "other", "--count", "120",
                 "--patch-px", "9", "--split", "halves", "-o", "{o}/t.npz"], ["t.npz", "t.png"]),
    "train": (["train", "{train}", "-o", "{o}/m.lrnav", "--epochs", "2", "--threads", "1", "--json", "{o}/m.json"],
              ["m.lrnav"]),
    "classify": (["classify", "{model}", "{img}", "-o", "{o}/p.tif", "--cost", "{o}/c.tif", "--profile", "{profile}",
                  "--block", "32"], ["p.tif", "c.tif", "c.qml", "c.png"]),
    "route": (["route", "{cost}", "--start", lonlat(3, 3), "--via", lonlat(80, 10), "--goal", lonlat(90, 90),
               "-o", "{o}/r.geojson", "--gpkg", "{o}/r.gpkg"], ["r.geojson"]),
}

#: (command, point, n, signal): mid-computation, before the first rename, before a later rename
FAULTS = [
    ("rasterize", "progress", 1, "SIGKILL"), ("rasterize", "rename", 2, "SIGTERM"),
    ("dataset", "progress", 2, "SIGTERM"), ("dataset", "rename", 1, "SIGKILL"),
    ("train", "progress", 2, "SIGKILL"), ("train", "rename", 1, "SIGTERM"),
    ("classify", "progress", 1, "SIGKILL"), ("classify", "rename", 1, "SIGTERM"), ("classify", "rename", 3, "SIGKILL"),
    ("route", "rename", 1, "SIGKILL"), ("route", "rename", 2, "SIGTERM"),
]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_inputs(tmp_path_factory.mktemp("inputs"))


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory):
    """Outputs of one uninterrupted in-process run of each command: ``{command: {file: bytes}}``."""
    from geonav_cli.main import cli
    ref = {}
    for name, (argv, files) in COMMANDS.items():
        o = tmp_path_factory.mktemp(f"ref-{name}")
        code, _, err = run(cli, _args(argv, world, o))
        assert code == 0, err
        ref[name] = {f: (o / f).read_bytes() for f in files}
    return ref


def _args(argv, world, o):
    return [a.format(o=o, **world) for a in argv]


def _same(name: str, fname: str, got: bytes, want: bytes) -> bool:
    if name == "train" and fname.endswith(".lrnav"):
        return _model_core(got) == _model_core(want)
    return got == want


def _model_core(blob: bytes):
    """A model file without its timings: safetensors tensors and metadata minus seconds/speed."""
    from safetensors.numpy import load
    n = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8:8 + n])
    meta = header.get("__metadata__", {})
    tensors = {k: v.tobytes() for k, v in load(blob).items()}

    def strip(o):
        if isinstance(o, dict):
            return {k: strip(v) for k, v in o.items() if k not in ("seconds", "patterns_per_s")}
        if isinstance(o, list):
            return [strip(v) for v in o]
        return o

    def parse(v):
        try:
            return strip(json.loads(v))
        except (TypeError, ValueError):
            return v

    return tensors, {k: parse(v) for k, v in meta.items()}


def _hidden(o: Path) -> list[str]:
    return sorted(f for f in os.listdir(o) if f.startswith("."))


@pytest.mark.parametrize("fault", FAULTS, ids=["-".join(map(str, f)) for f in FAULTS])
def test_killed_run_leaves_no_half_output_and_a_rerun_is_identical(fault, world, reference, tmp_path):
    from geonav_cli.main import cli

    name, point, n, sig = fault
    argv, files = COMMANDS[name]
    o = tmp_path / "out"
    o.mkdir()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(HERE / "fault_driver.py"), point, str(n), sig, "--",
                           *_args(argv, world, o)], env=env, capture_output=True, text=True, timeout=300)
    signum = getattr(signal, sig)
    assert proc.returncode in (-signum, 128 + signum), (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    for f in files:  # never half-written: absent, or exactly the uninterrupted run's
        if (o / f).exists():
            assert _same(name, f, (o / f).read_bytes(), reference[name][f]), f
    if sig == "SIGTERM":
        assert _hidden(o) == []  # the handler removed the temporary
    code, _, err = run(cli, _args(argv, world, o))
    assert code == 0, err
    assert _hidden(o) == []  # what a SIGKILL left was removed by the rerun
    for f in files:
        assert _same(name, f, (o / f).read_bytes(), reference[name][f]), f


# --- a full disk -------------------------------------------------------------------------------------
def _mount_tmpfs(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.fixture(scope="module")
def can_mount(tmp_path_factory):
    p = tmp_path_factory.mktemp("probe") / "fs"
    ok = _mount_tmpfs(p, 64)
    if ok:
        _umount(p)
    return ok


#: command -> the output the small disk cannot hold, and a disk size (kB) that holds the old one only
DISK = {"rasterize": ("m.tif", 8), "dataset": ("t.npz", 8), "train": ("m.lrnav", 8), "classify": ("p.tif", 8),
        "route": ("r.geojson", 4)}


def _argv_single(name, world, o):
    """The command writing only the output that fills the disk (no quicklook / second output)."""
    argv, _ = COMMANDS[name]
    args = _args(argv, world, o)
    for opt in ("--quicklook", "--cost", "--gpkg", "--json", "--profile"):
        if opt in args:
            i = args.index(opt)
            del args[i:i + 2]
    if name == "dataset":
        args.append("--no-quicklook")
    return args


@pytest.mark.parametrize("name", list(DISK) + ["train-before-work"])
def test_full_disk_keeps_the_old_output_and_says_so(name, world, reference, tmp_path, can_mount, monkeypatch):
    """The disk fills while the output is written (the early free-space check is switched off, so the
    write itself fails), or, for ``train-before-work``, is full from the start: refused before training."""
    from geonav.io import outputs
    from geonav_cli.main import cli

    before_work = name == "train-before-work"
    name = "train" if before_work else name
    if not before_work:
        monkeypatch.setattr(outputs, "_MIN_FREE_BYTES", 0)

    if not can_mount:
        pytest.skip("cannot mount a tmpfs here (not root); the RLIMIT_FSIZE test covers a failed write")
    fname, size_kb = DISK[name]
    fs = tmp_path / "small"
    assert _mount_tmpfs(fs, size_kb)
    try:
        # an older good output, then a little filler, so the disk cannot hold a second copy
        old = b"x" * (1024 if name == "route" else 2048)  # stands for the previous run's good file
        (fs / fname).write_bytes(old)
        fd = os.open(fs / "other.bin", os.O_WRONLY | os.O_CREAT)
        try:  # fill the disk to the last byte
            while True:
                os.write(fd, b"\0" * 512)
        except OSError:
            pass
        finally:
            os.close(fd)
        code, _, err = run(cli, _argv_single(name, world, fs))
        errors = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
        assert code == 1, err
        assert len(errors) == 1 and err.strip().splitlines()[-1] == errors[0], err  # train prints epochs first
        assert "disk is full" in errors[0] and str(fs) in errors[0] and "left as it" in errors[0], errors[0]
        assert ("epoch" not in err) if before_work else True  # no work was done
        assert (fs / fname).read_bytes() == old
        assert sorted(os.listdir(fs)) == sorted([fname, "other.bin"])  # no temporary left
    finally:
        _umount(fs)


_FSIZE_CHILD = """
import resource, sys
sys.path.insert(0, {here!r})
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
from geonav_cli.main import cli
cli({args!r})
"""


@pytest.mark.parametrize("name", ["rasterize", "classify"])
def test_file_size_limit_is_a_one_line_error(name, world, tmp_path):
    o = tmp_path / "out"
    o.mkdir()
    (o / DISK[name][0]).write_bytes(b"old good file")
    code = _FSIZE_CHILD.format(here=str(HERE), limit=512, args=_argv_single(name, world, o))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert len(lines) == 1 and "file is too large" in lines[0] and str(o) in lines[0], proc.stderr  # real stderr
    assert (o / DISK[name][0]).read_bytes() == b"old good file"
    assert _hidden(o) == []
