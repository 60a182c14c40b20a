"""Where the classes fall relative to a recorded failure: the scorer's blind spot made measurable.

For a failed episode that records its ``failure_step`` f (the simulator writes it; a person can map
it), every chunk starting at step s covers the actions s .. s + H - 1 and lies

    before   s + H - 1 < f       (it ends before the failure)
    spans    s <= f <= s + H - 1  (it contains the failure step)
    after    s >= f               (it starts at or after the failure)

Per failure mode (``episodes.failure_mode``) and position, the share of those chunks in each class
(progressive, failure-critical, indeterminate) says where the scorer sees a failure:

- failure-critical should dominate ``spans`` (the repulsion term learns from these chunks);
- ``after`` should be anything but progressive: after a failure nothing the robot does makes task
  progress, yet the attraction term imitates every progressive chunk.

The headline is the **post-failure progressive rate**: the share of all ``after`` chunks, over every
mode, called progressive. Per mode the **recall** is the share of episodes whose first failure-critical
chunk starts within H steps of f (``detection.detected``, the rule of ``real_recall``).

Pure: tables in, a table and a JSON-ready dict out; the score stage stores the dict in its stage
record of ``carf.json`` under :data:`KEY`, the audit and the viewer show it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.score import detection

KEY = "failure_position"  # the score stage record's key in carf.json (experiments copy it)
HEADLINE = "post_failure_progressive_rate"
POSITION = "position"
BEFORE, SPANS, AFTER = "before", "spans", "after"
POSITIONS = (BEFORE, SPANS, AFTER)
FAILED_CLASSES = (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE)
ALL_MODES = "all"  # the row pooling every mode
UNKNOWN_MODE = "unknown"  # a failed episode with a failure_step but no failure_mode


def positions(start: np.ndarray, failure_step: np.ndarray, horizon: int) -> np.ndarray:
    """Position code per chunk: 0 before, 1 spans, 2 after (see the module docstring)."""
    start = np.asarray(start, np.int64)
    f = np.asarray(failure_step, np.int64)
    return np.where(start >= f, 2, np.where(start + horizon - 1 < f, 0, 1)).astype(np.int8)


def _chunks(scores: pl.DataFrame, episodes: pl.DataFrame, horizon: int) -> pl.DataFrame:
    """Chunks of failed episodes with a failure_step: episode_id, mode, position, segment_class."""
    eps = episodes.filter((pl.col(S.SUCCESS) == False) & pl.col(S.FAILURE_STEP).is_not_null()).select(  # noqa: E712
        S.EPISODE_ID, pl.col(S.FAILURE_MODE).fill_null(UNKNOWN_MODE), S.FAILURE_STEP)
    df = scores.select(S.EPISODE_ID, S.START_STEP, S.SEGMENT_CLASS).join(eps, on=S.EPISODE_ID, how="inner")
    pos = positions(df[S.START_STEP].to_numpy(), df[S.FAILURE_STEP].to_numpy(), horizon)
    return df.with_columns(pl.Series(POSITION, np.asarray(POSITIONS, dtype=object)[pos], dtype=pl.String))


def shares(scores: pl.DataFrame, episodes: pl.DataFrame, horizon: int) -> pl.DataFrame:
    """One row per (failure mode, position) present, plus the modes pooled as mode ``all``: chunks and
    the share of each failed class. Empty when no failed episode records a failure_step."""
    df = _chunks(scores, episodes, horizon)
    cols = [pl.len().alias("chunks")] + [(pl.col(S.SEGMENT_CLASS) == c).mean().alias(c) for c in FAILED_CLASSES]
    per = df.group_by(S.FAILURE_MODE, POSITION).agg(cols)
    pooled = df.group_by(POSITION).agg(cols).with_columns(pl.lit(ALL_MODES).alias(S.FAILURE_MODE))
    out = pl.concat([per, pooled.select(per.columns)])
    order = {p: i for i, p in enumerate(POSITIONS)}
    return out.with_columns(
        (pl.col(S.FAILURE_MODE) == ALL_MODES).alias("_last"),
        pl.col(POSITION).replace_strict(order, return_dtype=pl.Int8).alias("_pos")).sort(
        "_last", S.FAILURE_MODE, "_pos").drop("_last", "_pos").with_columns(pl.col("chunks").cast(pl.Int64))


def recall_by_mode(scores: pl.DataFrame, episodes: pl.DataFrame, horizon: int) -> dict[str, dict[str, Any]]:
    """Per mode (and ``all``): episodes, and the share whose first failure-critical chunk starts within
    H steps of the failure step."""
    df = _chunks(scores, episodes, horizon)
    if not len(df):
        return {}
    ids = df[S.EPISODE_ID].unique().sort()
    per = df.group_by(S.EPISODE_ID).agg(pl.col(S.FAILURE_MODE).first(), pl.col(S.FAILURE_STEP).first())
    per = ids.to_frame().join(per, on=S.EPISODE_ID, maintain_order="left").with_row_index("_g")
    g = df.join(per.select(S.EPISODE_ID, "_g"), on=S.EPISODE_ID)
    hit = detection.detected(g["_g"].to_numpy(), g[S.START_STEP].to_numpy(),
                             (g[S.SEGMENT_CLASS] == S.FAILURE_CRITICAL).to_numpy(), per[S.FAILURE_STEP].to_numpy(),
                             horizon)
    modes = per[S.FAILURE_MODE].to_numpy()
    out = {m: {"episodes": int((modes == m).sum()), "recall": float(hit[modes == m].mean())}
           for m in sorted(set(modes.tolist()))}
    out[ALL_MODES] = {"episodes": len(hit), "recall": float(hit.mean())}
    return out


def summary(scores: pl.DataFrame, episodes: pl.DataFrame, horizon: int) -> dict[str, Any] | None:
    """The JSON dict stored under :data:`KEY`: the headline, and per mode (and ``all``) each position's
    chunks and class shares plus the mode's recall. None when no failed episode records a failure_step."""
    table = shares(scores, episodes, horizon)
    if not len(table):
        return None
    modes: dict[str, dict[str, Any]] = {}
    for r in table.iter_rows(named=True):
        modes.setdefault(r[S.FAILURE_MODE], {})[r[POSITION]] = {
            "chunks": r["chunks"], **{c: r[c] for c in FAILED_CLASSES}}
    recall = recall_by_mode(scores, episodes, horizon)
    for m, v in modes.items():
        v.update(recall.get(m, {}))
    after = modes[ALL_MODES].get(AFTER)
    return {HEADLINE: None if after is None else after[S.PROGRESSIVE], "horizon": int(horizon),
            "episodes": recall[ALL_MODES]["episodes"], "modes": modes}


def headline(summary_dict: dict[str, Any] | None) -> str:
    """One line for the CLI and the viewer."""
    if not summary_dict:
        return "no failed episode records a failure_step: the position of the classes is unmeasured"
    rate = summary_dict[HEADLINE]
    rate_s = "–" if rate is None else f"{rate:.2f}"
    rec = summary_dict["modes"][ALL_MODES].get("recall")
    return (f"post-failure progressive rate {rate_s} (share of chunks starting at or after the recorded "
            f"failure_step called progressive; {summary_dict['episodes']} failed episodes), failure-critical "
            f"recall {'–' if rec is None else f'{rec:.2f}'}")


def markdown(summary_dict: dict[str, Any] | None) -> list[str]:
    """The headline and the per-mode table as Markdown lines (the viewer's dataset summary)."""
    lines = [headline(summary_dict)]
    if not summary_dict:
        return lines
    lines += ["", "| failure mode | position | chunks | progressive | failure-critical | indeterminate | recall |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for mode, per in summary_dict["modes"].items():
        for i, pos in enumerate(p for p in POSITIONS if p in per):
            v = per[pos]
            rec = per.get("recall")
            lines.append(f"| {mode if i == 0 else ''} | {pos} | {v['chunks']} | " + " | ".join(
                f"{v[c]:.2f}" for c in FAILED_CLASSES) + f" | {'' if i or rec is None else f'{rec:.2f}'} |")
    return lines
