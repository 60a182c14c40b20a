"""How well a threshold pair agrees with what a person annotated (`carf audit`, issue 15).

The annotated chunks of failed episodes (those whose start an annotation covers; the latest wins,
see ``annotations.py``) each have a person's class y and an importance g. A pair (tau1, tau2) gives
each the scorer's class ŷ = progressive if g >= tau1, failure_critical if g <= tau2, else
indeterminate (paper eq. 8). Over the n annotated chunks, with C the 3 x 3 confusion matrix
(rows y, columns ŷ):

    precision_c = C[c, c] / sum_y C[y, c]      of the chunks the pair calls c, the share the person calls c
    recall_c    = C[c, c] / sum_ŷ C[c, ŷ]      of the chunks the person calls c, the share the pair calls c
    agreement   = p_o = trace(C) / n
    kappa       = (p_o - p_e) / (1 - p_e),     p_e = sum_c (row_c / n) (col_c / n)     (Cohen's kappa)

A measure whose denominator is 0 is None (the pair never says c, the person never says c, or
p_e = 1: both use one class only). Kappa is 0 for chance agreement and 1 for perfect agreement; it is
what ``carf audit --target annotations`` maximises under the false-alarm budget.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.score import segments

CLASSES = S.ANNOTATION_CLASSES
_CODES = np.array([segments.CODE[c] for c in CLASSES])
COLUMNS = ("kappa", "agreement", *(f"{m}_{c}" for c in CLASSES for m in ("precision", "recall")))


_POSITION = np.full(len(S.CLASSES), -1, np.int64)
_POSITION[_CODES] = np.arange(len(CLASSES))  # segments code -> position in CLASSES


def _index(codes: np.ndarray) -> np.ndarray:
    return _POSITION[np.asarray(codes, np.int64)]


def confusion(person: np.ndarray, scorer: np.ndarray) -> np.ndarray:
    """3 x 3 counts, rows = the person's class, columns = the scorer's (both as segments codes)."""
    k = len(CLASSES)
    return np.bincount(_index(person) * k + _index(scorer), minlength=k * k).reshape(k, k)


def measures(c: np.ndarray) -> dict[str, float | None]:
    """Kappa, agreement and per-class precision / recall of a confusion matrix (module docstring)."""
    n = int(c.sum())
    out: dict[str, float | None] = dict.fromkeys(COLUMNS)
    if n == 0:
        return out
    rows, cols = c.sum(1), c.sum(0)
    po = float(np.trace(c)) / n
    pe = float((rows * cols).sum()) / n**2
    out["agreement"] = po
    out["kappa"] = (po - pe) / (1 - pe) if pe < 1 else None
    for i, name in enumerate(CLASSES):
        out[f"precision_{name}"] = float(c[i, i]) / cols[i] if cols[i] else None
        out[f"recall_{name}"] = float(c[i, i]) / rows[i] if rows[i] else None
    return out


def sweep(g: np.ndarray, person: np.ndarray, tau1s: list[float], tau2s: list[float]) -> pl.DataFrame:
    """One row per pair with tau2 < tau1: the measures of the annotated chunks (``g``, ``person``
    as segments codes)."""
    rows = []
    for t1 in tau1s:
        for t2 in tau2s:
            if t2 < t1:
                scorer = segments.classify_codes(g, t1, t2)
                rows.append({"tau1": t1, "tau2": t2, **measures(confusion(person, scorer))})
    return pl.DataFrame(rows, schema={"tau1": pl.Float64, "tau2": pl.Float64, **dict.fromkeys(COLUMNS, pl.Float64)})


def annotated_chunks(failed: pl.DataFrame, annotations: pl.DataFrame) -> pl.DataFrame:
    """The chunks of ``failed`` (episode_id, start_step, importance, ...) that an annotation covers,
    with the person's class as ``class`` (the latest annotation wins)."""
    from carf_data.annotate.annotations import resolve  # the one rule for which annotation covers a chunk

    if annotations.is_empty():
        return failed.head(0).with_columns(pl.lit(None, pl.String).alias(S.CLASS))
    return resolve(failed, annotations).filter(pl.col(S.CLASS).is_not_null()).drop(S.ANNOTATION_ID)


def person_codes(chunks: pl.DataFrame) -> np.ndarray:
    return chunks[S.CLASS].replace_strict(segments.CODE, return_dtype=pl.Int8).to_numpy()


def recommend(table: pl.DataFrame, budget: float) -> dict | None:
    """The pair of highest kappa among those within the false-alarm budget (false alarm and
    progressive false alarm, where measured); ties: the lower false alarm, then the lower tau2 and
    tau1. None when no pair has a kappa. ``budget_met`` is False when no pair is within the budget
    (then the highest kappa of all is taken)."""
    t = table.filter(pl.col("kappa").is_not_null())
    if t.is_empty():
        return None
    within = (pl.col("false_alarm").is_null() | (pl.col("false_alarm") <= budget)) & (
        pl.col("progressive_false_alarm").is_null() | (pl.col("progressive_false_alarm") <= budget))
    ok = t.filter(within)
    pick = (ok if len(ok) else t).sort(["kappa", "false_alarm", "tau2", "tau1"], descending=[True, False, False, False],
                                       nulls_last=True)
    return {"tau1": float(pick["tau1"][0]), "tau2": float(pick["tau2"][0]), "budget_met": len(ok) > 0}
