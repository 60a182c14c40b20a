"""Subtask segmentation from the gripper signal (section III-A of the paper, made robust).

The paper splits an episode "based on change in the gripper state". A real gripper signal is not a
clean 0/1 step: it ramps while closing, stops half-way on a grasped object, and chatters near the
switching point. So, per episode and vectorised over all steps of all episodes at once:

1. **normalise** to 0 (open) .. 1 (closed) with the mapping's convention (``carf ingest`` already
   stores ``steps.gripper`` this way), then optionally **rescale** each episode to the range of levels
   it held for at least ``min_dwell`` steps, so a gripper that stops at 0.4 on a wide object still
   reads as "closed" and a one-step spike does not set the range;
2. **binarise with hysteresis**: closed once the signal reaches ``close_threshold``, open once it
   falls to ``open_threshold``, unchanged in between;
3. **debounce**: a run of one state shorter than ``min_dwell`` steps is chatter and takes the state of
   the last run that lasted (or of the first one that does, at the start of an episode);
4. **boundaries** at the remaining state changes; K = boundaries + 1.

The dwell is a duration (``MIN_DWELL_S`` seconds): ``dwell_steps`` turns it into steps per episode
with the episode's own step rate, so the same chatter is removed whichever topic clocks the steps.
The rule: a run is kept when it lasts **at least** the dwell (``run_len >= dwell_steps``, i.e.
``run_len / fps >= min_dwell`` up to float rounding); a run one step shorter is chatter.

Every function takes flat arrays over the concatenation of episodes plus ``offsets`` (int64, length
E + 1, ``offsets[e]:offsets[e+1]`` are the steps of episode e, every episode non-empty). ``min_dwell``
is a number of steps, one for all episodes or an int array with one per episode.
"""

from __future__ import annotations

import numpy as np

# Defaults live in LabelConfig (carf_data.label.stage); these are the same values for direct array callers.
CLOSE_THRESHOLD = 0.6
OPEN_THRESHOLD = 0.4
MIN_DWELL_S = 0.25  # seconds: 5 steps at 20 Hz; a real grasp holds far longer, a double-click does not
MIN_DWELL = 5  # MIN_DWELL_S at FALLBACK_FPS, for array callers that count in steps
MIN_SWING = 0.15
FALLBACK_FPS = 20.0  # the step rate of an episode that records none (a single step): robosuite's control rate


def dwell_steps(min_dwell_s: float, fps: np.ndarray) -> np.ndarray:
    """The dwell in steps for each episode: ceil(min_dwell_s * fps), at least 1.

    ``fps`` is each episode's step rate (NaN where unknown: the median of the others, else
    FALLBACK_FPS). A run of n steps at fps lasts n / fps seconds, so keeping runs with n >= this
    keeps exactly those that last at least ``min_dwell_s`` (the 1e-9 absorbs float round-up: 0.14 s * 50 Hz
    is 7.000000000000001 in floating point, which must stay 7 steps)."""
    fps = np.asarray(fps, np.float64)
    known = np.isfinite(fps) & (fps > 0)
    fill = float(np.median(fps[known])) if known.any() else FALLBACK_FPS
    rate = np.where(known, fps, fill)
    return np.maximum(1, np.ceil(min_dwell_s * rate - 1e-9)).astype(np.int64)


def _dwell_of(min_dwell: int | np.ndarray, n_episodes: int) -> np.ndarray:
    d = np.asarray(min_dwell, np.int64)
    return np.full(n_episodes, int(d)) if d.ndim == 0 else d


def normalise(raw: np.ndarray, open_value: float, closed_value: float) -> np.ndarray:
    """Map a raw gripper reading to 0 (open) .. 1 (closed).

    g = clip((raw - open) / (closed - open), 0, 1); works whichever of open/closed is larger.
    """
    if open_value == closed_value:
        raise ValueError("gripper open and closed values must differ")
    g = (np.asarray(raw, np.float64) - open_value) / (closed_value - open_value)
    return np.clip(g, 0.0, 1.0)


def _floats(g: np.ndarray) -> np.ndarray:
    """float32 stays float32 (half the memory traffic over 10 M steps); anything else becomes float64."""
    g = np.asarray(g)
    return g if g.dtype in (np.float32, np.float64) else g.astype(np.float64)


def episode_ids(offsets: np.ndarray) -> np.ndarray:
    """The episode index of every step (int64, length offsets[-1])."""
    offsets = np.asarray(offsets, np.int64)
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))


def held_range(g: np.ndarray, offsets: np.ndarray,
               min_dwell: int | np.ndarray = MIN_DWELL) -> tuple[np.ndarray, np.ndarray]:
    """Per episode, the lowest and highest level the signal *held* for ``min_dwell`` steps.

    hi_e = max_t min(g[t : t + dwell]) and lo_e = min_t max(g[t : t + dwell]) over windows inside
    episode e: a chatter spike shorter than the dwell cannot set the range (a plain max would). An
    episode shorter than the dwell falls back to its plain min and max. With one dwell per episode,
    the episodes are processed in groups of equal dwell (a loop over distinct step rates, not episodes).
    """
    offsets = np.asarray(offsets, np.int64)
    dwell = _dwell_of(min_dwell, len(offsets) - 1)
    values = np.unique(dwell)
    if len(values) <= 1:
        return _held_range(g, offsets, int(values[0]) if len(values) else MIN_DWELL)
    g = _floats(g)
    lo, hi = np.empty(len(dwell), g.dtype), np.empty(len(dwell), g.dtype)
    lengths = np.diff(offsets)
    step_ep = episode_ids(offsets)
    for w in values:
        eps = np.flatnonzero(dwell == w)
        sub = np.concatenate([[0], np.cumsum(lengths[eps])])
        lo[eps], hi[eps] = _held_range(g[np.isin(step_ep, eps)], sub, int(w))
    return lo, hi


def _held_range(g: np.ndarray, offsets: np.ndarray, min_dwell: int) -> tuple[np.ndarray, np.ndarray]:
    g = _floats(g)
    n = len(g)
    offsets = np.asarray(offsets, np.int64)
    starts = offsets[:-1]
    plain_lo, plain_hi = np.minimum.reduceat(g, starts), np.maximum.reduceat(g, starts)
    w = int(min_dwell)
    if w <= 1 or n < w:
        return plain_lo, plain_hi
    m = n - w + 1  # windows g[t : t + w], t < m
    wmin, wmax = g[:m].copy(), g[:m].copy()
    for i in range(1, w):  # a loop over the dwell, not over steps
        np.minimum(wmin, g[i:m + i], out=wmin)
        np.maximum(wmax, g[i:m + i], out=wmax)
    wmin, wmax = np.append(wmin, np.full(w - 1, -np.inf, g.dtype)), np.append(wmax, np.full(w - 1, np.inf, g.dtype))
    # Windows that run past their episode's end start in its last w - 1 steps: void them.
    ends = offsets[1:]
    cross = (ends[:, None] - np.arange(1, w)[None, :]).ravel()
    cross = cross[cross >= np.repeat(starts, w - 1)]
    wmin[cross], wmax[cross] = -np.inf, np.inf
    hi, lo = np.maximum.reduceat(wmin, starts), np.minimum.reduceat(wmax, starts)
    short = np.isinf(hi)
    return np.where(short, plain_lo, lo), np.where(short, plain_hi, hi)


def rescale_per_episode(g: np.ndarray, offsets: np.ndarray, min_swing: float = MIN_SWING,
                        min_dwell: int | np.ndarray = MIN_DWELL) -> np.ndarray:
    """Stretch each episode's signal to its held range: (g - lo_e) / (hi_e - lo_e) (see held_range).

    An episode whose held range hi_e - lo_e is below ``min_swing`` has no gripper motion to speak of
    (noise on a wiping task): it is set to a constant, closed if its mean is >= 0.5, so noise can
    never be stretched into state changes.
    """
    g = _floats(g)
    offsets = np.asarray(offsets, np.int64)
    starts, lengths = offsets[:-1], np.diff(offsets)
    lo, hi = held_range(g, offsets, min_dwell)
    swing = hi - lo
    moving = swing >= min_swing
    # A still episode maps to 0 - 0 + (closed ? 1 : 0): scale 0, offset = its constant state.
    mean = np.add.reduceat(g.astype(np.float64), starts) / lengths
    scale = np.where(moving, 1.0 / np.where(moving, swing, 1.0), 0.0).astype(g.dtype)
    shift = np.where(moving, -lo * scale, (mean >= 0.5)).astype(g.dtype)
    out = g * np.repeat(scale, lengths)
    out += np.repeat(shift, lengths)
    return out


def binarise(g: np.ndarray, offsets: np.ndarray, close_threshold: float = CLOSE_THRESHOLD,
             open_threshold: float = OPEN_THRESHOLD) -> np.ndarray:
    """Hysteresis: 1 (closed) once g >= close_threshold, 0 (open) once g <= open_threshold.

    In the band between the thresholds the previous state holds. Vectorised as a forward fill of the
    last step that was outside the band (never across an episode start); an episode that starts in
    the band starts closed if g >= the band's midpoint.
    """
    if not open_threshold < close_threshold:
        raise ValueError(f"open_threshold ({open_threshold}) must be below close_threshold ({close_threshold})")
    g = _floats(g)
    n = len(g)
    starts = np.asarray(offsets[:-1], np.int64)
    state = np.full(n, -1, np.int8)  # -1: inside the band, undecided
    state[g >= close_threshold] = 1
    state[g <= open_threshold] = 0
    first = state[starts]
    mid = 0.5 * (open_threshold + close_threshold)
    state[starts] = np.where(first >= 0, first, (g[starts] >= mid).astype(np.int8))
    # Forward fill: index of the last decided step at or before each step. Episode starts are always
    # decided, so the fill never reaches into the previous episode.
    idx = np.where(state >= 0, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)
    return state[idx]


def debounce(state: np.ndarray, offsets: np.ndarray, min_dwell: int | np.ndarray = MIN_DWELL) -> np.ndarray:
    """Remove runs shorter than ``min_dwell`` steps (chatter); a run of exactly ``min_dwell`` steps stays.

    A run is a maximal stretch of one state within an episode. Each short run takes the state of the
    last long run before it in its episode, or, before the episode's first long run, of that run. An
    episode with no run of ``min_dwell`` steps (shorter than the dwell and not constant) keeps its
    first run's state throughout. Chatter inside a run thus leaves the boundaries where they were;
    chatter at a switch puts the boundary where the new state starts to last.
    """
    state = np.asarray(state, np.int8)
    n = len(state)
    if n == 0:
        return state.copy()
    starts = np.asarray(offsets[:-1], np.int64)
    new_run = np.empty(n, bool)
    new_run[0] = True
    new_run[1:] = state[1:] != state[:-1]
    new_run[starts] = True
    run_start = np.flatnonzero(new_run)
    run_len = np.diff(np.append(run_start, n))
    num_runs = len(run_start)
    run_ep = episode_ids(offsets)[run_start]
    first_run = np.searchsorted(run_start, starts)  # index of each episode's first run
    long = run_len >= _dwell_of(min_dwell, len(starts))[run_ep]
    has_long = np.bincount(run_ep, weights=long, minlength=len(starts)) > 0
    long[first_run[~has_long]] = True
    ridx = np.arange(num_runs)
    last_long = np.maximum.accumulate(np.where(long, ridx, -1))
    next_long = np.minimum.accumulate(np.where(long, ridx, num_runs)[::-1])[::-1]
    # Before an episode's first long run, last_long points into the previous episode: use next_long.
    src = np.where(last_long >= first_run[run_ep], last_long, next_long)
    return np.repeat(state[run_start[src]], run_len)


def boundaries(state: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Subtask of every step (0-based, int16) and K per episode (int64) from a debounced state.

    A boundary is a state change between two steps of one episode; subtask = boundaries so far.
    """
    state = np.asarray(state)
    n = len(state)
    starts = np.asarray(offsets[:-1], np.int64)
    change = np.zeros(n, np.int64)
    if n > 1:
        change[1:] = state[1:] != state[:-1]
    change[starts] = 0
    count = np.cumsum(change)
    # Subtract the count reached at each episode's first step (cumsum across episodes).
    subtask = count - np.repeat(count[starts], np.diff(offsets))
    k = subtask[np.asarray(offsets[1:], np.int64) - 1] + 1 if n else np.zeros(0, np.int64)
    return subtask.astype(np.int16), k.astype(np.int64)


def spans(subtask: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One row per (episode, subtask): episode index, subtask index, start step, end step (exclusive),
    steps counted within the episode (as the ``subtasks`` table stores them)."""
    subtask = np.asarray(subtask)
    n = len(subtask)
    starts = np.asarray(offsets[:-1], np.int64)
    new = np.empty(n, bool)
    if n:
        new[0] = True
        new[1:] = subtask[1:] != subtask[:-1]
    new[starts] = True
    seg_start = np.flatnonzero(new)
    seg_end = np.append(seg_start[1:], n)
    ep = episode_ids(offsets)[seg_start]
    base = np.asarray(offsets, np.int64)[ep]
    return ep, subtask[seg_start].astype(np.int16), seg_start - base, seg_end - base


def segment(g: np.ndarray, offsets: np.ndarray, close_threshold: float = CLOSE_THRESHOLD,
            open_threshold: float = OPEN_THRESHOLD, min_dwell: int | np.ndarray = MIN_DWELL, rescale: bool = True,
            min_swing: float = MIN_SWING) -> tuple[np.ndarray, np.ndarray]:
    """Normalised gripper signal -> (subtask per step, K per episode): rescale, binarise, debounce."""
    if rescale:
        g = rescale_per_episode(g, offsets, min_swing, min_dwell)
    state = debounce(binarise(g, offsets, close_threshold, open_threshold), offsets, min_dwell)
    return boundaries(state, offsets)


def segment_detail(g: np.ndarray, offsets: np.ndarray, close_threshold: float = CLOSE_THRESHOLD,
                   open_threshold: float = OPEN_THRESHOLD, min_dwell: int | np.ndarray = MIN_DWELL,
                   rescale: bool = True, min_swing: float = MIN_SWING) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`segment`, plus K per episode *without* the dwell: K_raw > K means changes were removed as
    chatter. K_raw thresholds the signal rescaled to its plain range (the held range also ignores a level
    held for less than the dwell) and does not debounce. Only the episodes with K = 1 are redone (the
    ones a warning is about); the others keep K_raw = K."""
    subtask, k = segment(g, offsets, close_threshold, open_threshold, min_dwell, rescale, min_swing)
    k_raw = k.copy()
    ones = np.flatnonzero(k == 1)
    if len(ones):
        offsets = np.asarray(offsets, np.int64)
        lengths = np.diff(offsets)
        sub = np.concatenate([[0], np.cumsum(lengths[ones])])
        gs = np.asarray(g)[np.isin(episode_ids(offsets), ones)]
        plain = binarise(rescale_per_episode(gs, sub, min_swing, 1) if rescale else gs, sub, close_threshold,
                         open_threshold)
        k_raw[ones] = boundaries(plain, sub)[1]
    return subtask, k, k_raw
