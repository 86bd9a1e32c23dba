"""The examples in the public API's docstrings run (doctest), from any working directory."""
from __future__ import annotations

import doctest
import importlib

import numpy as np
import pytest

import geonav

#: every module holding a public name, plus the helpers whose examples the docs point to
MODULES = sorted(set(geonav._API.values()) | {"geonav", "geonav.errors", "geonav.core.blocks", "geonav.io.samples",
                                               "geonav.ml.device", "geonav.core.cost",
                                               "geonav.core.lazy", "geonav.core.risk"})


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples must not depend on the working directory
    module = importlib.import_module(name)
    np_opts = np.get_printoptions()
    try:
        res = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, report=True,
                              extraglobs={"np": np})
    finally:
        np.set_printoptions(**np_opts)
    assert res.failed == 0, f"{res.failed} of {res.attempted} examples failed in {name}"


def test_every_public_name_has_an_example():
    missing = [n for n in geonav.__all__ if ">>>" not in (getattr(geonav, n).__doc__ or "")
               and n != "GeonavError"]  # GeonavError's example is its module's (geonav.errors)
    assert missing == []
    assert ">>>" in importlib.import_module("geonav.errors").__doc__
