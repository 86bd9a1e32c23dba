"""The docs match the code: every path they name exists, every module is in the architecture's list, help examples
paste as they are, and every shell example marked runnable runs on the sample tiles as pasted.

A runnable example is a code block (fenced or indented) preceded by the line ``<!-- runnable -->`` in README.md or
docs/*.md. The marked blocks of one page run in order in one temporary folder that holds ``sample_tiles/`` and
``.venv/`` (links to this checkout's), so a page's later block may use what an earlier one wrote; each must exit 0.
Mark only examples that run in seconds.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TOP = "sample_tiles|docs|geonav|cli|tests|benchmarks|tools|qgis_plugin"
PATH_RE = re.compile(rf"(?<![\w./-])((?:{TOP})/[A-Za-z0-9_./-]*[A-Za-z0-9_/])(?![<*{{\w/-]|\.\w)")
LINK_RE = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
MARKER = "<!-- runnable -->"


def _exists(page: Path, rel: str) -> bool:
    for base in (ROOT, page.parent):
        if (base / rel).exists():
            return True
        head, dot, _ = rel.rpartition(".")  # geonav/io/rasters.open_raster: a function of rasters.py
        if dot and (base / f"{head}.py").is_file():
            return True
    return False


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_path_the_docs_name_exists(page):
    text = page.read_text()
    named = {m.group(1) for m in PATH_RE.finditer(text)}
    linked = {m.group(1) for m in LINK_RE.finditer(text) if not re.match(r"[a-z]+:", m.group(1))}
    missing = sorted(p for p in named | linked if not _exists(page, p))
    assert not missing, f"{page.name} names paths that do not exist: {missing}"


def test_the_path_check_can_fail(tmp_path):
    page = tmp_path / "x.md"
    page.write_text("see `sample_tiles/demo_mission.toml` and [guide](guide-nothing.md)")
    text = page.read_text()
    assert [m.group(1) for m in PATH_RE.finditer(text)] == ["sample_tiles/demo_mission.toml"]
    assert not _exists(page, "sample_tiles/demo_mission.toml") and _exists(page, "sample_tiles/demo/mission.toml")
    assert not _exists(page, "guide-nothing.md")


def test_the_architecture_lists_every_module():
    text = (ROOT / "docs" / "architecture.md").read_text()
    mods = [p for p in [*(ROOT / "geonav").glob("*/*.py"), *(ROOT / "cli").glob("*.py")] if p.name != "__init__.py"]
    missing = sorted(str(p.relative_to(ROOT)) for p in mods if not re.search(rf"(?<![\w/]){re.escape(p.name)}\b", text))
    assert not missing, f"docs/architecture.md's module list lacks {missing}"


def _help_texts():
    from click.testing import CliRunner
    from geonav_cli.main import COMMANDS, group

    runner = CliRunner()
    for name in sorted(COMMANDS):
        res = runner.invoke(group, [name, "--help"], terminal_width=200)
        assert res.exit_code == 0, (name, res.output)
        yield name, res.output


def test_help_examples_continue_their_lines_so_they_paste():
    bad = []
    for name, text in _help_texts():
        lines = text.splitlines()
        for i, line in enumerate(lines[:-1]):
            nxt = lines[i + 1]
            indent = len(line) - len(line.lstrip())
            in_command = line.lstrip().startswith("lrnav-geo ") or (i and lines[i - 1].rstrip().endswith("\\"))
            continues = nxt.strip().startswith("-") and len(nxt) - len(nxt.lstrip()) > indent
            if in_command and continues and not line.rstrip().endswith("\\"):
                bad.append(f"{name}: {line.strip()}")
    assert not bad, bad


def runnable_blocks(text: str) -> list[str]:
    """The code blocks of a Markdown page that follow a ``<!-- runnable -->`` line (fenced or indented)."""
    lines, blocks, i = text.splitlines(), [], 0
    while i < len(lines):
        if lines[i].strip() != MARKER:
            i += 1
            continue
        i += 1
        while i < len(lines) and not lines[i].strip():
            i += 1
        body = []
        if i < len(lines) and lines[i].startswith("```"):
            i += 1
            while i < len(lines) and not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
        else:
            while i < len(lines) and (lines[i].startswith("    ") or not lines[i].strip()):
                body.append(lines[i][4:])
                i += 1
        blocks.append("\n".join(body).strip() + "\n")
    return blocks


def test_runnable_blocks_are_found_fenced_or_indented():
    text = f"a\n\n{MARKER}\n\n    mkdir -p out\n    echo \\\n        x\n\nb\n{MARKER}\n```bash\necho y\n```\n"
    assert runnable_blocks(text) == ["mkdir -p out\necho \\\n    x\n", "echo y\n"]


#: pages whose runnable blocks their own test runs (and checks the outputs of): not run twice
OWN_TEST = {"guide-your-data.md": "tests/test_guide_your_data.py"}
MARKED = [p for p in PAGES if MARKER in p.read_text() and p.name not in OWN_TEST]


def test_pages_with_their_own_test_have_it():
    for page, test in OWN_TEST.items():
        assert MARKER in (ROOT / "docs" / page).read_text() and (ROOT / test).is_file()


def test_some_examples_are_marked_runnable():
    assert {p.name for p in MARKED} >= {"README.md", "guide-install-rasterize.md"}


@pytest.mark.parametrize("page", MARKED, ids=lambda p: p.name)
def test_marked_shell_examples_run_as_pasted(page, tmp_path):
    (tmp_path / "sample_tiles").symlink_to(ROOT / "sample_tiles")
    (tmp_path / ".venv").symlink_to(Path(sys.prefix))  # the venv running the tests: .venv/bin/lrnav-geo
    env = {**os.environ, "LRNAV_PROGRESS": "none"}
    for k, block in enumerate(runnable_blocks(page.read_text())):
        out = subprocess.run(["bash", "-e", "-c", block], cwd=tmp_path, capture_output=True, text=True, env=env)
        assert out.returncode == 0, f"{page.name} runnable block {k + 1} failed:\n{block}\n{out.stderr[-3000:]}"
