"""Outputs shared by every task: the overwrite check made before any work, and JSON reports.

The command line calls :func:`refuse_overwrite` with the parameter names of its outputs (``output``,
``cost_path``, ...), so a refusal names the parameter and the CLI shows its option; it writes its
JSON reports with :func:`write_json` (strict JSON, atomic).
"""
from __future__ import annotations

from geonav.io.atomic import refuse_overwrite
from geonav.io.reports import write_json

__all__ = ["refuse_overwrite", "write_json"]
