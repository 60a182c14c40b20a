"""Chunks, importance, classes, segments, curated, thresholds and detection: exact maths on arrays."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.score import chunks, detection, segments, thresholds


def test_chunk_index_pads_by_repeating_the_last_step():
    seq, start, idx = chunks.chunk_index(np.array([3, 5]), horizon=4)
    assert seq.tolist() == [0, 0, 0, 1, 1, 1, 1, 1]
    assert start.tolist() == [0, 1, 2, 0, 1, 2, 3, 4]
    assert idx[0].tolist() == [0, 1, 2, 2]  # episode 0 has rows 0..2
    assert idx[2].tolist() == [2, 2, 2, 2]
    assert idx[3].tolist() == [3, 4, 5, 6]  # episode 1 has rows 3..7
    assert idx[7].tolist() == [7, 7, 7, 7]


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=6), st.integers(1, 20))
def test_chunk_index_stays_in_its_episode(lengths, horizon):
    seq, start, idx = chunks.chunk_index(np.array(lengths), horizon)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    assert len(seq) == sum(lengths)
    assert (idx[:, 0] == offsets[seq] + start).all()
    assert (idx >= offsets[seq][:, None]).all() and (idx < (offsets + lengths)[seq][:, None]).all()
    assert (np.diff(idx, axis=1) >= 0).all()


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 50), st.integers(2, 20), st.integers(0, 2**31))
def test_importance_is_last_minus_first_exactly(n, h, seed):
    p = np.random.default_rng(seed).normal(size=(n, h)).astype(np.float32)
    g = chunks.importance(p)
    assert np.array_equal(g, p[:, -1] - p[:, 0])  # bitwise: eq. (4)
    np.testing.assert_allclose(g, np.diff(p, axis=1).sum(1), atol=1e-5)  # eq. (5), telescoping


def test_classes_at_the_boundaries_follow_ge_and_le():
    g = np.array([0.2, 0.2000001, 0.1999999, -0.1, -0.1000001, -0.0999999, 0.0], np.float64)
    assert segments.classify(g, 0.2, -0.1).tolist() == [
        S.PROGRESSIVE, S.PROGRESSIVE, S.INDETERMINATE, S.FAILURE_CRITICAL, S.FAILURE_CRITICAL,
        S.INDETERMINATE, S.INDETERMINATE]


def test_success_chunks_are_success_whatever_their_importance():
    codes = segments.classify_codes(np.array([-1.0, 1.0, 0.0]), 0.1, -0.1, success=np.array([True, True, False]))
    assert segments.class_names(codes).tolist() == [S.SUCCESS_CLASS, S.SUCCESS_CLASS, S.INDETERMINATE]


def _scores(classes_per_episode: dict[str, list[str]]) -> pl.DataFrame:
    rows = [(e, t, c, float(i)) for e, cs in classes_per_episode.items() for t, (c, i) in
            enumerate(zip(cs, range(len(cs)), strict=True))]
    e, t, c, g = zip(*rows, strict=True)
    return pl.DataFrame({S.EPISODE_ID: e, S.START_STEP: pl.Series(t, dtype=pl.Int32), S.SEGMENT_CLASS: c,
                         S.IMPORTANCE: pl.Series(g, dtype=pl.Float32)})


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.sampled_from([S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE]), min_size=1,
                         max_size=30), min_size=1, max_size=4))
def test_segments_are_maximal_runs_that_tile_the_episode(per_episode):
    classes = {f"ep{i}": cs for i, cs in enumerate(per_episode)}
    scores = _scores(classes).sample(fraction=1.0, shuffle=True, seed=1)  # any row order
    seg = segments.segments_frame(scores)
    for eid, cs in classes.items():
        mine = seg.filter(pl.col(S.EPISODE_ID) == eid).sort(S.START_STEP)
        s0, s1 = mine[S.START_STEP].to_list(), mine[S.END_STEP].to_list()
        assert s0[0] == 0 and s1[-1] == len(cs) and s0[1:] == s1[:-1]  # tile [0, T), half-open
        labels = mine[S.SEGMENT_CLASS].to_list()
        assert all(a != b for a, b in zip(labels, labels[1:], strict=False))  # maximal: neighbours differ
        for a, b, c, m in zip(s0, s1, labels, mine[S.MEAN_IMPORTANCE].to_list(), strict=True):
            assert set(cs[a:b]) == {c}
            assert m == pytest.approx(np.mean(np.arange(a, b)), rel=1e-6)


def test_curated_keeps_success_progressive_and_failure_critical_only():
    scores = _scores({"ok": [S.SUCCESS_CLASS] * 3, "bad": [S.PROGRESSIVE, S.INDETERMINATE, S.FAILURE_CRITICAL]})
    cur = segments.curated_frame(scores)
    assert S.INDETERMINATE not in cur[S.CLASS].to_list()
    assert cur.filter(pl.col(S.EPISODE_ID) == "bad")[S.START_STEP].to_list() == [0, 2]
    assert cur.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS)[S.IMPORTANCE].null_count() == 3
    assert cur.filter(pl.col(S.EPISODE_ID) == "bad")[S.IMPORTANCE].to_list() == [0.0, 2.0]
    assert cur.columns == S.SCHEMAS[S.CURATED].names


def test_default_thresholds_scale_with_one_over_k():
    for k in (1, 2, 3, 5):
        tau1, tau2 = thresholds.default_thresholds(k)
        assert tau1 == pytest.approx(thresholds.TAU1_SCALE / k)
        assert tau2 == pytest.approx(-thresholds.TAU2_SCALE / k)
    assert thresholds.default_thresholds(4)[0] < thresholds.default_thresholds(2)[0]


def test_k_of_a_task_comes_from_its_successful_episodes():
    eps = pl.DataFrame({S.TASK: ["a"] * 4 + ["b"], S.SUCCESS: [True, True, True, False, True],
                        S.NUM_SUBTASKS: pl.Series([3, 3, 4, 1, 2], dtype=pl.Int16)})
    assert thresholds.task_num_subtasks(eps) == {"a": 3, "b": 2}


def test_a_pair_with_tau2_not_below_tau1_is_a_user_error():
    with pytest.raises(CarfError, match="tau2"):
        thresholds.task_thresholds({"t": 2}, tau1=0.1, tau2=0.2)


def test_detection_counts_the_first_failure_critical_chunk_only():
    # group 0: first alarm at 10, onset 20 -> within H=16; group 1: first alarm at 2, onset 40 -> missed
    # (an early false alarm); group 2: never alarmed -> missed; group 3: alarm 17 steps late -> missed.
    group = np.array([0, 0, 1, 1, 2, 3])
    start = np.array([30, 10, 2, 41, 5, 57])
    fc = np.array([True, True, True, True, False, True])
    hit = detection.detected(group, start, fc, np.array([20, 40, 0, 40]), horizon=16)
    assert hit.tolist() == [True, False, False, False]


def test_default_tau_scale_sits_between_flat_and_in_ramp_chunk_gains():
    """The reason given for c = 0.25 (thresholds.py): with the paper's labels, every H-chunk wholly inside a
    ramp gains 0.39 .. 0.62 of a subtask, every chunk in a flat part gains 0."""
    from carf_data.core.defaults import CHUNK_HORIZON as H
    from carf_data.label import progress

    sub = np.repeat([0, 1], 100)
    p = progress.progress_labels(sub, np.array([0, 200])).astype(np.float64) * 2  # K = 2: in subtasks
    _, _, idx = chunks.chunk_index(np.array([200]), H)
    g = chunks.importance(p[idx])
    ramp = g[100 - progress.T0:100 - H + 1]  # chunks whose steps all lie in the first ramp
    assert ramp.min() == pytest.approx(0.3903, abs=1e-4) and ramp.max() == pytest.approx(0.6225, abs=1e-4)
    assert ramp.min() > thresholds.TAU1_SCALE
    assert np.all(g[:100 - progress.T0 - H + 1] == 0)  # chunks wholly in the flat start
