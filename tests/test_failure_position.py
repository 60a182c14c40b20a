"""Class shares before / spanning / after a recorded failure_step, on chunks whose classes are built
by hand (carf_data.score.failure_position)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from carf_data.core import schema as S
from carf_data.score import failure_position as fp

H = 16


def _episodes() -> pl.DataFrame:
    return pl.DataFrame({
        S.EPISODE_ID: ["ok", "f1", "f2", "f3"], S.SUCCESS: [True, False, False, False],
        S.FAILURE_MODE: [None, "offset", "slip", "slip"],
        S.FAILURE_STEP: pl.Series([None, 40, 20, None], dtype=pl.Int32)})


def _scores() -> pl.DataFrame:
    """f1 (T = 100, failure at 40): before (s <= 24) progressive, spans (25..39) failure-critical,
    after: 40..69 indeterminate, 70..99 progressive. f2 (T = 60, failure at 20): a false alarm at s = 0,
    the rest of before progressive, spans failure-critical, after indeterminate. f3 has no failure_step
    and "ok" succeeded: neither counts."""
    f1 = ["progressive"] * 25 + ["failure_critical"] * 15 + ["indeterminate"] * 30 + ["progressive"] * 30
    f2 = ["failure_critical"] + ["progressive"] * 4 + ["failure_critical"] * 15 + ["indeterminate"] * 40
    rows = [("ok", np.arange(50), ["success"] * 50), ("f1", np.arange(100), f1), ("f2", np.arange(60), f2),
            ("f3", np.arange(30), ["progressive"] * 30)]
    return pl.concat([pl.DataFrame({S.EPISODE_ID: [e] * len(s), S.START_STEP: pl.Series(s, dtype=pl.Int32),
                                    S.SEGMENT_CLASS: c}) for e, s, c in rows])


def test_positions_split_at_the_chunk_that_contains_the_failure_step():
    s = np.array([0, 24, 25, 39, 40, 41])
    assert fp.positions(s, np.full(6, 40), H).tolist() == [0, 0, 1, 1, 2, 2]
    assert fp.positions(np.array([0, 1]), np.array([0, 0]), 1).tolist() == [2, 2]  # H = 1: no chunk spans before


def test_shares_per_mode_and_position_are_the_constructed_ones():
    t = fp.shares(_scores(), _episodes(), H)
    got = {(r[S.FAILURE_MODE], r[fp.POSITION]): (r["chunks"], r[S.PROGRESSIVE], r[S.FAILURE_CRITICAL],
                                                 r[S.INDETERMINATE]) for r in t.iter_rows(named=True)}
    assert got == {
        ("offset", "before"): (25, 1.0, 0.0, 0.0), ("offset", "spans"): (15, 0.0, 1.0, 0.0),
        ("offset", "after"): (60, 0.5, 0.0, 0.5),
        ("slip", "before"): (5, 0.8, 0.2, 0.0), ("slip", "spans"): (15, 0.0, 1.0, 0.0),
        ("slip", "after"): (40, 0.0, 0.0, 1.0),
        ("all", "before"): (30, pytest.approx(29 / 30), pytest.approx(1 / 30), 0.0),
        ("all", "spans"): (30, 0.0, 1.0, 0.0), ("all", "after"): (100, 0.3, 0.0, 0.7)}
    # Modes sorted, positions in order, the pooled rows last.
    assert t[S.FAILURE_MODE].to_list()[-3:] == ["all"] * 3 and t[fp.POSITION].to_list()[:3] == list(fp.POSITIONS)


def test_summary_holds_the_headline_the_table_and_recall_per_mode():
    d = fp.summary(_scores(), _episodes(), H)
    assert d[fp.HEADLINE] == pytest.approx(0.3) and d["episodes"] == 2 and d["horizon"] == H
    assert d["modes"]["offset"]["after"] == {"chunks": 60, S.PROGRESSIVE: 0.5, S.FAILURE_CRITICAL: 0.0,
                                             S.INDETERMINATE: 0.5}
    # f1's first failure-critical chunk (25) is within H of 40; f2's (0, a false alarm) is 20 steps early.
    assert d["modes"]["offset"]["recall"] == 1.0 and d["modes"]["slip"]["recall"] == 0.0
    assert d["modes"]["all"]["recall"] == 0.5 and d["modes"]["all"]["episodes"] == 2
    assert "0.30" in fp.headline(d) and "2 failed episodes" in fp.headline(d)


def test_nothing_to_measure_without_a_failure_step():
    eps = _episodes().with_columns(pl.lit(None, pl.Int32).alias(S.FAILURE_STEP))
    assert fp.summary(_scores(), eps, H) is None
    assert len(fp.shares(_scores(), eps, H)) == 0
    assert "unmeasured" in fp.headline(None)


def test_a_failure_without_a_mode_is_counted_as_unknown():
    eps = _episodes().with_columns(pl.lit(None, pl.String).alias(S.FAILURE_MODE))
    d = fp.summary(_scores(), eps, H)
    assert set(d["modes"]) == {fp.UNKNOWN_MODE, fp.ALL_MODES} and d[fp.HEADLINE] == pytest.approx(0.3)


def test_markdown_has_the_headline_and_one_row_per_mode_and_position():
    lines = fp.markdown(fp.summary(_scores(), _episodes(), H))
    assert lines[0].startswith("post-failure progressive rate 0.30")
    rows = [x for x in lines if x.startswith("| ") and not x.startswith(("| failure mode", "| ---"))]
    assert len(rows) == 9 and rows[0] == "| offset | before | 25 | 1.00 | 0.00 | 0.00 | 1.00 |"
    assert rows[2] == "|  | after | 60 | 0.50 | 0.00 | 0.50 |  |"
    assert fp.markdown(None) == [fp.headline(None)]
