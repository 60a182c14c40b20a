"""Progress labels for successful episodes: equations (1)-(3) of the paper, vectorised over steps.

Subtask k (1-based) of an episode with K subtasks spans the progress interval [b_{k-1}, b_k],

    b_k = k / K                                                        (1)

Steps before the last t0 steps of the subtask hold b_{k-1}; over the last t0 steps

    p_t = b_{k-1} + (b_k - b_{k-1}) * phi(r_t)                         (2)
    phi(r) = (exp(beta r) - 1) / (exp(beta) - 1),  beta > 0             (3)

with r_t in [0, 1] the position within those t0 steps. Choices where the paper is silent:

- r_t = (i + 1) / t0 for the i-th ramp step (i = 0 .. t0-1): every ramp step rises, the last step of
  a subtask is exactly b_k (so the last step of the episode is exactly 1), and every step before the
  ramp is exactly b_{k-1}. (r = i / (t0 - 1) would repeat b_{k-1} at the first ramp step.)
- A subtask shorter than t0 steps ramps over its whole length (r_t = (i + 1) / L): the label is then
  continuous across the boundary instead of jumping into the middle of a ramp.
"""

from __future__ import annotations

import numpy as np

# Paper defaults (section IV-A). LabelConfig (carf_data.label.stage) reads them from here.
BETA = 1.0
T0 = 30


def phi_exp(r: np.ndarray, beta: float = BETA) -> np.ndarray:
    """phi(r) = (exp(beta r) - 1) / (exp(beta) - 1), eq. (3); expm1 keeps small beta accurate and
    makes phi(1) exactly 1."""
    if not beta > 0:
        raise ValueError(f"beta must be > 0 (got {beta})")
    return np.expm1(beta * np.asarray(r, np.float64)) / np.expm1(beta)


def progress_labels(subtask: np.ndarray, offsets: np.ndarray, beta: float = BETA, t0: int = T0) -> np.ndarray:
    """Progress (float32, in [0, 1]) of every step from its 0-based subtask index.

    ``subtask`` is non-decreasing within each episode (as :func:`carf_data.label.subtasks.boundaries`
    returns it); K of an episode = its last subtask + 1.
    """
    if t0 < 1:
        raise ValueError(f"t0 must be >= 1 (got {t0})")
    subtask = np.asarray(subtask, np.int64)
    offsets = np.asarray(offsets, np.int64)
    n = len(subtask)
    if n == 0:
        return np.zeros(0, np.float32)
    starts = offsets[:-1]
    k_per_ep = subtask[offsets[1:] - 1] + 1
    # One segment per (episode, subtask) run.
    new = np.empty(n, bool)
    new[0] = True
    np.not_equal(subtask[1:], subtask[:-1], out=new[1:])
    new[starts] = True
    seg_start = np.flatnonzero(new)
    seg_len = np.diff(np.append(seg_start, n))
    seg_k = subtask[seg_start]
    seg_K = np.repeat(k_per_ep, np.diff(np.searchsorted(seg_start, offsets)))
    # Before the ramp: p = b_{k-1} = (k - 1) / K, eq. (1) (subtask is 0-based, so k - 1 = subtask).
    p = np.repeat((seg_k / seg_K).astype(np.float32), seg_len)
    # The ramp: the last min(L, t0) steps of each segment (only these need phi).
    ramp = np.minimum(seg_len, t0)
    ramp_first = np.cumsum(ramp) - ramp  # where each segment's ramp starts in the ramp arrays
    i = np.arange(int(ramp.sum())) - np.repeat(ramp_first, ramp)  # index within the ramp
    at = np.repeat(seg_start + seg_len - ramp, ramp) + i
    r = (i + 1) / np.repeat(ramp, ramp)  # r_t = (i + 1) / min(L, t0): exactly 1 at the last step
    # p = b_{k-1} + (b_k - b_{k-1}) phi(r) = ((k - 1) + phi(r)) / K, eqs. (1)-(2); this form gives
    # exactly 1.0 at the last step.
    p[at] = ((np.repeat(seg_k, ramp) + phi_exp(r, beta)) / np.repeat(seg_K, ramp)).astype(np.float32)
    return p
