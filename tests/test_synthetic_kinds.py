"""Synthetic failures beyond flips (carf_data.label.synthetic_kinds): each kind changes what it claims to
change, nothing else, and resets progress to 0 from its first perturbed step."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.label import progress as P
from carf_data.label import synthetic as SY
from carf_data.label import synthetic_kinds as SK

OPEN, CLOSED = -1.0, 1.0
OBJ = 2  # the object's x, y, z sit at state[2:5]


def arrays(lengths, seed=0):
    """Actions (dx, dy, dz, gripper command), a state [ee x, ee y, obj x, obj y, obj z], labels."""
    rng = np.random.default_rng(seed)
    off = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    step = np.arange(off[-1]) - np.repeat(off[:-1], lengths)
    sub = (step >= np.repeat(np.asarray(lengths) // 2, lengths)).astype(np.int64)
    action = rng.normal(size=(off[-1], 4)).astype(np.float32)
    action[:, -1] = np.where(sub == 1, CLOSED, OPEN)
    state = rng.normal(size=(off[-1], 5)).astype(np.float32)
    return action, state, P.progress_labels(sub, off, t0=10), off


def make(kind, lengths, variants=2, width=8, seed=0, **kw):
    action, state, prog, off = arrays(lengths)
    keys = np.array([SY.episode_key(f"ep{i}") for i in range(len(lengths))], np.uint64)
    out = SK.make_kind(kind, action, prog, off, keys, action_index=-1, variants=variants, width=width, seed=seed,
                       state=state, objects=(OBJ,), **kw)
    return out, (action, state, prog, off)


def _progress_reset(out, prog, variants):
    """Per variant: the source label before the first perturbed step, 0 from it on (source labels if none)."""
    pair = out.episode * variants + out.variant
    for p in np.unique(pair):
        m = pair == p
        pert = out.perturbed[m]
        first = out.step[m][pert].min() if pert.any() else np.inf
        before = out.step[m] < first
        np.testing.assert_array_equal(out.progress[m][before], prog[out.row[m]][before])
        assert (out.progress[m][~before] == 0).all()


ACTION_KINDS = (SK.ACTION_OFFSET, SK.TIME_SHIFT, SK.REPLAY)


@pytest.mark.parametrize("kind", ACTION_KINDS)
@given(lengths=st.lists(st.integers(4, 80), min_size=2, max_size=4), width=st.integers(1, 20),
       seed=st.integers(0, 2**63))
@settings(max_examples=25, deadline=None)
def test_action_kinds_change_only_the_motion_inside_their_window_and_reset_progress(kind, lengths, width, seed):
    out, (action, state, prog, off) = make(kind, lengths, width=width, seed=seed)
    assert out.state is None  # the state is the source's
    np.testing.assert_array_equal(out.row, off[out.episode] + out.step)
    src = action[out.row]
    if kind == SK.ACTION_OFFSET:  # an offset leaves the gripper command; shifts and replays carry it along
        np.testing.assert_array_equal(out.action[:, -1], src[:, -1])
    changed = (out.action != src).any(1)
    assert not (out.perturbed & ~changed).any()  # every perturbed step did change
    # Changes sit in one window of `width` steps per variant.
    pair = out.episode * 2 + out.variant
    for p in np.unique(pair):
        steps = out.step[(pair == p) & changed]
        if len(steps):
            assert steps.max() - steps.min() < width
    # A step counts as perturbed iff it moved by more than MIN_CHANGE sigma in some dimension.
    sigma = action.std(0)
    big = (np.abs(out.action - src) / np.where(sigma > 1e-6, sigma, 1) > SK.MIN_CHANGE).any(1)
    np.testing.assert_array_equal(out.perturbed, changed & big)
    _progress_reset(out, prog, 2)


def test_action_offset_moves_every_window_step_by_one_constant_vector():
    out, (action, *_rest) = make(SK.ACTION_OFFSET, [50, 60], width=10)
    pair = out.episode * 2 + out.variant
    sigma = action[:, :3].std(0)
    for p in np.unique(pair):
        m = (pair == p) & (out.action != action[out.row]).any(1)
        delta = out.action[m, :3] - action[out.row[m], :3]
        assert m.sum() == 10 and np.allclose(delta, delta[0], atol=1e-5)
        assert np.linalg.norm(delta[0] / sigma) == pytest.approx(SK.OFFSET_SCALE, rel=1e-4)


def test_time_shift_replays_the_episode_own_actions_from_another_time():
    out, (action, _s, _p, off) = make(SK.TIME_SHIFT, [120, 130], width=10)
    for i in np.flatnonzero((out.action != action[out.row]).any(1)):
        e = out.episode[i]
        own = action[off[e]:off[e + 1]]
        (src,) = np.flatnonzero((own == out.action[i]).all(1))  # random actions: exactly one match
        # |dt| in [SHIFT_MIN, SHIFT_MAX], unless clipped to the episode's first or last step.
        assert SK.SHIFT_MIN <= abs(src - out.step[i]) <= SK.SHIFT_MAX or src in (0, len(own) - 1)


def test_replay_takes_another_episode_actions_at_the_same_step():
    out, (action, _s, _p, off) = make(SK.REPLAY, [70, 80, 90], width=12)
    moved = np.flatnonzero((out.action != action[out.row]).any(1))
    assert len(moved)
    for i in moved:
        e = out.episode[i]
        others = [o for o in range(3) if o != e]
        assert any((action[off[o] + min(out.step[i], off[o + 1] - off[o] - 1)] == out.action[i]).all() for o in others)


def test_object_offset_moves_one_object_horizontally_from_the_onset_to_the_end():
    out, (action, state, prog, off) = make(SK.OBJECT_OFFSET, [60, 70], variants=3)
    np.testing.assert_array_equal(out.action, action[out.row])  # the motion is the source's
    moved = state[out.row[out.perturbed]]
    assert out.state.shape == moved.shape
    d = out.state - moved
    assert (d[:, [0, 1, 4]] == 0).all()  # ee and the object's z untouched
    assert (np.hypot(d[:, 2], d[:, 3]) > 0).all()
    spread = np.sqrt(state[:, OBJ:OBJ + 2].var(0).mean())
    pair = out.episode * 3 + out.variant
    for p in np.unique(pair):
        m = pair == p
        pert = out.perturbed[m]
        first = out.step[m][pert].min()
        assert pert[out.step[m] >= first].all() and not pert[out.step[m] < first].any()  # onset .. episode end
        dd = d[pair[out.perturbed] == p]
        assert np.allclose(dd, dd[0], atol=1e-5)  # one shift per variant
        assert SK.OBJECT_MIN * spread - 1e-4 <= np.hypot(*dd[0, 2:4]) <= SK.OBJECT_MAX * spread + 1e-4
    _progress_reset(out, prog, 3)


def test_object_shift_sets_the_range_of_the_objects_move():
    """`carf label --object-shift MIN,MAX`: every variant's shift lies in [MIN, MAX] spreads, and a smaller
    range moves the objects less than the default one, from the same draws."""
    out, (_, state, _, _) = make(SK.OBJECT_OFFSET, [60, 70, 50], variants=8, object_shift=(0.25, 0.5))
    default, _ = make(SK.OBJECT_OFFSET, [60, 70, 50], variants=8)
    spread = np.sqrt(state[:, OBJ:OBJ + 2].var(0).mean())

    def shift(o):
        d = o.state - state[o.row[o.perturbed]]
        return np.hypot(d[:, 2], d[:, 3]) / spread

    near, far = shift(out), shift(default)
    assert near.min() >= 0.25 - 1e-4 and near.max() <= 0.5 + 1e-4
    assert far.min() >= SK.OBJECT_MIN - 1e-4 and near.max() < far.min()


def test_kinds_are_reproducible_and_differ_by_seed():
    a, _ = make(SK.REPLAY, [40, 50], seed=3)
    b, _ = make(SK.REPLAY, [40, 50], seed=3)
    c, _ = make(SK.REPLAY, [40, 50], seed=4)
    np.testing.assert_array_equal(a.action, b.action)
    assert not np.array_equal(a.perturbed, c.perturbed) or not np.array_equal(a.action, c.action)


def test_parse_kinds():
    assert SK.parse_kinds("flip, object_offset,flip") == ("flip", "object_offset")
    with pytest.raises(ValueError, match="unknown"):
        SK.parse_kinds("flip,teleport")
