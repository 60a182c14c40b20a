"""Synthetic failures ("random state"): flipped gripper and command, progress 0 from the first flip."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.label import progress as P
from carf_data.label import synthetic as SY

OPEN, CLOSED = -1.0, 1.0  # a rig whose gripper command is -1 open / +1 close


def episodes_arrays(lengths, seed=0, dim=4):
    """Gripper 0/1 with one close half-way, actions with the command at the last dim, and labels."""
    rng = np.random.default_rng(seed)
    off = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    step = np.arange(off[-1]) - np.repeat(off[:-1], lengths)
    half = np.repeat(np.asarray(lengths) // 2, lengths)
    sub = (step >= half).astype(np.int64)
    g = sub.astype(np.float32)
    action = rng.normal(size=(off[-1], dim)).astype(np.float32)
    action[:, -1] = np.where(sub == 1, CLOSED, OPEN)
    return g, action, P.progress_labels(sub, off, t0=10), off


def make(lengths, names=None, **kw):
    g, action, prog, off = episodes_arrays(lengths)
    names = names or [f"ep{i}" for i in range(len(lengths))]
    keys = np.array([SY.episode_key(n) for n in names], np.uint64)
    out = SY.make_synthetic(g, action, prog, off, keys, action_index=-1, action_open=OPEN, action_closed=CLOSED, **kw)
    return out, (g, action, prog, off)


@given(lengths=st.lists(st.integers(2, 60), min_size=1, max_size=4), variants=st.integers(1, 4),
       perturbations=st.integers(1, 4), width=st.integers(1, 15), seed=st.integers(0, 2**63))
@settings(max_examples=80, deadline=None)
def test_variants_flip_exactly_the_perturbed_steps_and_zero_progress_after(lengths, variants, perturbations,
                                                                           width, seed):
    out, (g, action, prog, off) = make(lengths, variants=variants, perturbations=perturbations, width=width, seed=seed)
    assert len(out.row) == variants * sum(lengths)
    np.testing.assert_array_equal(out.row, off[out.episode] + out.step)
    src_g, src_a = g[out.row], action[out.row]
    pert = out.perturbed
    np.testing.assert_array_equal(out.gripper, np.where(pert, 1 - src_g, src_g))
    np.testing.assert_array_equal(out.action[:, :-1], src_a[:, :-1])
    np.testing.assert_array_equal(out.action[:, -1], np.where(pert, OPEN + CLOSED - src_a[:, -1], src_a[:, -1]))
    pair = out.episode * variants + out.variant
    for p in np.unique(pair):
        m = pair == p
        steps, pp = out.step[m], pert[m]
        assert pp.any()
        first = steps[pp].min()
        n = len(steps)
        # At least one whole window (cut at the end), at most `perturbations` of them.
        assert pp.sum() >= min(width, n - first) and pp.sum() <= perturbations * width
        before = steps < first
        np.testing.assert_array_equal(out.progress[m][before], prog[out.row[m]][before])
        assert (out.progress[m][~before] == 0).all()


def test_reproducible_by_seed_and_independent_of_other_episodes():
    a, _ = make([50, 40], names=["a", "b"], variants=3, seed=7)
    b, _ = make([50, 40], names=["a", "b"], variants=3, seed=7)
    c, _ = make([50, 40], names=["a", "b"], variants=3, seed=8)
    np.testing.assert_array_equal(a.perturbed, b.perturbed)
    np.testing.assert_array_equal(a.action, b.action)
    assert not np.array_equal(a.perturbed, c.perturbed)
    # Episode "b" alone gets the same variants as next to "a".
    alone, _ = make([40], names=["b"], variants=3, seed=7)
    np.testing.assert_array_equal(alone.perturbed, a.perturbed[a.episode == 1])


def test_starts_are_spread_over_the_episode():
    starts = SY.perturbation_starts(np.arange(200, dtype=np.uint64), np.full(200, 100), 5, 3, seed=0)
    assert starts.min() >= 0 and starts.max() <= 99
    hist = np.bincount(starts.ravel() // 10, minlength=10)
    assert hist.min() > 0.6 * hist.mean()  # 3000 draws over 10 bins: roughly uniform


def test_no_variants_gives_no_rows():
    out, _ = make([30], variants=0)
    assert len(out.row) == 0 and out.action.shape == (0, 4)
