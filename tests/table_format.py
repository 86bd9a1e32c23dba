"""Checks that a command's printed tables follow cli/units.py's one format (used by the route, demo, simulate tests)."""
from __future__ import annotations

import re

NUM = {1: re.compile(r"^-?\d{1,3}(,\d{3})*\.\d$"), 0: re.compile(r"^\d{1,3}(,\d{3})*$")}
PCT = re.compile(r"^\d{1,3}\.\d%$")
ROUTE_HEADERS = ["leg", "length m", "cost", "time min", "energy kJ", "low-confidence", "high-cost"]


def table(text: str, headers: list[str]) -> list[list[str]]:
    """The rows under the header line ``headers`` (cells split on two or more spaces), up to the next blank line."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if re.split(r"\s{2,}", line.strip()) == headers:
            assert set(lines[i + 1].replace(" ", "")) == {"-"}, lines[i + 1]
            rows = []
            for ln in lines[i + 2:]:
                cells = re.split(r"\s{2,}", ln.strip())
                if not ln.strip() or len(cells) != len(headers):
                    break
                rows.append(cells)
            return rows
    raise AssertionError(f"no table with headers {headers} in:\n{text}")


def assert_route_table(text: str) -> list[list[str]]:
    rows = table(text, ROUTE_HEADERS)
    assert rows and rows[-1][0] in ("all", "route"), rows
    for r in rows:
        assert all(NUM[1].match(c) for c in r[1:5]), r  # m, cost, min, kJ: one decimal, thousands grouped
        assert all(PCT.match(c) for c in r[5:]), r
    return rows
