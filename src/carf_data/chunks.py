"""Action chunks: which steps make up the chunk that starts at step t, and the chunk's importance.

Every step t of an episode of T steps starts a chunk of H actions a_t .. a_{t+H-1}, so chunk starts
tile the episode and a run of chunk starts is a run of steps (segments are step spans).

Padding at the episode end (a choice the paper leaves open): step indices past the last step are
clamped to T - 1, i.e. the last action and the last progress label are repeated. The robot holds its
final command; the progress target holds its final value, so a padded tail adds no progress of its own
and the importance of a late chunk is the progress made by its real steps only.
"""

from __future__ import annotations

import numpy as np


def chunk_index(lengths: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chunks of sequences stored back to back (sequence s occupies rows offsets[s] .. offsets[s]+T_s-1).

    Returns ``(seq, start, index)``, one entry per chunk (one chunk per step):
    ``seq[i]`` the sequence of chunk i, ``start[i]`` its start step within that sequence, and
    ``index[i, j]`` the row of step min(start_i + j, T_s - 1) in the concatenated arrays.
    """
    lengths = np.asarray(lengths, np.int64)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if lengths.size and lengths.min() < 1:
        raise ValueError("every sequence needs at least one step")
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    n = int(lengths.sum())
    seq = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    start = np.arange(n, dtype=np.int64) - offsets[seq]
    # t + j clamped to T - 1: edge padding (see the module docstring).
    local = np.minimum(start[:, None] + np.arange(horizon, dtype=np.int64)[None, :], (lengths[seq] - 1)[:, None])
    return seq, start, local + offsets[seq][:, None]


def importance(progress: np.ndarray) -> np.ndarray:
    """g(x_{t:t+H-1}) = p_{t+H-1} - p_t (paper eq. 4) for each row of an (N, H) array of progress values.

    Equals the telescoping sum of the H - 1 one-step increments (eq. 5): the progress the chunk makes.
    """
    progress = np.asarray(progress)
    return progress[:, -1] - progress[:, 0]
