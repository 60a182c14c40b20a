"""Segment classes of the chunks of failed episodes, maximal runs of one class, and the curated set.

Paper eq. (8): for a chunk x of a failed episode with importance g(x),

    progressive       g(x) >= tau1
    failure-critical  g(x) <= tau2
    indeterminate     tau2 < g(x) < tau1      (dropped from training)

Chunks of successful episodes are class ``success``. Classes are carried as int8 codes indexing
``schema.CLASSES`` in the hot paths and turned into strings only for the tables.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from carf_data.core import schema as S

CODE = {name: i for i, name in enumerate(S.CLASSES)}
SUCCESS, PROGRESSIVE, FAILURE_CRITICAL, INDETERMINATE = (CODE[c] for c in S.CLASSES)
_NAMES = np.asarray(S.CLASSES, dtype=object)


def classify_codes(g: np.ndarray, tau1, tau2, success: np.ndarray | None = None) -> np.ndarray:
    """Class code per chunk; ``tau1``/``tau2`` are scalars or per-chunk arrays; ``success`` marks
    chunks of successful episodes (class success regardless of g)."""
    g = np.asarray(g)
    codes = np.full(g.shape, INDETERMINATE, np.int8)
    codes[g <= tau2] = FAILURE_CRITICAL  # g <= tau2
    codes[g >= tau1] = PROGRESSIVE  # g >= tau1 (tau2 < tau1, so the two never overlap)
    if success is not None:
        codes[np.asarray(success, bool)] = SUCCESS
    return codes


def classify(g: np.ndarray, tau1, tau2) -> np.ndarray:
    """Class name per chunk of a failed episode: progressive (g >= tau1), failure_critical (g <= tau2),
    indeterminate otherwise."""
    return _NAMES[classify_codes(g, tau1, tau2)]


def class_names(codes: np.ndarray) -> np.ndarray:
    return _NAMES[np.asarray(codes)]


def runs(episode: np.ndarray, start: np.ndarray, codes: np.ndarray, g: np.ndarray):
    """Maximal runs of one class within one episode, from chunks sorted by (episode, start) with one
    chunk per step. Returns ``(first_row, start_step, end_step, code, mean_g)``; spans are half-open
    and, since every step starts a chunk, the runs of an episode tile [0, T)."""
    n = len(codes)
    if n == 0:
        e = np.zeros(0, np.int64)
        return e, e, e, np.zeros(0, np.int8), np.zeros(0, np.float32)
    episode = np.asarray(episode)
    change = (episode[1:] != episode[:-1]) | (codes[1:] != codes[:-1])
    first = np.flatnonzero(np.concatenate([[True], change]))
    last = np.concatenate([first[1:], [n]]) - 1
    mean_g = np.add.reduceat(np.asarray(g, np.float64), first) / (last - first + 1)
    return first, start[first], start[last] + 1, codes[first], mean_g.astype(np.float32)


def segments_frame(scores: pl.DataFrame) -> pl.DataFrame:
    """The `segments` table from a `scores` table (any row order)."""
    df = scores.sort(S.EPISODE_ID, S.START_STEP)
    codes = df[S.SEGMENT_CLASS].replace_strict(CODE, return_dtype=pl.Int8).to_numpy()
    ep = df[S.EPISODE_ID].to_numpy()
    first, s0, s1, c, mg = runs(ep, df[S.START_STEP].to_numpy(), codes, df[S.IMPORTANCE].to_numpy())
    return pl.DataFrame({
        S.EPISODE_ID: pl.Series(ep[first], dtype=pl.String),
        S.START_STEP: pl.Series(s0, dtype=pl.Int32),
        S.END_STEP: pl.Series(s1, dtype=pl.Int32),
        S.SEGMENT_CLASS: pl.Series(class_names(c), dtype=pl.String),
        S.MEAN_IMPORTANCE: pl.Series(mg, dtype=pl.Float32),
    })


def curated_frame(scores: pl.DataFrame) -> pl.DataFrame:
    """The `curated` table: chunks of successful episodes (importance null) plus the progressive and
    failure-critical chunks of failed ones; indeterminate chunks are dropped. ``label_source`` is
    taken from ``scores`` when it has that column (see `annotations.overridden`), else it is
    ``episode`` for success chunks and ``scorer`` for the others."""
    df = scores.filter(pl.col(S.SEGMENT_CLASS).is_in(list(S.CURATED_CLASSES))).sort(S.EPISODE_ID, S.START_STEP)
    return df.select(
        pl.col(S.EPISODE_ID),
        pl.col(S.START_STEP).cast(pl.Int32),
        pl.col(S.SEGMENT_CLASS).alias(S.CLASS),
        pl.when(pl.col(S.SEGMENT_CLASS) == S.SUCCESS_CLASS).then(None)
        .otherwise(pl.col(S.IMPORTANCE)).cast(pl.Float32).alias(S.IMPORTANCE),
        (pl.col(S.LABEL_SOURCE) if S.LABEL_SOURCE in df.columns else
         pl.when(pl.col(S.SEGMENT_CLASS) == S.SUCCESS_CLASS).then(pl.lit(S.FROM_EPISODE))
         .otherwise(pl.lit(S.FROM_SCORER))).alias(S.LABEL_SOURCE),
    )
