"""The statistics of the comparison: pooled success rates with Wilson intervals, the seed-to-seed
spread, and two paired tests of method A against method B on the same (seed, scene) pairs.

The design: every training seed of every method is evaluated on the same scenes (the same initial
conditions and sampling noise), so the outcomes form a (seeds x scenes) table per method, and two
methods' tables pair cell by cell. The scenes are the unit that was sampled: the seeds of one scene
share it, and are not independent of each other.

- **Scene-clustered paired bootstrap** (the interval): d[s, j] = a[s, j] - b[s, j]; the scenes j are
  resampled with replacement, all seeds of a scene together (``rounds`` times, a fixed generator), and
  the 95 % interval of mean(d) is the 2.5 and 97.5 percentiles. With one seed it is the ordinary paired
  bootstrap.
- **Per-seed paired differences**: mean_j d[s, j] for each seed s, and their standard deviation (the
  training-seed spread, which no interval over scenes contains).
- **McNemar's exact test** (secondary: it takes the seeds x scenes pairs as independent): of the pairs
  where the two disagree, b have A succeed and B fail and c the reverse; under "no difference"
  b ~ Binomial(b + c, 1/2), and the two-sided p-value is ``min(1, 2 * P(X <= min(b, c)))``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from carf_train.evaluate import wilson_interval

__all__ = ["PairedTest", "mcnemar_exact", "paired_bootstrap", "paired_test", "scene_bootstrap", "wilson_interval"]


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b (A only) and c (B only)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def _table(x: np.ndarray) -> np.ndarray:
    """Outcomes as (seeds, scenes): a 1-D array is one seed."""
    x = np.asarray(x, np.float64)
    return x[None, :] if x.ndim == 1 else x


def scene_bootstrap(a: np.ndarray, b: np.ndarray, rounds: int = 10_000, seed: int = 0) -> np.ndarray:
    """``rounds`` bootstrap means of a - b, resampling the scenes (the last axis) with every seed of a
    resampled scene together."""
    d = _table(a) - _table(b)
    n = d.shape[1]
    per_scene = d.mean(0)  # every seed of a scene: one cluster (each has the same number of seeds)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(rounds, n))
    return per_scene[idx].mean(1)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, rounds: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % interval of mean(a - b): the scene-clustered bootstrap (a 1-D pair of arrays: one seed)."""
    if _table(a).size == 0:
        return float("nan"), float("nan")
    lo, hi = np.percentile(scene_bootstrap(a, b, rounds, seed), [2.5, 97.5])
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedTest:
    pairs: int  # seeds x scenes
    a_rate: float
    b_rate: float
    diff: float  # a_rate - b_rate
    ci95: tuple[float, float]  # scene-clustered paired bootstrap
    a_only: int  # b in McNemar's notation: A succeeded, B failed
    b_only: int
    p_mcnemar: float  # secondary: treats every (seed, scene) pair as independent
    scenes: int = 0
    seed_diffs: tuple[float, ...] = ()  # a_rate - b_rate per training seed
    seed_sd: float = float("nan")  # their standard deviation (ddof 1; nan with one seed)


def paired_test(a: np.ndarray, b: np.ndarray, rounds: int = 10_000, seed: int = 0) -> PairedTest:
    """A against B on paired 0/1 outcomes: (seeds, scenes) tables, or 1-D arrays of one seed, in the same
    order (seed s, scene j of A is seed s, scene j of B)."""
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have one shape, got {a.shape} and {b.shape}")
    ta, tb = _table(a), _table(b)
    a_only = int(((ta == 1) & (tb == 0)).sum())
    b_only = int(((ta == 0) & (tb == 1)).sum())
    ar, br = (float(ta.mean()), float(tb.mean())) if ta.size else (float("nan"), float("nan"))
    diffs = tuple(float(x) for x in (ta - tb).mean(1)) if ta.size else ()
    sd = float(np.std(diffs, ddof=1)) if len(diffs) > 1 else float("nan")
    return PairedTest(int(ta.size), ar, br, ar - br, paired_bootstrap(ta, tb, rounds, seed), a_only, b_only,
                      mcnemar_exact(a_only, b_only), int(ta.shape[1]), diffs, sd)
