"""Is a sampled signal a gripper? The evidence `carf inspect --draft-mapping` weighs besides a field's name
(issue 25, item 6): a gripper **switches between two levels a few times per episode** and **follows the
command that switches it**, a few steps later.

Both tests read what `carf inspect` sampled (up to ``mcap_inspect.SAMPLE`` values per topic and file, with their
log times), one series per file (an episode):

- ``two_levels``: per file, the values split at the middle of their range; the median of each half is a level.
  Two-level when at least ``NEAR_SHARE`` of the samples lie within ``NEAR`` of the gap of a level (a ramp
  between them is allowed, a sine or a drift is not), the signal switches (hysteresis at 40 % / 60 % of the gap)
  at least once in some file and at most ``MAX_TRANSITIONS`` times per file on average, and holds each level
  ``MIN_DWELL_SAMPLES`` samples on average (no chatter). A file whose range is under ``STILL`` of the range over
  all files is one that holds a level throughout (an episode in which the gripper never moved);
- ``follows``: both signals binarised per file (a still file by the middle of the range over all files), the
  command taken as of ``lag`` before each gripper sample, for lags 0 .. ``MAX_LAG_S``; the agreement beyond
  chance (Cohen's kappa, pooled over the files) at the best lag must reach ``MIN_KAPPA`` in size. Its sign is the
  direction (negative: the gripper's value falls when the command's rises); the lag is the middle of the lags
  that reach the best agreement: the time from the command's switch to the gripper crossing half-way.

Plain functions of numpy arrays: no file is read here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

NEAR = 0.12  # a sample is at a level when within this share of the gap between the two levels
NEAR_SHARE = 0.7  # at least this share of the samples at one of the two levels
STILL = 0.2  # a file whose range is under this share of the range over all files holds one level
MAX_TRANSITIONS = 12.0  # at most this many switches per file on average: "a few"
MIN_DWELL_SAMPLES = 4.0  # the samples per held level, on average: more than chatter
MAX_LAG_S = 1.0  # the command leads the gripper by at most this
LAG_STEP_S = 0.01  # the lags tried
MIN_KAPPA = 0.8  # agreement beyond chance (Cohen's kappa) of a gripper with its command


@dataclass(frozen=True)
class Levels:
    """A two-level signal: its levels (medians over the files that switch), the share of samples at a level,
    the switches per file (all files) and how many files switch at all."""

    low: float
    high: float
    near_share: float
    transitions_per_file: float
    files: int
    switching_files: int


@dataclass(frozen=True)
class Follow:
    """The gripper follows a command: ``kappa`` (signed: negative when one falls as the other rises) at the lag
    ``lag_s`` (the command switches, the gripper crosses half-way that much later), over ``samples`` pairs."""

    kappa: float
    lag_s: float
    samples: int


def _finite(v: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, np.float64).reshape(-1)
    return a[np.isfinite(a)]


def _states(v: np.ndarray, low: float, high: float) -> np.ndarray:
    """Hysteresis: 1 from a sample at or above 60 % of the way from ``low`` to ``high``, 0 at or below 40 %."""
    gap = high - low
    s = np.full(len(v), -1, np.int8)
    s[v >= low + 0.6 * gap] = 1
    s[v <= low + 0.4 * gap] = 0
    if len(s) and s[0] < 0:
        s[0] = int(v[0] >= low + 0.5 * gap)
    idx = np.where(s >= 0, np.arange(len(s)), 0)
    np.maximum.accumulate(idx, out=idx)
    return s[idx]


def _file_levels(v: np.ndarray, pooled_range: float) -> tuple[float, float] | None:
    """(low, high) of one file's samples, or None when the file holds one level (range under STILL)."""
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < STILL * pooled_range:
        return None
    mid = 0.5 * (lo + hi)
    return float(np.median(v[v < mid])), float(np.median(v[v >= mid]))


def two_levels(per_file: Sequence[Sequence[float] | np.ndarray]) -> Levels | None:
    """The two levels of a signal sampled in each file, or None when it is not a two-level signal."""
    files = [a for a in (_finite(v) for v in per_file) if len(a) >= 4]
    if not files:
        return None
    pooled = np.concatenate(files)
    rng = float(pooled.max() - pooled.min())
    if not rng > 0:
        return None
    near = total = transitions = runs = 0
    lows, highs = [], []
    for v in files:
        lv = _file_levels(v, rng)
        total += len(v)
        if lv is None:
            near += len(v)
            runs += 1
            continue
        low, high = lv
        gap = high - low
        if not gap > 0:
            return None
        near += int((np.minimum(np.abs(v - low), np.abs(v - high)) <= NEAR * gap).sum())
        s = _states(v, low, high)
        n = int((s[1:] != s[:-1]).sum())
        transitions += n
        runs += n + 1
        if n:
            lows.append(low)
            highs.append(high)
    if not lows:
        return None
    per_file = transitions / len(files)
    share = near / total
    if share < NEAR_SHARE or per_file > MAX_TRANSITIONS or total / runs < MIN_DWELL_SAMPLES:
        return None
    return Levels(float(np.median(lows)), float(np.median(highs)), share, per_file, len(files), len(lows))


def _binary(v: np.ndarray, pooled_lo: float, pooled_hi: float) -> np.ndarray:
    lv = _file_levels(v, pooled_hi - pooled_lo)
    if lv is None:  # one level throughout: which of the two, by the middle of the range over all files
        return (v >= 0.5 * (pooled_lo + pooled_hi)).astype(np.int8)
    return _states(v, *lv)


def _pooled(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float]:
    vals = [_finite(v) for _, v in series]
    vals = [v for v in vals if len(v)]
    if not vals:
        return 0.0, 0.0
    pooled = np.concatenate(vals)
    return float(pooled.min()), float(pooled.max())


def _kappa(n: np.ndarray) -> float:
    """Cohen's kappa of a 2 x 2 table of counts (rows: the gripper's state, columns: the command's)."""
    total = n.sum()
    po = (n[0, 0] + n[1, 1]) / total
    pe = (n[1].sum() * n[:, 1].sum() + n[0].sum() * n[:, 0].sum()) / total**2
    return float((po - pe) / (1 - pe)) if pe < 1 else 0.0


def follows(gripper: Sequence[tuple[np.ndarray, np.ndarray] | None],
            command: Sequence[tuple[np.ndarray, np.ndarray] | None], max_lag_s: float = MAX_LAG_S) -> Follow | None:
    """Whether the gripper's samples (per file: log times in ns, values) follow the command's (same files, same
    order; None where a file lacks one); None when they do not, or cannot be compared."""
    pairs = [(g, c) for g, c in zip(gripper, command, strict=True) if g is not None and c is not None
             and len(g[0]) == len(g[1]) >= 2 and len(c[0]) == len(c[1]) >= 2]
    if not pairs:
        return None
    g_lo, g_hi = _pooled([g for g, _ in pairs])
    c_lo, c_hi = _pooled([c for _, c in pairs])
    if not (g_hi > g_lo and c_hi > c_lo):
        return None
    prepared = []
    for (gt, gv), (ct, cv) in pairs:
        gt, gv, ct, cv = (np.asarray(x) for x in (gt, gv, ct, cv))
        ok_g, ok_c = np.isfinite(gv), np.isfinite(cv)
        gt, gv, ct, cv = gt[ok_g], gv[ok_g], ct[ok_c], cv[ok_c]
        if len(gv) < 2 or len(cv) < 2:
            continue
        order = np.argsort(ct, kind="stable")
        prepared.append((gt.astype(np.int64), _binary(gv, g_lo, g_hi), ct[order].astype(np.int64),
                         _binary(cv[order], c_lo, c_hi)))
    lags = np.arange(0.0, max_lag_s + LAG_STEP_S / 2, LAG_STEP_S)
    kappas, counts = np.zeros(len(lags)), np.zeros(len(lags), np.int64)
    for k, lag in enumerate(lags):
        n = np.zeros((2, 2), np.int64)
        for gt, gs, ct, cs in prepared:
            i = np.searchsorted(ct, gt - int(round(lag * 1e9)), side="right") - 1
            ok = i >= 0
            np.add.at(n, (gs[ok], cs[i[ok]]), 1)
        total = int(n.sum())
        counts[k] = total
        if total == 0:
            continue
        same, flipped = _kappa(n), _kappa(n[:, ::-1])  # kappa is not symmetric in the polarity: try both
        kappas[k] = same if same >= flipped else -flipped
    size = np.abs(kappas)
    best = float(size.max())
    if best < MIN_KAPPA:
        return None
    at = np.flatnonzero(size >= best - 1e-9)
    mid = int(at[len(at) // 2])
    return Follow(float(kappas[mid]), float(lags[mid]), int(counts[mid]))
