"""Results of `carf score` that are probably wrong, said out loud: warnings kept with the metrics in
``carf.json`` (``metrics.score.warnings``) and printed by the CLI.

- **Episodes shorter than the chunk** (T < H): every chunk of such an episode is padded past its last
  step (``chunks.chunk_index``), so g measures at most T − 1 steps of progress and a failed episode's
  classes say little; a set of 3-to-5-step episodes with H = 16 is mostly padding.
- **A scorer that does not beat a constant**: the validation MSE at or above that of predicting the
  mean training label (``constant_mse``) means the predicted progress, and so the importance g and every
  segment class built on it, is no better than knowing nothing about the chunk.
- **No failed episodes**: the classes, the recall on real failures and the failure positions are
  empty; only the scorer's fit and its detection of synthetic failures can be judged, and
  `carf train --method carf` has nothing to repel.
- **An estimated blind spot above** ``blind_spot.WARN_ABOVE``: a scorer trained without one synthetic kind
  calls that kind's post-perturbation chunks progressive this often (``blind_spot``).
- **Few held-out samples**: held-out recall measured on fewer than ``MIN_HELDOUT_FAILURES`` synthetic
  failures (or false alarm on fewer than ``MIN_HELDOUT_CHUNKS`` successful chunks) is given with its
  Wilson 95 % interval, which is then too wide to choose thresholds by.
"""

from __future__ import annotations

from typing import Any

import polars as pl

from carf_data.core import schema as S
from carf_data.core.intervals import wilson_interval
from carf_data.score import blind_spot

MIN_HELDOUT_FAILURES = 20  # fewer held-out synthetic failures: recall is reported with a warning
MIN_HELDOUT_CHUNKS = 200  # fewer held-out successful chunks: false alarm is reported with a warning


def _share_with_interval(share: float, n: int) -> str:
    lo, hi = wilson_interval(round(share * n), n)
    return f"{share:.3g} (Wilson 95 % {lo:.2f} to {hi:.2f})"


def sample_warnings(failed_episodes: int, successful_episodes: int, metrics: dict[str, Any],
                    what: str = "carf score") -> list[str]:
    """Warnings, with their numbers, for figures that rest on few samples or on no failed episode at all
    (shared by `carf score` and `carf audit`)."""
    out = []
    if failed_episodes == 0:
        out.append(f"no failed episodes ({successful_episodes} successful): {what} can say how well the scorer "
                   "predicts progress and finds synthetic failures in held-out successful episodes, not which "
                   "chunks of a real failure are progressive or failure-critical (no classes, no recall on real "
                   "failures), and `carf train --method carf` has nothing to repel; add failed recordings labelled "
                   "as such (docs/mapping.md)")
    n, recall = metrics.get("heldout_failures"), metrics.get("recall")
    if n is not None and recall is not None and n < MIN_HELDOUT_FAILURES:
        out.append(f"held-out recall {_share_with_interval(recall, n)} rests on {n} synthetic failure(s) (fewer than "
                   f"{MIN_HELDOUT_FAILURES}): too few to choose thresholds by; more successful episodes, or "
                   "`carf label --variants N` with a larger N, give more")
    m, fa = metrics.get("heldout_success_chunks"), metrics.get("false_alarm")
    if m is not None and fa is not None and m < MIN_HELDOUT_CHUNKS:
        out.append(f"held-out false alarm {_share_with_interval(fa, m)} rests on {m} successful chunk(s) (fewer than "
                   f"{MIN_HELDOUT_CHUNKS})")
    return out


def score_warnings(episodes: pl.DataFrame, horizon: int, metrics: dict[str, Any]) -> list[str]:
    """The warnings for one score run: ``episodes`` (the table), H, and the run's metrics (val/constant MSE)."""
    out = []
    scored = episodes.filter(pl.col(S.SUCCESS).is_not_null())
    out += sample_warnings(int((scored[S.SUCCESS] == False).sum()), int(scored[S.SUCCESS].sum()), metrics)  # noqa: E712
    short = scored.filter(pl.col(S.NUM_STEPS) < horizon).sort(S.EPISODE_ID)
    if len(short):
        lo, hi = int(short[S.NUM_STEPS].min()), int(short[S.NUM_STEPS].max())
        out.append(f"{len(short)} of {len(scored)} episode(s) are shorter than the chunk (H = {horizon} steps): "
                   f"{lo}{'' if lo == hi else f' to {hi}'} steps (first: {short[S.EPISODE_ID][0]}); their chunks are "
                   "padded past the last step, so their importance and classes say little")
    for name, val, const in (("validation", "val_mse", "constant_mse"),
                             ("held-out successful episodes", "val_mse_success", "constant_mse_success")):
        v, c = metrics.get(val), metrics.get(const)
        if v is not None and c is not None and v >= c:
            out.append(f"the scorer does not beat a constant predictor on {name}: MSE {v:.4g} vs {c:.4g} for "
                       "predicting the mean label, so its importance and segment classes are no better than "
                       "chance; do not train on `curated` before fixing the data (longer or more episodes, a "
                       "state that shows the task's progress)")
            break
    if (w := blind_spot.warning(metrics.get(blind_spot.KEY))) is not None:
        out.append(w)
    return out
