"""Progress labels, equations (1)-(3), against a closed form written step by step from the paper."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from carf_data.label import progress as P


def reference(lengths: list[int], beta: float, t0: int) -> list[float]:
    """One episode, straight from the paper: b_k = k/K; b_{k-1} before the last t0 steps of subtask k;
    then b_{k-1} + (b_k - b_{k-1}) phi(r), r = (i + 1) / min(L, t0) (the documented choice)."""
    K = len(lengths)
    out = []
    for k, L in enumerate(lengths, start=1):
        lo, hi = (k - 1) / K, k / K
        ramp = min(L, t0)
        for j in range(L):
            i = j - (L - ramp)
            if i < 0:
                out.append(lo)
            else:
                r = (i + 1) / ramp
                out.append(lo + (hi - lo) * (math.exp(beta * r) - 1) / (math.exp(beta) - 1))
    return out


def subtask_array(lengths):
    return np.repeat(np.arange(len(lengths)), lengths)


def offsets_of(lengths):
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)


def test_paper_defaults_on_a_two_subtask_episode():
    p = P.progress_labels(subtask_array([40, 40]), offsets_of([80]))
    assert P.BETA == 1.0 and P.T0 == 30
    assert (p[:10] == 0).all() and (p[40:50] == np.float32(0.5)).all()
    assert p[39] == np.float32(0.5) and p[79] == np.float32(1.0)
    phi = (math.e ** (1 / 30) - 1) / (math.e - 1)
    assert p[10] == pytest.approx(0.5 * phi, abs=1e-7)
    assert p[50] == pytest.approx(0.5 + 0.5 * phi, abs=1e-7)


def test_phi_endpoints_and_beta_check():
    np.testing.assert_array_equal(P.phi_exp(np.array([0.0, 1.0]), 2.5), [0.0, 1.0])
    with pytest.raises(ValueError, match="beta"):
        P.phi_exp(np.array([0.5]), 0.0)


def test_short_subtask_ramps_over_its_whole_length():
    p = P.progress_labels(subtask_array([4, 50]), offsets_of([54]), beta=1.0, t0=30)
    np.testing.assert_allclose(p[:4], reference([4, 50], 1.0, 30)[:4], atol=1e-7)
    assert p[0] > 0 and p[3] == np.float32(0.5)


episode = st.lists(st.integers(1, 70), min_size=1, max_size=5)


@given(episodes=st.lists(episode, min_size=1, max_size=4), beta=st.floats(0.05, 8.0), t0=st.integers(1, 45))
@settings(max_examples=120, deadline=None)
def test_labels_match_the_closed_form_and_its_properties(episodes, beta, t0):
    lengths = [sum(e) for e in episodes]
    sub = np.concatenate([subtask_array(e) for e in episodes])
    off = offsets_of(lengths)
    p = P.progress_labels(sub, off, beta=beta, t0=t0)
    assert p.dtype == np.float32
    for e, subs in enumerate(episodes):
        q = p[off[e]:off[e + 1]].astype(np.float64)
        np.testing.assert_allclose(q, reference(subs, beta, t0), rtol=0, atol=1e-6)
        assert ((q >= 0) & (q <= 1)).all()
        assert (np.diff(q) >= 0).all()
        assert q[-1] == 1.0  # exactly
        K, start = len(subs), 0
        for k, L in enumerate(subs):
            ramp_start = start + L - min(L, t0)
            # Before the ramp: exactly b_{k-1} (as float32), so nothing changes outside ramps.
            assert (p[off[e] + start:off[e] + ramp_start] == np.float32(k / K)).all()
            assert p[off[e] + start + L - 1] == np.float32((k + 1) / K)
            start += L


def test_t0_must_be_positive():
    with pytest.raises(ValueError, match="t0"):
        P.progress_labels(np.zeros(3, int), offsets_of([3]), t0=0)
