"""The review queue: the failed episodes in the order a person's answer would change the curated data most.

For every failed episode, over its chunks (g, the scorer's class):

    near      chunks whose g lies within ``near_share * (tau1 - tau2)`` of tau1 or tau2: a small change
              of the thresholds, or a person, flips their class in or out of `curated`
    against   chunks whose class contradicts the recorded failure step f (docs/method.md §2.7): a
              progressive chunk starting at or after f, or a chunk spanning f that is not
              failure-critical (0 when the episode records no failure step)
    priority  near + against: how many chunks a person is likely to change

Order: the episodes no one has looked at (status ``open``) first, then the others; within each, the
highest priority first, then by episode id. A person's own classes (annotations) replace nothing here:
the queue ranks by the scorer's decision, which is what the person reviews.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from carf_data.annotate import reviews
from carf_data.core import schema as S
from carf_data.review.config import DEFAULTS, ReviewConfig
from carf_data.review.data import Scored
from carf_data.score.failure_position import positions

NEAR, AGAINST, PRIORITY, CHUNKS = "near", "against", "priority", "chunks"


def order(scored: Scored, status: pl.DataFrame, cfg: ReviewConfig = DEFAULTS) -> pl.DataFrame:
    """episode_id, task, num_steps, failure_step, status, chunks, near, against, priority: one row per
    failed episode, in review order (module docstring)."""
    sc = scored.scores.join(scored.episodes.select(S.EPISODE_ID, S.TASK, S.FAILURE_STEP), on=S.EPISODE_ID, how="left")
    tasks = sc[S.TASK].to_list()
    taus = np.array([scored.tau(t) for t in tasks], np.float64).reshape(-1, 2)
    g = sc[S.IMPORTANCE].to_numpy().astype(np.float64)
    margin = cfg.near_share * (taus[:, 0] - taus[:, 1])
    near = (np.abs(g - taus[:, 0]) < margin) | (np.abs(g - taus[:, 1]) < margin)
    f = sc[S.FAILURE_STEP].fill_null(-1).to_numpy().astype(np.int64)
    pos = positions(sc[S.START_STEP].to_numpy(), np.where(f < 0, 0, f), scored.horizon)
    cls = sc[S.SEGMENT_CLASS].to_numpy()
    against = (f >= 0) & (((pos == 2) & (cls == S.PROGRESSIVE)) | ((pos == 1) & (cls != S.FAILURE_CRITICAL)))
    per = (sc.select(S.EPISODE_ID).with_columns(pl.Series(NEAR, near.astype(np.int64)),
                                                 pl.Series(AGAINST, against.astype(np.int64)))
           .group_by(S.EPISODE_ID).agg(pl.len().alias(CHUNKS), pl.col(NEAR).sum(), pl.col(AGAINST).sum()))
    out = (scored.episodes.select(S.EPISODE_ID, S.TASK, S.NUM_STEPS, S.FAILURE_STEP)
           .join(per, on=S.EPISODE_ID, how="left")
           .join(status, on=S.EPISODE_ID, how="left")
           .with_columns(pl.col(CHUNKS, NEAR, AGAINST).fill_null(0),
                         pl.col(reviews.STATUS).fill_null(reviews.OPEN))
           .with_columns((pl.col(NEAR) + pl.col(AGAINST)).alias(PRIORITY)))
    return (out.with_columns((pl.col(reviews.STATUS) != reviews.OPEN).alias("_seen"))
            .sort(["_seen", PRIORITY, S.EPISODE_ID], descending=[False, True, False]).drop("_seen"))
