"""The estimated blind spot: how a scorer classifies a kind of failure it never saw (issue 27).

The post-failure progressive rate (``failure_position``) needs a recorded failure step, which real
failures do not have. What can be measured without one is how the scorer treats a failure *unlike
everything it was trained on*: hold out each synthetic kind k of the K kinds in `synthetic` in turn,
train a scorer on the same chunks as the scorer in use minus every variant of kind k, and let it score
the variants of kind k of the held-out successful episodes (the scorer in use never trained on them
either). Counted are their **post-perturbation chunks**: those that start at or after the variant's
onset and whose inputs differ from the source episode's (``bank.unambiguous``: a flip variant's chunks
after its window ends look exactly like the source and say nothing). Their labels are 0 throughout, so a
chunk called progressive there (g >= tau1 of its task) is progress read into the motions after a
failure the scorer was not taught: the error the post-failure progressive rate counts.

The **estimated blind spot** is the mean over the K kinds of that share (each kind one "mode", as the
held-out modes of ``benchmarks/blind_spot.py`` are; pooling chunks would let ``object_offset``, which
perturbs to the episode end, outweigh the windowed kinds). With a single kind (the paper's flips only)
nothing is left to train on but successful episodes, whose labels never drop: that scorer knows no
failure at all, so its rate would measure that, not the blind spot of the scorer in use, and no
estimate is given.

Cost: K extra scorers of ``EPOCHS`` epochs each (``ScoreConfig.blind_spot_epochs``), on the training
chunks of the others' kinds; nothing when the dataset has one kind. The held-out scorers' g of the
counted chunks are kept (``DS/scorer/blind_spot.parquet``), so a threshold change, the audit and the
viewer recompute the share without a model.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import polars as pl

from carf_data.core import schema as S
from carf_data.label import synthetic_kinds as SK
from carf_data.score import chunks, detection
from carf_data.score.bank import Bank
from carf_data.score.config import BLIND_SPOT_EPOCHS, ScorerConfig

KEY = "blind_spot"  # metrics.score[KEY], metrics.audit[KEY]
ESTIMATE = "estimated_blind_spot"
EPOCHS = BLIND_SPOT_EPOCHS  # training epochs of each held-out scorer (the scorer in use: ScorerConfig.epochs)
WARN_ABOVE = 0.2  # an estimate above this is a warning (checks.py)
FORMAT = 2  # bump when what the held-out scorers train on or are counted on changes
FILE = "blind_spot.parquet"  # the counted chunks' g, in DS/scorer/
META = "blind_spot.json"  # what they were computed with (fingerprint, kinds, epochs, seconds, reason)
KIND = "kind"


def present(kind_seq: np.ndarray) -> list[str]:
    """The kinds among ``kinds_of``'s, in the order of ``synthetic_kinds.KINDS``."""
    have = set(kind_seq.tolist())
    return [k for k in SK.KINDS if k in have] + sorted(k for k in have - set(SK.KINDS) if k is not None)


def kinds_of(bank: Bank) -> np.ndarray:
    """Per sequence of the bank: its synthetic kind (None for a real episode)."""
    syn = (bank.seqs["kind"] == "synthetic").to_numpy()
    names = bank.seqs["name"].to_list()
    return np.array([SK.kind_of(n) if s else None for n, s in zip(names, syn, strict=True)], dtype=object)


def no_estimate(kinds: list[str], held: int) -> str | None:
    """Why no estimate can be made (None: it can)."""
    if len(kinds) < 2:
        what = f"one synthetic kind ({kinds[0]})" if kinds else "no synthetic failures"
        return (f"{what}: holding it out leaves a scorer trained on successful episodes alone, which knows no "
                "failure at all, so its rate would not measure the scorer in use; add kinds with `carf label "
                "--kinds` (docs/method.md §2.7)")
    if not held:
        return "no held-out successful episodes (fewer than 2, or --val-share 0): nothing to count on"
    return None


def held_out_scores(bank: Bank, train_mask: np.ndarray, val_all: np.ndarray, keep: np.ndarray,
                    config: ScorerConfig, epochs: int, progress: Any = None) -> pl.DataFrame:
    """Train one scorer per kind without that kind's variants; the g it gives each counted chunk of the
    held-out variants of that kind: one row per chunk (kind, sequence, task, start_step, importance)."""
    from carf_data.score import scorer

    kind_seq = kinds_of(bank)
    kinds = present(kind_seq)
    onset = bank.seqs[detection.ONSET].fill_null(np.iinfo(np.int32).max).to_numpy()
    after = np.asarray(bank.start, np.int64) >= bank.per_row(onset)
    counted = val_all & keep & after
    cfg = replace(config, epochs=epochs)
    task = progress.add_task("blind spot: a scorer per held-out kind", total=len(kinds)) if progress is not None else None
    frames = []
    for k in kinds:
        of_kind = bank.per_row(kind_seq == k)
        rows = np.flatnonzero(counted & of_kind)
        train = train_mask & ~of_kind
        if len(rows) and train.any():
            model, _ = scorer.train_scorer(bank.data(train), None, cfg)
            g = chunks.importance(scorer.predict(model, bank.data(rows=rows)))
            seq = bank.seq[rows]
            frames.append(pl.DataFrame({
                KIND: pl.Series([k] * len(rows), dtype=pl.String),
                detection.SEQUENCE: bank.seqs["name"].gather(seq), S.TASK: bank.seqs[S.TASK].gather(seq),
                S.START_STEP: pl.Series(np.asarray(bank.start[rows]), dtype=pl.Int32),
                S.IMPORTANCE: pl.Series(g, dtype=pl.Float32)}))
        if progress is not None:
            progress.advance(task)
    bank.release()
    return pl.concat(frames) if frames else empty()


def empty() -> pl.DataFrame:
    return pl.DataFrame(schema={KIND: pl.String, detection.SEQUENCE: pl.String, S.TASK: pl.String,
                                S.START_STEP: pl.Int32, S.IMPORTANCE: pl.Float32})


def summary(frame: pl.DataFrame | None, ths: dict[str, dict[str, float]], kinds: list[str],
            reason: str | None = None, **extra) -> dict[str, Any]:
    """The JSON dict stored under :data:`KEY`: per held-out kind, its variants, counted chunks and the share
    called progressive at each task's tau1 (``ths``: task -> {"tau1", ...}); the estimate is their mean. A
    ``reason`` (or no counted chunk) gives an estimate of None with the reason."""
    out: dict[str, Any] = {ESTIMATE: None, "kinds": {}, "reason": reason, "warn_above": WARN_ABOVE, **extra}
    if reason is not None or frame is None:
        out["reason"] = reason or "not measured"
        return out
    tau1 = frame[S.TASK].fill_null("").replace_strict({t: v["tau1"] for t, v in ths.items()}, default=np.inf,
                                                      return_dtype=pl.Float64)
    df = frame.with_columns((pl.col(S.IMPORTANCE) >= tau1).alias("_prog"))
    per = {r[KIND]: r for r in df.group_by(KIND).agg(
        pl.len().alias("chunks"), pl.col(detection.SEQUENCE).n_unique().alias("variants"),
        pl.col("_prog").mean().alias(S.PROGRESSIVE)).iter_rows(named=True)}
    for k in kinds:
        r = per.get(k)
        out["kinds"][k] = ({"chunks": 0, "variants": 0, S.PROGRESSIVE: None} if r is None else
                           {"chunks": int(r["chunks"]), "variants": int(r["variants"]),
                            S.PROGRESSIVE: float(r[S.PROGRESSIVE])})
    rates = [v[S.PROGRESSIVE] for v in out["kinds"].values() if v[S.PROGRESSIVE] is not None]
    if rates:
        out[ESTIMATE] = float(np.mean(rates))
    else:
        out["reason"] = "no held-out variant has a post-perturbation chunk to count"
    return out


def headline(summary_dict: dict[str, Any] | None) -> str:
    """One line for the CLI, the audit report and the viewer."""
    if not summary_dict:
        return "estimated blind spot: not measured (run `carf score DS`)"
    est = summary_dict.get(ESTIMATE)
    if est is None:
        return f"estimated blind spot: none ({summary_dict.get('reason')})"
    per = _per_kind(summary_dict)
    return (f"estimated blind spot {est:.2f}: a scorer trained without one synthetic kind calls this share of that "
            f"kind's post-perturbation chunks progressive (mean over kinds; {per}){_two_kinds(summary_dict)}")


def _two_kinds(summary_dict: dict[str, Any]) -> str:
    """The caveat of an estimate from two kinds (carf's default where objects are named): each held-out scorer
    learns from the other kind alone, far weaker than the scorer in use, which has both; "" otherwise."""
    if len(summary_dict.get("kinds", {})) != 2:
        return ""
    return ("; with two kinds each held-out scorer learns from one kind alone, so the estimate reads high (it was "
            "3-4x the true post-failure rate on the two-kind sets measured: docs/method.md §2.7, 'Against the truth')")


def _per_kind(summary_dict: dict[str, Any]) -> str:
    return ", ".join(f"{k} {'–' if v[S.PROGRESSIVE] is None else f'{v[S.PROGRESSIVE]:.2f}'}"
                     for k, v in summary_dict["kinds"].items())


def warning(summary_dict: dict[str, Any] | None) -> str | None:
    """The warning of an estimate above WARN_ABOVE (None: no warning)."""
    est = (summary_dict or {}).get(ESTIMATE)
    if est is None or est <= WARN_ABOVE:
        return None
    return (f"estimated blind spot {est:.2f} (above {WARN_ABOVE:g}): held out, each synthetic kind's post-perturbation "
            f"chunks are called progressive this often ({_per_kind(summary_dict)}), "
            "so real failures unlike every kind may be too, and the attraction term would imitate them; add kinds "
            "(`carf label --kinds`, with the objects named in the mapping for object_offset) or check the segments "
            f"with `carf view DS`{_two_kinds(summary_dict)}")
