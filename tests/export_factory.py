"""Scored datasets for the export tests: tests/score_factory.make_labelled() through the real `carf score`, then
re-classified with thresholds at quantiles of the failed episodes' importance, so that every class has steps
whatever the (briefly trained) scorer predicts."""

from __future__ import annotations

import warnings

import numpy as np
import polars as pl
from score_factory import make_labelled

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.score import scorer
from carf_data.score.stage import ScoreConfig, apply_thresholds, score_dataset

FAST = scorer.ScorerConfig(epochs=2, hidden=32)


def make_scored(path, camera: str | None = "front", **kw) -> Dataset:
    ds = make_labelled(path, camera=camera, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        score_dataset(ds, ScoreConfig(scorer=FAST))
        ds = Dataset.open(path)
        failed = ds.read(S.SCORES).filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)[S.IMPORTANCE].to_numpy()
        lo, hi = np.quantile(failed, [0.3, 0.6])
        apply_thresholds(ds, float(hi), float(lo))
    return Dataset.open(path)
