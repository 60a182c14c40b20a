"""The dataset recording: the histogram, class counts per episode, the segment list and a summary."""

from __future__ import annotations

import numpy as np
import polars as pl
import rerun as rr

from carf_data.core import schema as S
from carf_data.view.data import PERSON_CLASS, ViewData
from carf_data.view.paths import (
    DATASET_COUNTS,
    DATASET_DISAGREEMENTS,
    DATASET_SEGMENTS,
    DATASET_SUMMARY,
    EPISODE_TIMELINE,
)
from carf_data.view.recording import log_static
from carf_data.view.style import CLASS_RGBA, class_colors, span


def log_dataset(rec: rr.RecordingStream, data: ViewData, drawing: list[tuple[str, rr.AsComponents]]) -> None:
    """Histogram, class counts per episode (on the ``episode`` timeline), the segment list, a summary."""
    log_static(rec, drawing)
    ids = data.episodes[S.EPISODE_ID].to_list()
    index = {e: i for i, e in enumerate(ids)}
    counts = (data.scores.group_by(S.EPISODE_ID, S.SEGMENT_CLASS).len()
              .pivot(on=S.SEGMENT_CLASS, index=S.EPISODE_ID, values="len"))
    counts = pl.DataFrame({S.EPISODE_ID: ids}).join(counts, on=S.EPISODE_ID, how="left").fill_null(0)
    ep_t = [rr.TimeColumn(EPISODE_TIMELINE, sequence=np.arange(len(ids)))]
    for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE):
        if c not in counts.columns:
            continue
        path = f"{DATASET_COUNTS}/{c}"
        rec.log(path, rr.SeriesLines(colors=CLASS_RGBA[c], names=f"{c} chunks", widths=2.0), static=True)
        rec.send_columns(path, ep_t, rr.Scalars.columns(scalars=counts[c].to_numpy().astype(np.float64)))
    seg = data.segments.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS).sort(S.EPISODE_ID, S.START_STEP)
    if len(seg):
        e, a, b = seg[S.EPISODE_ID].to_list(), seg[S.START_STEP].to_list(), seg[S.END_STEP].to_list()
        c, m = seg[S.SEGMENT_CLASS].to_list(), seg[S.MEAN_IMPORTANCE].to_list()
        text = [f"{ei} · {ci} · {span(ai, bi)} · mean g {mi:+.3f}" for ei, ai, bi, ci, mi in zip(e, a, b, c, m, strict=True)]
        rec.send_columns(DATASET_SEGMENTS, [rr.TimeColumn(EPISODE_TIMELINE, sequence=[index[x] for x in e])],
                         rr.TextLog.columns(text=text, level=c, color=class_colors(np.asarray(c, object))))
    rec.log(DATASET_SUMMARY, rr.TextDocument(_summary_markdown(data, counts), media_type="text/markdown"),
            static=True)
    if data.has_annotations:
        rec.log(DATASET_DISAGREEMENTS, rr.TextDocument(disagreement_markdown(data.scores), media_type="text/markdown"),
                static=True)


def disagreements(scores: pl.DataFrame) -> pl.DataFrame:
    """Runs of consecutive annotated chunks whose person and scorer classes differ (one pair per run):
    episode_id, start_step, end_step (exclusive), person, scorer, chunks."""
    df = scores.filter(pl.col(PERSON_CLASS).is_not_null() & (pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
                       & (pl.col(PERSON_CLASS) != pl.col(S.SEGMENT_CLASS))).sort(S.EPISODE_ID, S.START_STEP)
    keys = (S.EPISODE_ID, PERSON_CLASS, S.SEGMENT_CLASS)
    new = pl.any_horizontal([pl.col(k) != pl.col(k).shift(1) for k in keys] +
                            [pl.col(S.START_STEP) != pl.col(S.START_STEP).shift(1) + 1]).fill_null(True)
    return (df.with_columns(new.cum_sum().alias("_run")).group_by("_run", maintain_order=True)
            .agg(pl.col(S.EPISODE_ID).first(), pl.col(S.START_STEP).min(), (pl.col(S.START_STEP).max() + 1)
                 .alias(S.END_STEP), pl.col(PERSON_CLASS).first().alias("person"),
                 pl.col(S.SEGMENT_CLASS).first().alias("scorer"), pl.len().alias("chunks")).drop("_run"))


def disagreement_markdown(scores: pl.DataFrame, runs_per_episode: int = 6) -> str:
    """The table of where person and scorer disagree, per annotated episode."""
    mine = scores.filter(pl.col(PERSON_CLASS).is_not_null() & (pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS))
    runs = disagreements(scores)
    per = mine.group_by(S.EPISODE_ID).agg(pl.len().alias("annotated"), (pl.col(PERSON_CLASS) != pl.col(
        S.SEGMENT_CLASS)).sum().alias("disagree")).sort(S.EPISODE_ID)
    n, d = len(mine), int(per["disagree"].sum()) if len(per) else 0
    lines = ["# Person vs scorer", "",
             f"{n} chunks annotated in {len(per)} episodes; the scorer (at the thresholds shown) gives "
             f"{d} of them ({d / max(n, 1):.0%}) another class. Each episode's class lanes show both.", "",
             "| episode | annotated chunks | disagree | where (steps: person / scorer) |", "|---|---|---|---|"]
    for row in per.iter_rows(named=True):
        r = runs.filter(pl.col(S.EPISODE_ID) == row[S.EPISODE_ID])
        where = "; ".join(f"{a}–{b - 1}: {p} / {s}" for a, b, p, s in
                          r.select(S.START_STEP, S.END_STEP, "person", "scorer").head(runs_per_episode).iter_rows())
        if len(r) > runs_per_episode:
            where += f"; … {len(r) - runs_per_episode} more"
        lines.append(f"| {row[S.EPISODE_ID]} | {row['annotated']} | {row['disagree']} | {where or '–'} |")
    return "\n".join(lines)


def _summary_markdown(data: ViewData, counts: pl.DataFrame) -> str:
    thr = "; ".join(f"{k or 'all tasks'}: τ1 = {a:+.3f}, τ2 = {b:+.3f}" for k, (a, b) in data.thresholds.items())
    how = "re-classified from the stored g" if data.reclassified else "as `carf score` classified them"
    cols = [c for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE) if c in counts.columns]
    worst = counts.sort(S.FAILURE_CRITICAL if S.FAILURE_CRITICAL in cols else S.EPISODE_ID, descending=True)
    lines = [
        f"# {data.name}", "",
        f"{len(data.episodes)} episodes, thresholds {thr} ({how}).", "",
        "Each episode is a recording of its own (application `carf`, named after the episode): pick one in the "
        "recordings list on the left to see its importance, progress, gripper, camera and 3D path. The segment "
        "list here names the episode each segment belongs to.", "",
        "| episode | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols),
    ]
    for row in worst.head(50).iter_rows(named=True):
        lines.append(f"| {row[S.EPISODE_ID]} | " + " | ".join(str(row[c]) for c in cols) + " |")
    if len(worst) > 50:
        lines.append(f"| … {len(worst) - 50} more | " + " | ".join("" for _ in cols) + " |")
    lines += ["", "## Classes before / spanning / after the recorded failure_step", ""] + _position_lines(data)
    if data.blind_spot is not None:
        from carf_data.score import blind_spot

        lines += ["", "## Estimated blind spot", "", blind_spot.headline(data.blind_spot)]
    return "\n".join(lines)


def _position_lines(data: ViewData) -> list[str]:
    """failure_position's headline and per-mode table for the shown (failed) episodes, as shown."""
    from carf_data.score import failure_position

    sc = data.scores
    horizon = int(sc[S.PROGRESS_PRED].list.len()[0]) if len(sc) else 1
    return failure_position.markdown(failure_position.summary(sc, data.episodes, horizon))
