"""`route --model`'s closing lines: the time against classifying everything first, and the hint when that
would have been faster (the rates are this run's own)."""
from __future__ import annotations

from geonav_cli.route import render_lazy_report


def _rep(seconds: float, share: float) -> dict:
    return {"per_round": [{"round": 1, "leg": 1, "blocks": 3, "classify_s": 1.0, "search_s": 2.0}],
            "classified_share": share, "blocks_classified": 30, "blocks_total": 100, "block_px": 128,
            "blocks_from_cache": 0, "seconds": seconds, "classify_s": 3.0, "search_s": seconds - 3.0, "rounds": 1,
            "classify_s_per_block": 0.1, "classify_all_estimate_s": 10.0}


def test_a_run_slower_than_classifying_everything_says_so(capsys):
    render_lazy_report(_rep(seconds=25.0, share=0.3))
    out = capsys.readouterr().out
    assert "this run took 2.50x that" in out
    assert "classifying everything first would have been faster here" in out and "classify --cost" in out


def test_a_run_that_saved_time_gives_no_hint(capsys):
    render_lazy_report(_rep(seconds=4.0, share=0.3))
    out = capsys.readouterr().out
    assert "this run took 0.40x that" in out and "would have been faster" not in out
