"""Subtask segmentation: normalise, hysteresis, dwell, boundaries, on arrays."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.label import subtasks as ST

DWELL = 5


def offsets_of(lengths):
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def test_normalise_follows_the_rig_convention_either_way():
    # A parallel gripper that reads 0.04 open and 0.0 closed: closed must map to 1.
    np.testing.assert_allclose(ST.normalise(np.array([0.04, 0.02, 0.0, -0.01]), 0.04, 0.0), [0, 0.5, 1, 1])
    np.testing.assert_allclose(ST.normalise(np.array([0.0, 255.0, 300.0]), 0.0, 255.0), [0, 1, 1])


def test_hysteresis_holds_state_inside_the_band():
    g = np.array([0.0, 0.5, 0.59, 0.6, 0.5, 0.41, 0.4, 0.5, 0.7])
    state = ST.binarise(g, offsets_of([len(g)]), close_threshold=0.6, open_threshold=0.4)
    np.testing.assert_array_equal(state, [0, 0, 0, 1, 1, 1, 0, 0, 1])


def test_hysteresis_does_not_leak_across_episodes():
    # Episode 0 ends closed; episode 1 starts inside the band below the midpoint: it starts open.
    g = np.array([0.0, 1.0, 1.0, 0.45, 0.45, 0.9])
    state = ST.binarise(g, offsets_of([3, 3]))
    np.testing.assert_array_equal(state, [0, 1, 1, 0, 0, 1])


def test_chatter_at_episode_start_takes_the_first_lasting_state():
    state = np.array([1, 0, 1] + [0] * 10 + [1] * 10, np.int8)
    sub, k = ST.boundaries(ST.debounce(state, offsets_of([len(state)]), DWELL), offsets_of([len(state)]))
    assert k.tolist() == [2]
    assert np.flatnonzero(np.diff(sub)).tolist() == [12]  # the boundary at the 0 -> 1 change, step 13


def test_chatter_at_a_switch_puts_the_boundary_where_the_new_state_lasts():
    state = np.array([0] * 10 + [1, 0] + [1] * 10, np.int8)
    off = offsets_of([len(state)])
    sub, k = ST.boundaries(ST.debounce(state, off, DWELL), off)
    assert k.tolist() == [2] and np.flatnonzero(np.diff(sub)).tolist() == [11]  # new subtask from step 12


def test_a_wide_grasp_needs_the_per_episode_rescale():
    # The gripper stops at 0.45 on a wide object: below the close threshold until rescaled.
    g = np.concatenate([np.zeros(20), np.full(20, 0.45), np.zeros(20)])
    off = offsets_of([60])
    assert ST.segment(g, off, rescale=False)[1].tolist() == [1]
    sub, k = ST.segment(g, off, rescale=True)
    assert k.tolist() == [3]
    assert np.flatnonzero(np.diff(sub)).tolist() == [19, 39]


def test_a_spike_does_not_set_the_rescale_range():
    # A two-step spike to 1.0 during a 0.45 grasp: the held range is still 0 .. 0.45.
    g = np.concatenate([np.zeros(20), np.full(20, 0.45), np.zeros(20)])
    g[25:27] = 1.0
    assert ST.held_range(g, offsets_of([60]), min_dwell=5)[1].tolist() == [0.45]
    assert ST.segment(g, offsets_of([60]), min_dwell=5)[1].tolist() == [3]


def test_noise_below_min_swing_is_not_stretched_into_changes():
    rng = np.random.default_rng(0)
    g = np.concatenate([0.5 + rng.uniform(-0.05, 0.05, 50), rng.uniform(0.0, 0.1, 40)])
    sub, k = ST.segment(g, offsets_of([50, 40]), min_swing=0.15)
    assert k.tolist() == [1, 1]
    assert (sub == 0).all()


def test_spans_cover_each_episode_half_open():
    state = np.array([0] * 7 + [1] * 6 + [0] * 5 + [1] * 4, np.int8)
    off = offsets_of([13, 9])
    sub, k = ST.boundaries(state, off)
    ep, kk, start, end = ST.spans(sub, off)
    assert k.tolist() == [2, 2]
    assert list(zip(ep.tolist(), kk.tolist(), start.tolist(), end.tolist(), strict=True)) == [
        (0, 0, 0, 7), (0, 1, 7, 13), (1, 0, 0, 5), (1, 1, 5, 9)]


# ---- properties -----------------------------------------------------------------------------------

@st.composite
def clean_episode(draw):
    """A 0/1 gripper of runs at least 3 * DWELL long, and its boundary steps."""
    runs = draw(st.lists(st.integers(3 * DWELL, 40), min_size=1, max_size=6))
    first = draw(st.integers(0, 1))
    g = np.concatenate([np.full(n, (first + i) % 2, np.float64) for i, n in enumerate(runs)])
    return g, np.cumsum(runs)[:-1].tolist()


@given(episodes=st.lists(clean_episode(), min_size=1, max_size=4), data=st.data())
@settings(max_examples=60, deadline=None)
def test_chatter_shorter_than_the_dwell_moves_no_boundary(episodes, data):
    noisy, lengths = [], []
    for g, cuts in episodes:
        g = g.copy()
        n = len(g)
        edges = [0, *cuts, n]
        # One burst per run: a flip of fewer than DWELL steps, at least DWELL from the run's ends,
        # plus readings inside the hysteresis band, which must change nothing either.
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            length = data.draw(st.integers(1, DWELL - 1))
            at = data.draw(st.integers(a + DWELL, b - DWELL - length))
            g[at:at + length] = 1.0 - g[at:at + length]
            # Not right after the burst, where holding the flipped state would lengthen it, nor right
            # before it: there the per-episode rescale reads the band value as part of the burst (the
            # signal then holds >= 0.5 for burst + 1 steps) and can lengthen it to the dwell.
            band = data.draw(st.sampled_from([p for p in range(a + 1, b) if not at - 1 <= p <= at + length]))
            g[band] = 0.5
        noisy.append(g)
        lengths.append(n)
    off = offsets_of(lengths)
    sub, k = ST.segment(np.concatenate(noisy), off, min_dwell=DWELL)
    for e, (_, cuts) in enumerate(episodes):
        s = sub[off[e]:off[e + 1]]
        assert (np.flatnonzero(np.diff(s)) + 1).tolist() == cuts
        assert k[e] == len(cuts) + 1


@given(signals=st.lists(st.lists(st.floats(0, 1), min_size=1, max_size=40), min_size=1, max_size=5),
       dwell=st.integers(1, 8), rescale=st.booleans())
@settings(max_examples=80, deadline=None)
def test_segmenting_all_episodes_at_once_equals_one_at_a_time(signals, dwell, rescale):
    lengths = [len(s) for s in signals]
    off = offsets_of(lengths)
    sub, k = ST.segment(np.concatenate([np.array(s) for s in signals]), off, min_dwell=dwell, rescale=rescale)
    for e, s in enumerate(signals):
        sub1, k1 = ST.segment(np.array(s), offsets_of([len(s)]), min_dwell=dwell, rescale=rescale)
        np.testing.assert_array_equal(sub[off[e]:off[e + 1]], sub1)
        assert k[e] == k1[0]
        assert sub1[0] == 0 and (np.diff(sub1.astype(int)) >= 0).all() and (np.diff(sub1.astype(int)) <= 1).all()


@given(state=st.lists(st.integers(0, 1), min_size=1, max_size=60), dwell=st.integers(1, 8))
@settings(max_examples=80, deadline=None)
def test_after_debounce_every_inner_run_lasts_the_dwell(state, dwell):
    s = np.array(state, np.int8)
    off = offsets_of([len(s)])
    out = ST.debounce(s, off, dwell)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[-1], out, [-1]]))))
    if len(s) >= dwell and (runs >= dwell).any():
        assert (runs >= dwell).all()
    # Debouncing is idempotent.
    np.testing.assert_array_equal(ST.debounce(out, off, dwell), out)


def test_bad_thresholds_are_rejected():
    with pytest.raises(ValueError, match="open_threshold"):
        ST.binarise(np.zeros(3), offsets_of([3]), close_threshold=0.4, open_threshold=0.6)


def test_a_run_of_exactly_the_dwell_stays_and_one_step_shorter_is_chatter():
    # The rule: a run is kept when it lasts at least min_dwell (run_len >= dwell steps).
    for length, kept in ((DWELL, True), (DWELL - 1, False)):
        state = np.array([0] * 10 + [1] * length + [0] * 10, np.int8)
        off = offsets_of([len(state)])
        assert ST.boundaries(ST.debounce(state, off, DWELL), off)[1].tolist() == [3 if kept else 1]


def test_dwell_steps_converts_seconds_with_each_episodes_rate():
    # 0.25 s: 5 steps at 20 Hz (exactly: no float round-up to 6), 8 at 31.25 Hz, 10 at 40 Hz; an episode
    # with no rate takes the median of the others.
    fps = np.array([20.0, 31.25, 40.0, np.nan])
    assert ST.dwell_steps(0.25, fps).tolist() == [5, 8, 10, 8]
    assert ST.dwell_steps(0.25, np.array([np.nan])).tolist() == [5]  # FALLBACK_FPS
    assert ST.dwell_steps(0.001, np.array([20.0])).tolist() == [1]
    assert ST.dwell_steps(0.14, np.array([50.0])).tolist() == [7]  # 0.14 * 50 = 7.000000000000001 in floats


def test_one_dwell_per_episode_equals_each_episode_alone():
    # The same 8-step glitch: chatter at a dwell of 10 steps (40 Hz), a real change at 5 (20 Hz).
    g = np.concatenate([np.zeros(20), np.ones(8), np.zeros(20)])
    off = offsets_of([48, 48])
    dwell = np.array([10, 5])
    sub, k = ST.segment(np.concatenate([g, g]), off, min_dwell=dwell)
    assert k.tolist() == [1, 3]
    for e, w in enumerate(dwell):
        np.testing.assert_array_equal(sub[off[e]:off[e + 1]], ST.segment(g, offsets_of([48]), min_dwell=int(w))[0])
    lo, hi = ST.held_range(np.concatenate([g, g]), off, dwell)
    assert hi.tolist() == [0.0, 1.0]  # at 10 steps the glitch is not a held level
