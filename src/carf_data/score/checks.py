"""Results of `carf score` that are probably wrong, said out loud: warnings kept with the metrics in
``carf.json`` (``metrics.score.warnings``) and printed by the CLI.

- **Episodes shorter than the chunk** (T < H): every chunk of such an episode is padded past its last
  step (``chunks.chunk_index``), so g measures at most T − 1 steps of progress and a failed episode's
  classes say little; a set of 3-to-5-step episodes with H = 16 is mostly padding.
- **A scorer that does not beat a constant**: the validation MSE at or above that of predicting the
  mean training label (``constant_mse``) means the predicted progress, and so the importance g and every
  segment class built on it, is no better than knowing nothing about the chunk.
"""

from __future__ import annotations

from typing import Any

import polars as pl

from carf_data.core import schema as S


def score_warnings(episodes: pl.DataFrame, horizon: int, metrics: dict[str, Any]) -> list[str]:
    """The warnings for one score run: ``episodes`` (the table), H, and the run's metrics (val/constant MSE)."""
    out = []
    scored = episodes.filter(pl.col(S.SUCCESS).is_not_null())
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
    return out
