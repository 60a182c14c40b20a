"""The curated set: the chunks a policy trains on, with a person's corrections over the scorer's classes.

``segments.curated_frame`` drops the indeterminate chunks; ``annotations.overridden`` puts a person's class
where an annotation covers a chunk. The score stage writes the result as the ``curated`` table, a group of
episodes at a time; :func:`merged_summary` adds the groups' summaries up to the whole's.
"""

from __future__ import annotations

import polars as pl

from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.score import segments


def curated_table(ds: Dataset, scores: pl.DataFrame, ann: pl.DataFrame | None = None) -> tuple[pl.DataFrame, dict]:
    """The `curated` table from the scorer's ``scores`` and the dataset's annotations (``ann``: read here
    when None), and a summary for the score stage's metrics: chunks annotated, chunks whose class the
    annotations changed, and the annotations that match no scored chunk (an episode re-ingested shorter,
    or not scored). Scores taken part by part (whole episodes each) give summaries that :func:`merged_summary`
    adds up to the whole's."""
    ann = annotations.read(ds) if ann is None else ann
    if ann.is_empty():
        return segments.curated_frame(scores), {"annotations": 0, "chunks": 0, "changed": 0, "unmatched": []}
    df = annotations.overridden(scores, ann)
    changed = int((df[S.SEGMENT_CLASS] != scores[S.SEGMENT_CLASS]).sum())
    scored = set(scores[S.EPISODE_ID].unique().to_list())
    unmatched = [int(i) for i, e in ann.select(S.ANNOTATION_ID, S.EPISODE_ID).iter_rows() if e not in scored]
    return segments.curated_frame(df), {"annotations": len(ann), "changed": changed, "unmatched": unmatched,
                                        "chunks": int((df[S.LABEL_SOURCE] == S.FROM_ANNOTATION).sum())}


def merged_summary(parts: list[dict]) -> dict:
    """The summary of :func:`curated` over the whole from those of its parts: counts add up, and an
    annotation is unmatched when no part matched it."""
    if not parts:
        return {"annotations": 0, "chunks": 0, "changed": 0, "unmatched": []}
    unmatched = set(parts[0]["unmatched"])
    for p in parts[1:]:
        unmatched &= set(p["unmatched"])
    return {"annotations": parts[0]["annotations"], "changed": sum(p["changed"] for p in parts),
            "unmatched": sorted(unmatched), "chunks": sum(p["chunks"] for p in parts)}
