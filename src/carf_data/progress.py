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

from carf_data.subtasks import episode_ids

# Paper defaults (section IV-A). LabelConfig (carf_data.label) reads them from here.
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

    ``subtask`` is non-decreasing within each episode (as :func:`carf_data.subtasks.boundaries`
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
    eid = episode_ids(offsets)
    k_per_ep = subtask[offsets[1:] - 1] + 1
    # Spans of each (episode, subtask) run, broadcast back to its steps.
    new = np.empty(n, bool)
    new[0] = True
    new[1:] = subtask[1:] != subtask[:-1]
    new[starts] = True
    seg_start = np.flatnonzero(new)
    seg_len = np.diff(np.append(seg_start, n))
    end = np.repeat(seg_start + seg_len, seg_len)  # exclusive end of the step's subtask
    ramp = np.minimum(np.repeat(seg_len, seg_len), t0)
    i = np.arange(n) - (end - ramp)  # index within the ramp; negative before it
    r = np.clip((i + 1) / ramp, 0.0, 1.0)  # r_t = (i + 1) / min(L, t0); 0 before the ramp
    # p = b_{k-1} + (b_k - b_{k-1}) phi(r) = ((k - 1) + phi(r)) / K, eqs. (1)-(2); this form gives
    # exactly 1.0 at the last step.
    p = (subtask + phi_exp(r, beta)) / k_per_ep[eid]
    return p.astype(np.float32)
