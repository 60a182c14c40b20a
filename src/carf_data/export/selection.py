"""Which steps an export holds, and the class, importance and training weight of each (tables in, tables out).

A step's class is the class of the chunk that starts at it (`scores`, one chunk per step; steps of successful
episodes are class ``success``). An exported episode is a maximal run of consecutive steps of one carf episode
whose class is kept:

- kept ``success`` (the default): every successful episode, whole;
- kept ``progressive`` (the default): each progressive segment of a failed episode becomes an episode of its own;
- kept ``progressive``, ``failure_critical`` and ``indeterminate`` as well: failed episodes whole, with the class
  of every frame, for a user who filters or weights them himself.

A run of fewer than ``min_length`` steps is left out (a segment too short to hold one action chunk teaches a
chunked policy little; ``min_length = 1`` keeps every run).

**Training weight** w of a frame, so that a weighted behaviour-cloning loss ``sum_i w_i e_i / sum_i w_i`` over the
exported frames is the attraction part of the paper's objective, ``L_suc + lambda1 L_suc|fail`` (section III-C),
up to a constant factor. With ``lambda_c`` the weight of class c (``success`` 1, ``progressive`` lambda1,
``failure_critical`` and ``indeterminate`` 0) and ``N_c`` the exported frames of class c::

    w_i = lambda_c / N_c * (sum_{c: lambda_c > 0} N_c) / (sum_{c: N_c > 0} lambda_c)      c = class of frame i

so every class's frames together weigh lambda_c (a class-mean loss, as the paper's L terms are) and the weights
average 1 over the frames of the classes with lambda_c > 0. The repulsion term, ReLU(sg(L_suc|fail) - L_fail|fail),
is not a weighted mean of per-frame losses; failure-critical frames get weight 0 and their class, so that a
LeRobot user can add it (``carf train`` does).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.export.config import DEFAULT_KEEP  # noqa: F401 - selection.DEFAULT_KEEP

# Per-frame class codes in the export: the index into schema.CLASSES.
CLASS_CODE = {name: i for i, name in enumerate(S.CLASSES)}

RUN = "run"  # the exported episode a step belongs to (0-based, in export order)


@dataclass(frozen=True)
class Selection:
    """``frames``: one row per exported step (episode_id, step, class, importance, weight, run), in export order;
    ``runs``: one row per exported episode (run, episode_id, start_step, end_step, success, task)."""

    frames: pl.DataFrame
    runs: pl.DataFrame
    dropped_short: int  # runs left out for being shorter than min_length


def check_classes(keep: Sequence[str]) -> tuple[str, ...]:
    bad = [c for c in keep if c not in S.CLASSES]
    if bad or not keep:
        raise CarfError(f"unknown class(es) {', '.join(bad) or '(none given)'}",
                        hint=f"choose from {', '.join(S.CLASSES)}")
    return tuple(c for c in S.CLASSES if c in keep)


def frame_weights(classes: np.ndarray | pl.Series, class_weights: Mapping[str, float]) -> np.ndarray:
    """w_i of the module docstring for an array (or polars column) of class names."""
    lam = {c: float(class_weights.get(c, 0.0)) for c in S.CLASSES}
    names = pl.Series(classes, dtype=pl.String)
    counts = names.value_counts()
    n = dict(zip(counts[names.name].to_list(), counts["count"].to_list(), strict=True))
    mass = sum(n[c] for c in n if lam[c] > 0)
    lam_sum = sum(lam[c] for c in n)
    if mass == 0 or lam_sum == 0:
        return np.zeros(len(names), np.float32)
    w = {c: lam[c] / nc * mass / lam_sum for c, nc in n.items()}  # a Python float, rounded once to float32
    return names.replace_strict(w, return_dtype=pl.Float64).to_numpy().astype(np.float32)


def select(episodes: pl.DataFrame, steps: pl.DataFrame, scores: pl.DataFrame, keep: Sequence[str],
           class_weights: Mapping[str, float], min_length: int = 1, path: str = "") -> Selection:
    """``episodes`` (episode_id, success, task), ``steps`` (episode_id, step), ``scores`` (episode_id, start_step,
    importance, segment_class[, label_source]) -> the exported steps (with ``label_source`` when ``scores`` has
    it). Episodes without a success label are not scored and left out."""
    keep = check_classes(keep)
    if min_length < 1:
        raise CarfError(f"--min-length must be >= 1, got {min_length}")
    eps = episodes.filter(pl.col(S.SUCCESS).is_not_null()).select(S.EPISODE_ID, S.SUCCESS, S.TASK)
    st = steps.select(S.EPISODE_ID, S.STEP).join(eps.select(S.EPISODE_ID), on=S.EPISODE_ID, how="semi")
    source = [S.LABEL_SOURCE] if S.LABEL_SOURCE in scores.columns else []  # where the class came from (when known)
    sc = scores.select(S.EPISODE_ID, pl.col(S.START_STEP).alias(S.STEP), S.IMPORTANCE, S.SEGMENT_CLASS, *source)
    df = st.join(sc, on=[S.EPISODE_ID, S.STEP], how="left").sort(S.EPISODE_ID, S.STEP)
    missing = df.filter(pl.col(S.SEGMENT_CLASS).is_null())
    if len(missing):
        raise CarfError(f"has no score for step {missing[S.STEP][0]}", path=path, episode=str(missing[S.EPISODE_ID][0]),
                        hint="run `carf score DS` again")
    df = df.filter(pl.col(S.SEGMENT_CLASS).is_in(list(keep)))
    # A new run where the episode changes or a step is skipped (a dropped class in between).
    new = (pl.col(S.EPISODE_ID) != pl.col(S.EPISODE_ID).shift(1)) | (pl.col(S.STEP) != pl.col(S.STEP).shift(1) + 1)
    df = df.with_columns(new.fill_null(True).cum_sum().alias("_run"))
    runs = df.group_by("_run", maintain_order=True).agg(
        pl.col(S.EPISODE_ID).first(), pl.col(S.STEP).first().alias(S.START_STEP),
        (pl.col(S.STEP).last() + 1).alias(S.END_STEP), pl.len().alias("_len"))
    short = runs.filter(pl.col("_len") < min_length)
    runs = runs.filter(pl.col("_len") >= min_length).with_row_index(RUN)
    df = df.join(runs.select("_run", RUN), on="_run", how="inner", maintain_order="left")
    w = frame_weights(df[S.SEGMENT_CLASS], class_weights)
    frames = df.select(S.EPISODE_ID, S.STEP, pl.col(S.SEGMENT_CLASS).alias(S.CLASS), S.IMPORTANCE,
                       pl.Series("weight", w), pl.col(RUN).cast(pl.Int64), *source)
    runs = runs.join(eps, on=S.EPISODE_ID, how="left", maintain_order="left").select(
        pl.col(RUN).cast(pl.Int64), S.EPISODE_ID, pl.col(S.START_STEP).cast(pl.Int32),
        pl.col(S.END_STEP).cast(pl.Int32), S.SUCCESS, S.TASK)
    return Selection(frames, runs, len(short))
