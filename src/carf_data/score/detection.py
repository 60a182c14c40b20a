"""Held-out failure detection: numbers to judge a pair of thresholds by, not only the eye.

Measured on the successful episodes held out from scorer training and on their synthetic variants
(the scorer never saw them), and on real failed episodes that carry a recorded ``failure_step``:

recall
    share of failures whose *first* failure-critical chunk (g <= tau2) starts within H steps of the
    failure onset: |s_first - onset| <= H. The onset of a synthetic variant is its first perturbed
    step; of a real episode its ``failure_step``. A failure with no failure-critical chunk, or whose
    first one comes earlier (a false alarm) or later, is missed.
recall_drop
    the same, over the synthetic variants whose progress label actually drops at the onset (label
    just before the onset > 0). A flip during the flat start of subtask 1 leaves the label at 0, so
    there is nothing for a progress scorer to see there.
false_alarm
    share of held-out *successful* chunks called failure-critical (g <= tau2).
progressive_false_alarm
    share of held-out chunks (successful and synthetic) whose label gain is <= 0 but that are called
    progressive (g >= tau1): what tau1 is calibrated by.
progressive_recall
    share of held-out chunks whose label gain is > 0 that are called progressive.
heldout_failures, heldout_success_chunks
    how many synthetic failures recall is measured on, and how many successful chunks false alarm is:
    the sample sizes the warnings of ``checks.py`` and the audit report judge these shares by.

The two progressive measures skip the *ambiguous* synthetic chunks (after a flipped window, inputs
equal to the source episode's, label 0): their label gain says nothing the inputs could show.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from carf_data.core import schema as S

# Columns of the held-out table the score stage keeps with the scorer (DS/scorer/heldout.parquet).
KIND = "kind"  # "success" (a held-out successful episode) or "synthetic" (one of its variants)
SEQUENCE = "sequence"  # episode_id or variant_id
LABEL_GAIN = "label_gain"  # p_{t+H-1} - p_t of the labels (padded like the predictions)
ONSET = "onset"  # first perturbed step (synthetic), null for successful episodes
ONSET_LABEL = "onset_label"  # label just before the onset (0 when the onset is step 0)
AMBIGUOUS = "ambiguous"  # a synthetic chunk after the onset with no flipped step (see score._unambiguous)
KIND_SUCCESS, KIND_SYNTHETIC = "success", "synthetic"


def first_alarm(group: np.ndarray, start: np.ndarray, alarm: np.ndarray, num_groups: int) -> np.ndarray:
    """Start step of the first alarmed chunk of each group (-1 where none); rows in any order."""
    first = np.full(num_groups, np.iinfo(np.int64).max, np.int64)
    np.minimum.at(first, np.asarray(group, np.int64)[alarm], np.asarray(start, np.int64)[alarm])
    first[first == np.iinfo(np.int64).max] = -1
    return first


def detected(group: np.ndarray, start: np.ndarray, failure_critical: np.ndarray, onset: np.ndarray,
             horizon: int) -> np.ndarray:
    """Per group: its first failure-critical chunk starts within ``horizon`` steps of its onset."""
    first = first_alarm(group, start, failure_critical, len(onset))
    return (first >= 0) & (np.abs(first - np.asarray(onset, np.int64)) <= horizon)


def _share(mask: np.ndarray) -> float | None:
    return float(np.mean(mask)) if mask.size else None


def heldout_metrics(heldout: pl.DataFrame, tau1, tau2, horizon: int) -> dict[str, float | None]:
    """All held-out measures above for one pair (scalars, or arrays with one value per row of
    ``heldout``). A measure with nothing to measure is None."""
    g = heldout[S.IMPORTANCE].to_numpy()
    gain = heldout[LABEL_GAIN].to_numpy()
    tau1 = np.broadcast_to(np.asarray(tau1, np.float64), g.shape)
    tau2 = np.broadcast_to(np.asarray(tau2, np.float64), g.shape)
    fc = g <= tau2
    prog = g >= tau1
    is_syn = (heldout[KIND] == KIND_SYNTHETIC).to_numpy()
    out: dict[str, float | None] = {"false_alarm": _share(fc[~is_syn]), "heldout_success_chunks": int((~is_syn).sum())}
    # Variants without a perturbed step (none expected) have no onset to detect.
    syn = heldout.with_columns(pl.Series("_fc", fc)).filter(
        (pl.col(KIND) == KIND_SYNTHETIC) & pl.col(ONSET).is_not_null()).with_columns(
        pl.col(SEQUENCE).rank("dense").cast(pl.Int64).alias("_g") - 1)
    if len(syn):
        per = syn.group_by("_g").agg(pl.col(ONSET).first(), pl.col(ONSET_LABEL).first()).sort("_g")
        hit = detected(syn["_g"].to_numpy(), syn[S.START_STEP].to_numpy(), syn["_fc"].to_numpy(),
                       per[ONSET].to_numpy(), horizon)
        out["recall"] = _share(hit)
        out["recall_drop"] = _share(hit[per[ONSET_LABEL].fill_null(0.0).to_numpy() > 0])
        out["heldout_failures"] = len(per)
    else:
        out["recall"] = out["recall_drop"] = None
        out["heldout_failures"] = 0
    clear = ~heldout[AMBIGUOUS].to_numpy() if AMBIGUOUS in heldout.columns else np.ones(len(g), bool)
    out["progressive_false_alarm"] = _share(prog[clear & (gain <= 0)])
    out["progressive_recall"] = _share(prog[clear & (gain > 0)])
    return out


def real_recall(scores: pl.DataFrame, episodes: pl.DataFrame, horizon: int) -> tuple[float | None, int]:
    """Recall on real failed episodes that record a ``failure_step``: (share detected, how many)."""
    eps = episodes.filter((pl.col(S.SUCCESS) == False) & pl.col(S.FAILURE_STEP).is_not_null())  # noqa: E712
    if not len(eps):
        return None, 0
    eps = eps.select(S.EPISODE_ID, S.FAILURE_STEP).with_row_index("_g")
    sc = scores.join(eps, on=S.EPISODE_ID, how="inner")
    hit = detected(sc["_g"].to_numpy(), sc[S.START_STEP].to_numpy(),
                   (sc[S.SEGMENT_CLASS] == S.FAILURE_CRITICAL).to_numpy(), eps[S.FAILURE_STEP].to_numpy(), horizon)
    return _share(hit), len(eps)
