"""Default thresholds tau1 / tau2 and the K (number of subtasks) they scale with.

The paper sets tau1 and tau2 "according to the scale of the progress scores induced by the number of
subtasks" without giving numbers. carf's formula:

    tau1 = +c1 / K        tau2 = -c2 / K        (c1 = c2 = 0.25 by default)

Why 1/K: each subtask carries exactly 1/K of the progress (b_k = k/K), so every progress increment a
chunk can make scales with 1/K. Why 0.25: with the paper's labels (t0 = 30, beta = 1) a chunk of H = 16
actions lying wholly inside a ramp gains g = p_{t+15} - p_t (15 steps of it) between
phi(16/30) - phi(1/30) = 0.39 and 1 - phi(15/30) = 0.62 of a subtask, and a chunk in a flat part
gains 0. A quarter of a subtask sits below every in-ramp chunk and
far enough above the flat parts that scorer noise does not promote them; symmetrically a chunk that
loses a quarter of a subtask or more is failure-critical (a synthetic failure drops the progress to 0,
i.e. by at least one whole subtask once the first is done). ``carf audit`` calibrates the pair on
held-out data; ``--tau1/--tau2`` override.

K of a task: the median ``num_subtasks`` of its *successful* episodes (rounded, at least 1). Failed
episodes are not used: they often stop before their last gripper change and would shrink K.
"""

from __future__ import annotations

import math

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.score.config import TAU1_SCALE, TAU2_SCALE  # noqa: F401 - c1, c2, defined with the settings


def default_thresholds(num_subtasks: int, tau1_scale: float = TAU1_SCALE,
                       tau2_scale: float = TAU2_SCALE) -> tuple[float, float]:
    """(tau1, tau2) = (c1 / K, -c2 / K) for a task with K subtasks."""
    if num_subtasks < 1:
        raise ValueError(f"num_subtasks must be >= 1, got {num_subtasks}")
    return tau1_scale / num_subtasks, -tau2_scale / num_subtasks


def check_pair(tau1: float, tau2: float) -> None:
    """A usable pair has tau2 < tau1 (else a chunk could be both progressive and failure-critical), both within
    [-1, 1]: g = p_{t+H-1} - p_t of progress in [0, 1] never leaves it (tau1 = 1.5 made no chunk progressive)."""
    if not (math.isfinite(tau1) and math.isfinite(tau2)):
        raise CarfError(f"thresholds must be finite numbers, got tau1={tau1}, tau2={tau2}")
    for name, v in (("tau1", tau1), ("tau2", tau2)):
        if not -1.0 <= v <= 1.0:
            raise CarfError(f"{name} = {v:g} is outside [-1, 1], where the importance g (a difference of two "
                            f"progress values in [0, 1]) lies", hint="pass e.g. --tau1 0.1 --tau2 -0.1")
    if not tau2 < tau1:
        raise CarfError(f"tau2 ({tau2:g}) must be below tau1 ({tau1:g})",
                        hint="pass e.g. --tau1 0.1 --tau2 -0.1")


def task_num_subtasks(episodes: pl.DataFrame) -> dict[str, int]:
    """K per task: the rounded median ``num_subtasks`` of the task's successful episodes (>= 1)."""
    ok = episodes.filter(pl.col(S.SUCCESS).fill_null(False) & pl.col(S.NUM_SUBTASKS).is_not_null())
    out: dict[str, int] = {}
    for task, ks in ok.group_by(pl.col(S.TASK).fill_null("")).agg(pl.col(S.NUM_SUBTASKS)).iter_rows():
        out[task] = max(1, int(np.round(np.median(np.asarray(ks, np.float64)))))
    return out


def task_thresholds(ks: dict[str, int], tau1: float | None = None, tau2: float | None = None,
                    tau1_scale: float = TAU1_SCALE, tau2_scale: float = TAU2_SCALE) -> dict[str, tuple[float, float]]:
    """Effective (tau1, tau2) per task: the default formula in 1/K, each overridden by a given value."""
    out = {}
    for task, k in ks.items():
        d1, d2 = default_thresholds(k, tau1_scale, tau2_scale)
        pair = (float(d1 if tau1 is None else tau1), float(d2 if tau2 is None else tau2))
        check_pair(*pair)
        out[task] = pair
    return out
