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
    ``index[i, j]`` the row of step min(start_i + j, T_s - 1) in the concatenated arrays. All three are
    int32 while the rows fit in it, else int64.
    """
    lengths = np.asarray(lengths, np.int64)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if lengths.size and lengths.min() < 1:
        raise ValueError("every sequence needs at least one step")
    n = int(lengths.sum())
    # int32 while the rows fit: the (N, H) index is the stage's largest array (H x 4 bytes per chunk, not x 8).
    dt = np.int32 if n < np.iinfo(np.int32).max else np.int64
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(dt)
    seq = np.repeat(np.arange(len(lengths), dtype=dt), lengths)
    start = np.arange(n, dtype=dt) - offsets[seq]
    # t + j clamped to T - 1: edge padding (see the module docstring).
    index = np.minimum(start[:, None] + np.arange(horizon, dtype=dt)[None, :], (lengths.astype(dt) - 1)[seq][:, None])
    index += offsets[seq][:, None]
    return seq, start, index


def sequence_rows(lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of sequences stored back to back: ``(offset, last)``, the first and the last row of the row's
    sequence. Chunk i starts at row i, and its step j is row min(i + j, last[i]): ``chunk_index`` without
    the (N, H) array."""
    lengths = np.asarray(lengths, np.int64)
    if lengths.size and lengths.min() < 1:
        raise ValueError("every sequence needs at least one step")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return np.repeat(starts, lengths), np.repeat(starts + lengths - 1, lengths)


def importance(progress: np.ndarray) -> np.ndarray:
    """g(x_{t:t+H-1}) = p_{t+H-1} - p_t (paper eq. 4) for each row of an (N, H) array of progress values.

    Equals the telescoping sum of the H - 1 one-step increments (eq. 5): the progress the chunk makes.
    """
    progress = np.asarray(progress)
    return progress[:, -1] - progress[:, 0]
