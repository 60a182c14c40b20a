"""Scoring part by part: the score stage's inference over the bank (``score.bank``), a group of whole
episodes at a time, each group written as one part of `scores`, `segments` and `curated` before the next
is predicted, so that no table of every chunk is ever held (issue 14).

What stays in memory for the metrics is the failed episodes' chunks without their H predictions
(episode, start step, importance, class), the successful ones' counts, and the held-out chunks' g.
The driver publishes the parts in one manifest save (score._publish); parts of a run that stops before
then are unlisted files, which the next run's sweep deletes.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl

from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.executor import cluster
from carf_data.score import bank as score_bank
from carf_data.score import chunks, detection, segments
from carf_data.score.bank import Bank
from carf_data.score.curated import curated_table, merged_summary

GROUP_ROWS = 65536  # chunks per part (whole episodes: a part ends at the first episode end past this)
LEAN = (S.EPISODE_ID, S.START_STEP, S.IMPORTANCE, S.SEGMENT_CLASS)


def per_row(frame: pl.DataFrame, ths: dict[str, dict[str, float]], task_col: str = S.TASK):
    task = frame[task_col].fill_null("")
    t1 = task.replace_strict({t: v["tau1"] for t, v in ths.items()}, return_dtype=pl.Float64).to_numpy()
    t2 = task.replace_strict({t: v["tau2"] for t, v in ths.items()}, return_dtype=pl.Float64).to_numpy()
    return t1, t2


def classified(scores: pl.DataFrame, episodes: pl.DataFrame, ths) -> pl.DataFrame:
    """`scores` with segment_class recomputed from importance and the per-task thresholds."""
    meta = episodes.select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""), S.SUCCESS)
    df = scores.drop(S.SEGMENT_CLASS, strict=False).join(meta, on=S.EPISODE_ID, how="left", maintain_order="left")
    t1, t2 = per_row(df, ths)
    codes = segments.classify_codes(df[S.IMPORTANCE].to_numpy(), t1, t2, df[S.SUCCESS].fill_null(False).to_numpy())
    return df.with_columns(pl.Series(S.SEGMENT_CLASS, segments.class_names(codes), dtype=pl.String)).select(
        S.SCHEMAS[S.SCORES].names)


def class_summary(scores: pl.DataFrame) -> pl.DataFrame:
    """Chunks and episodes per class (every class of S.CLASSES, in order)."""
    agg = scores.group_by(S.SEGMENT_CLASS).agg(pl.len().alias("chunks"), pl.col(S.EPISODE_ID).n_unique().alias("episodes"))
    order = pl.DataFrame({S.SEGMENT_CLASS: list(S.CLASSES)})
    return order.join(agg, on=S.SEGMENT_CLASS, how="left").fill_null(0).rename({S.SEGMENT_CLASS: "class"})


@dataclass
class Scored:
    parts: dict[str, list[str]] = field(default_factory=lambda: {S.SCORES: [], S.SEGMENTS: [], S.CURATED: []})
    failed: pl.DataFrame | None = None  # LEAN columns of the failed episodes' chunks
    success_chunks: int = 0
    success_episodes: int = 0
    g: np.ndarray | None = None  # per held-out row (np.flatnonzero(val_all)), its chunk's predicted g
    split_mse: dict[str, float | None] = field(default_factory=dict)
    annotations: dict[str, Any] = field(default_factory=dict)


def summary(scored: Scored) -> pl.DataFrame:
    s = class_summary(scored.failed)
    return s.with_columns(
        pl.when(pl.col("class") == S.SUCCESS_CLASS).then(scored.success_chunks).otherwise(pl.col("chunks"))
        .cast(pl.UInt32).alias("chunks"),
        pl.when(pl.col("class") == S.SUCCESS_CLASS).then(scored.success_episodes).otherwise(pl.col("episodes"))
        .cast(pl.UInt32).alias("episodes"))


def groups(bank: Bank, rows: int | None = None) -> list[tuple[int, int]]:
    """Row ranges [a, b) of whole real episodes, about ``rows`` (GROUP_ROWS) chunks each."""
    rows = GROUP_ROWS if rows is None else rows
    real = bank.seqs.filter(pl.col("kind") == "episode")
    ends = (real["offset"] + real["len"]).to_numpy().astype(np.int64)
    out, a = [], 0
    for e in ends:
        if e - a >= rows:
            out.append((a, int(e)))
            a = int(e)
    if len(ends) and a < ends[-1]:
        out.append((a, int(ends[-1])))
    return out


class _SplitMSE:
    """Validation MSE of the held-out successful episodes and of their synthetic variants apart, with the
    MSE of the best constant (the mean training label), accumulated block by block. After a flipped
    window ends, a variant's inputs equal its source's while its label is 0: that part of the synthetic
    error cannot be learned, so the success-only number says more about the scorer's fit."""

    def __init__(self, label_mean: float):
        self.mean = label_mean
        self.sums = {k: [0.0, 0.0, 0] for k in ("success", "synthetic")}

    def add(self, name: str, pred: np.ndarray, target: np.ndarray) -> None:
        if len(pred):
            s = self.sums[name]
            s[0] += float(((pred.astype(np.float64) - target) ** 2).sum())
            s[1] += float(((target.astype(np.float64) - self.mean) ** 2).sum())
            s[2] += pred.size

    def result(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for name, (sse, cse, n) in self.sums.items():
            out[f"val_mse_{name}"] = sse / n if n else None
            out[f"constant_mse_{name}"] = cse / n if n else None
        return out


def frame(bank: Bank, a: int, b: int, pred: np.ndarray, episodes: pl.DataFrame, ths) -> pl.DataFrame:
    """The classified `scores` rows of bank rows a..b-1 (whole real episodes) from their predictions."""
    names = bank.seqs["name"].to_numpy()
    return classified(pl.DataFrame({
        S.EPISODE_ID: pl.Series(names[bank.seq[a:b]], dtype=pl.String),
        S.START_STEP: pl.Series(np.asarray(bank.start[a:b]), dtype=pl.Int32),
        S.PROGRESS_PRED: pl.Series(pred).cast(pl.List(pl.Float32)),
        S.IMPORTANCE: pl.Series(chunks.importance(pred), dtype=pl.Float32),
    }).with_columns(pl.lit("").alias(S.SEGMENT_CLASS)), episodes, ths)


def write_group(ds: Dataset, scores: pl.DataFrame, ann: pl.DataFrame, part: str | None = None
                ) -> tuple[dict[str, str], pl.DataFrame, dict]:
    """Write one group's scores, segments and curated parts (not yet listed); return their names, the
    group's LEAN rows of failed episodes, and its annotation summary (curated_table)."""
    curated, ann_summary = curated_table(ds, scores, ann)  # a person's classes override the scorer's
    tables = {S.SCORES: scores, S.SEGMENTS: segments.segments_frame(scores), S.CURATED: curated}
    names = {t: ds.write_part(t, df, part=part) for t, df in tables.items()}
    return names, scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS).select(LEAN), ann_summary


def discard(ds: Dataset, token: str) -> None:
    """Delete the unlisted parts a run named ``token`` wrote (a stopped or failed run's)."""
    for t in (S.SCORES, S.SEGMENTS, S.CURATED):
        folder = ds.table_dir(t)
        if folder.is_dir():
            for f in folder.glob(f"{token}-*.parquet"):
                if f.stem not in ds.parts(t):
                    f.unlink(missing_ok=True)


def score_group(ds_path: str, episode_ids: list[str], weights: dict, use_gripper: bool, horizon: int,
                objects: tuple[int, ...], camera_name: str | None, ths: dict, part: str) -> dict[str, Any]:
    """One group of episodes scored where it runs (a Ray task): read their steps from the dataset (a
    path this node sees), predict, and write the group's scores, segments and curated parts under the
    name ``part`` (a task re-run after its worker died writes the same files again); nothing is listed
    in the manifest here. The same arrays, the same batches and the same model as the local path give
    the same bytes."""
    from carf_data.score import scorer

    ds = Dataset.open(ds_path)
    episodes = ds.read(S.EPISODES)
    eps = episodes.filter(pl.col(S.EPISODE_ID).is_in(episode_ids))
    bank, _ = score_bank.build(ds, eps, use_gripper, horizon, objects, camera_name, synthetic=False)
    model = scorer.from_bytes(weights)
    pred = scorer.predict(model, bank.data(rows=np.arange(len(bank))))
    names, failed, ann_summary = write_group(ds, frame(bank, 0, len(bank), pred, episodes, ths),
                                             annotations.read(ds), part)
    return {"names": names, "failed": failed, "annotations": ann_summary, "success_chunks": len(bank) - len(failed)}


def score(ds: Dataset, bank: Bank, model: Any, episodes: pl.DataFrame, ths, val_all: np.ndarray,
          val_mask: np.ndarray, label_mean: float, progress: Any = None, ray: str | None = None,
          ray_retries: int = cluster.RETRIES, use_gripper: bool = True, objects: tuple[int, ...] = (),
          camera_name: str | None = None) -> Scored:
    """The held-out chunks first (their g for detection, the split MSE), then every real chunk group by
    group, each group's parts written before the next: here from ``bank``, or (``ray``, an address as
    in carf_data.executor.cluster) one Ray task per group (score_group), the driver collecting their parts."""
    from carf_data.score import scorer

    out = Scored()
    val_rows = np.flatnonzero(val_all)
    out.g = np.empty(len(val_rows), np.float32)
    syn_seq = (bank.seqs["kind"] == "synthetic").to_numpy()
    mse = _SplitMSE(label_mean)
    for s in range(0, len(val_rows), GROUP_ROWS):
        rows = val_rows[s:s + GROUP_ROWS]
        pred = scorer.predict(model, bank.data(rows=rows))
        out.g[s:s + len(rows)] = chunks.importance(pred)
        kept = val_mask[rows]
        target = bank.progress[bank.index_of(rows[kept])]
        syn = syn_seq[bank.seq[rows[kept]]]
        mse.add("success", pred[kept][~syn], target[~syn])
        mse.add("synthetic", pred[kept][syn], target[syn])
    out.split_mse = mse.result()

    spans = groups(bank)
    task = progress.add_task("scoring", total=len(spans)) if progress is not None else None
    results: list[dict[str, Any]] = []
    token = uuid.uuid4().hex[:8]  # this run's parts are <token>-<group>: a re-run task rewrites its own
    try:
        if ray is not None:
            names = bank.seqs["name"].to_numpy()
            weights = scorer.to_bytes(model)
            tasks = [(str(ds.path), names[bank.seq[a]:bank.seq[b - 1] + 1].tolist(), weights, use_gripper,
                      bank.horizon, objects, camera_name, ths, f"{token}-{k:05d}") for k, (a, b) in enumerate(spans)]
            with cluster.connected(ray) as r:
                results = cluster.run_tasks(r, score_group, tasks, retries=ray_retries,
                                            on_done=lambda i: progress.advance(task) if progress is not None else None)
        else:
            ann = annotations.read(ds)
            for k, (a, b) in enumerate(spans):
                pred = scorer.predict(model, bank.data(rows=np.arange(a, b)))
                names_, failed, ann_summary = write_group(ds, frame(bank, a, b, pred, episodes, ths), ann,
                                                          f"{token}-{k:05d}")
                results.append({"names": names_, "failed": failed, "annotations": ann_summary,
                                "success_chunks": (b - a) - len(failed)})
                if progress is not None:
                    progress.advance(task)
    except BaseException:
        discard(ds, token)  # nothing of a run that did not finish stays behind
        raise
    bank.release()
    for res in results:
        for t, name in res["names"].items():
            out.parts[t].append(name)
        out.success_chunks += res["success_chunks"]
    out.failed = (pl.concat([res["failed"] for res in results]) if results else
                  pl.from_arrow(S.SCHEMAS[S.SCORES].empty_table()).select(LEAN))
    out.success_episodes = int(episodes.filter(pl.col(S.SUCCESS).fill_null(False))[S.EPISODE_ID].is_in(
        bank.seqs[S.EPISODE_ID].implode()).sum())
    out.annotations = merged_summary([res["annotations"] for res in results])
    if not results:  # no episode scored: every annotation is unmatched
        out.annotations = curated_table(ds, pl.from_arrow(S.SCHEMAS[S.SCORES].empty_table()))[1]
    return out


def heldout_frame(bank: Bank, val_all: np.ndarray, g: np.ndarray, keep: np.ndarray) -> pl.DataFrame:
    """One row per held-out chunk: predicted g and the label gain, for detection metrics and the audit."""
    rows = np.flatnonzero(val_all)
    seq = bank.seq[rows]
    gain = np.empty(len(rows), np.float32)
    for s in range(0, len(rows), GROUP_ROWS):
        gain[s:s + GROUP_ROWS] = chunks.importance(bank.progress[bank.index_of(rows[s:s + GROUP_ROWS])])
    bank.release()
    seqs = bank.seqs
    kind = pl.Series(np.where((seqs["kind"] == "synthetic").to_numpy(), detection.KIND_SYNTHETIC,
                              detection.KIND_SUCCESS), dtype=pl.String)
    return pl.DataFrame({
        detection.KIND: kind.gather(seq),
        detection.SEQUENCE: seqs["name"].gather(seq),
        S.TASK: seqs[S.TASK].gather(seq),
        S.START_STEP: pl.Series(np.asarray(bank.start[rows]), dtype=pl.Int32),
        S.IMPORTANCE: pl.Series(g, dtype=pl.Float32),
        detection.LABEL_GAIN: pl.Series(gain, dtype=pl.Float32),
        detection.ONSET: seqs[detection.ONSET].gather(seq),
        detection.ONSET_LABEL: seqs[detection.ONSET_LABEL].gather(seq),
        detection.AMBIGUOUS: pl.Series(~keep[rows], dtype=pl.Boolean),
    })
