"""The statistics of the comparison: pooled success rates with Wilson intervals, the seed-to-seed
spread, and two paired tests of method A against method B on the same (seed, scene) pairs.

- **McNemar's exact test**: of the pairs where the two disagree, b have A succeed and B fail and c
  the reverse; under "no difference" b ~ Binomial(b + c, 1/2), and the two-sided p-value is
  ``min(1, 2 * P(X <= min(b, c)))``. It uses the pairing (the same scene, the same noise) that an
  unpaired test of two rates throws away.
- **Paired bootstrap** of the difference in success rate, mean(a_i - b_i) over the pairs: the pairs
  are resampled with replacement (``rounds`` times, a fixed generator), the 95 % interval is the
  2.5 and 97.5 percentiles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from carf_train.evaluate import wilson_interval

__all__ = ["PairedTest", "mcnemar_exact", "paired_bootstrap", "paired_test", "wilson_interval"]


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts b (A only) and c (B only)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def paired_bootstrap(a: np.ndarray, b: np.ndarray, rounds: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % interval of mean(a - b) by resampling the pairs."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if d.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(rounds, d.size))
    means = d[idx].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


@dataclass(frozen=True)
class PairedTest:
    pairs: int
    a_rate: float
    b_rate: float
    diff: float  # a_rate - b_rate
    ci95: tuple[float, float]  # paired bootstrap
    a_only: int  # b in McNemar's notation: A succeeded, B failed
    b_only: int
    p_mcnemar: float


def paired_test(a: np.ndarray, b: np.ndarray, rounds: int = 10_000, seed: int = 0) -> PairedTest:
    """A against B on paired 0/1 outcomes (the same scenes and seeds, in the same order)."""
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes must have one shape, got {a.shape} and {b.shape}")
    a_only = int(((a == 1) & (b == 0)).sum())
    b_only = int(((a == 0) & (b == 1)).sum())
    ar, br = float(a.mean()) if a.size else float("nan"), float(b.mean()) if b.size else float("nan")
    return PairedTest(int(a.size), ar, br, ar - br, paired_bootstrap(a, b, rounds, seed), a_only, b_only,
                      mcnemar_exact(a_only, b_only))
