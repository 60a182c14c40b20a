"""The review's running numbers: Cohen's kappa between the person and the scorer, and the review status counts.

Kappa is `carf audit`'s measure (``audit/agreement.py``) over the annotated chunks of the failed
episodes (the latest annotation wins), the person's class against the class the scorer gave the chunk
(``scores.segment_class``, the thresholds `carf score` ran with). Episodes accepted as they are add
no chunks: accepting says nothing about a threshold pair other than the one in use.
"""

from __future__ import annotations

import polars as pl

from carf_data.audit import agreement
from carf_data.core import schema as S
from carf_data.review.data import Scored
from carf_data.score import segments


def agreement_now(scored: Scored, annotations: pl.DataFrame) -> dict:
    """kappa, agreement (None when undefined), chunks and episodes annotated."""
    chunks = agreement.annotated_chunks(scored.scores, annotations)
    out = {"chunks": len(chunks), "episodes": chunks[S.EPISODE_ID].n_unique() if len(chunks) else 0}
    if len(chunks):
        scorer = chunks[S.SEGMENT_CLASS].replace_strict(segments.CODE, return_dtype=pl.Int8).to_numpy()
        m = agreement.measures(agreement.confusion(agreement.person_codes(chunks), scorer))
        out.update(kappa=m["kappa"], agreement=m["agreement"])
    else:
        out.update(kappa=None, agreement=None)
    return out

