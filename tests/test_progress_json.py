"""``lrnav-geo --progress json``: machine-readable progress and error events on stderr (the QGIS
plugin's protocol): one JSON object per line, nothing else changes."""
import json

from conftest import NB1, NB_CLASSES, NB_LABELS


def events(stderr: str) -> list[dict]:
    return [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]


def test_progress_events_are_json_lines_ending_at_the_total(tmp_path, run_cli):
    out = tmp_path / "masks.tif"
    code, stdout, err = run_cli("--progress", "json", "rasterize", NB1, NB_LABELS, "--class-field", "Cinqclasses",
                                "--classes", NB_CLASSES, "-o", out)
    assert code == 0, err
    ev = events(err)
    assert ev and all(e["event"] == "progress" for e in ev)
    assert {e["step"] for e in ev} == {"burning labels"} and {e["unit"] for e in ev} == {"block"}
    done = [e["done"] for e in ev]
    assert done == sorted(done) and ev[-1]["done"] == ev[-1]["total"] > 0
    assert "wrote " in stdout  # the report on stdout is unchanged
    # the default renders no JSON
    code, _, err = run_cli("rasterize", NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", NB_CLASSES,
                           "-o", tmp_path / "m2.tif")
    assert code == 0 and events(err) == []


def test_errors_become_one_json_event_with_the_one_line_message(tmp_path, run_cli):
    code, _, err = run_cli("--progress", "json", "rasterize", tmp_path / "missing.tif", "-o", tmp_path / "m.tif")
    assert code == 1
    ev = events(err)
    assert len(ev) == 1 and ev[0]["event"] == "error" and ev[0]["exit_code"] == 1
    text = [line for line in err.splitlines() if not line.startswith("{")]
    assert text == [f"error: {ev[0]['message']}"] and "missing.tif" in ev[0]["message"]
    # bad usage: exit 1 like every user mistake (README, "Exit status"), also reported as an event
    code, _, err = run_cli("--progress", "json", "route", "-o", tmp_path / "r.geojson")  # neither COST nor --model
    ev = events(err)
    assert code == 1 and ev[-1]["event"] == "error" and ev[-1]["exit_code"] == 1 and "COST" in ev[-1]["message"]


def test_progress_none_is_quiet_and_the_env_variable_selects_json(tmp_path, run_cli, monkeypatch):
    args = ("rasterize", NB1, NB_LABELS, "--class-field", "Cinqclasses", "--classes", NB_CLASSES)
    code, _, err = run_cli("--progress", "none", *args, "-o", tmp_path / "a.tif")
    assert code == 0 and err.strip() == ""
    monkeypatch.setenv("LRNAV_PROGRESS", "json")
    code, _, err = run_cli(*args, "-o", tmp_path / "b.tif")
    assert code == 0 and events(err)[-1]["event"] == "progress"
