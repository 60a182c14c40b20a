"""The `score` stage: train (or reuse) the progress scorer, score every chunk of every episode, classify
the chunks of failed episodes, and write `scores`, `segments` and `curated` (paper section III-B/C).

    steps + labels + synthetic ──▶ scorer/ (safetensors + config.json + heldout.parquet)
                               ──▶ scores (p_hat, g, class per chunk) ──▶ segments, curated

Observation at step t: the `state` vector concatenated with `gripper` (so the scorer sees the flips of
the synthetic failures). A synthetic variant takes its state from the source episode's `steps` and its
gripper and action from `synthetic`.

Three paths, cheapest first:
1. nothing changed (same inputs, same config): nothing is written;
2. only the thresholds changed: the chunks are re-classified from the stored `scores` (no model, no
   step data; well under a second);
3. otherwise the scorer is trained, or reused from ``DS/scorer/`` when its inputs and config are those it
   was trained with (``retrain=True`` forces training), and every chunk is scored.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset, atomic_write_bytes, fingerprint
from carf_data.score import bank as score_bank
from carf_data.score import blind_spot, detection, failure_position, segments, thresholds
from carf_data.score import checks as score_checks
from carf_data.score import parts as score_parts
from carf_data.score.config import IMAGE_SIZE, ScoreConfig, ScorerConfig, default_object_state
from carf_data.score.curated import curated_table

SCORER_DIR = "scorer"
HELDOUT_FILE = "heldout.parquet"
STAGE = "score"
SCORER_FORMAT = 2  # bump when what the scorer is trained or validated on changes (forces retraining)


@dataclass
class ScoreResult:
    path: str  # what ran: "unchanged", "reclassified" or "scored"
    trained: bool
    thresholds: dict[str, dict[str, float]]  # task -> {"K", "tau1", "tau2"}
    metrics: dict[str, Any]
    summary: pl.DataFrame  # class, chunks, episodes
    notices: list[str]
    seconds: float
    outputs: dict[str, str]
    # Class shares before / spanning / after each recorded failure_step (failure_position.summary);
    # None when no failed episode records one. Stored in the stage record under failure_position.KEY.
    failure_position: dict[str, Any] | None = None


# ---- inputs ------------------------------------------------------------------------------------
def _objects(ds: Dataset) -> tuple[int, ...]:
    """The state index of each object's x, as `carf label --objects` recorded them."""
    st = ds.stage("label") or {}
    return tuple(int(i) for i in st.get("config", {}).get("objects") or ())


def resolved(ds: Dataset, config: ScoreConfig) -> ScoreConfig:
    """``config`` with ``object_state`` filled in where it is None (default_object_state of the label stage's
    kinds and objects): what the stage records and fingerprints."""
    if config.object_state is not None:
        return config
    kinds = ((ds.stage("label") or {}).get("config") or {}).get("kinds") or ()
    return replace(config, object_state=default_object_state(tuple(kinds), _objects(ds)))


def _split(episodes: pl.DataFrame, share: float, seed: int) -> set[str]:
    """The held-out successful episodes: per task, a seeded ``share`` of them (at least one, never all),
    so that every task's thresholds can be audited."""
    ok = episodes.filter(pl.col(S.SUCCESS).fill_null(False)).select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""))
    held: set[str] = set()
    for _, part in sorted(ok.group_by(S.TASK), key=lambda kv: kv[0]):
        ids = part[S.EPISODE_ID].sort().to_list()
        n = len(ids)
        if n < 2 or share <= 0:
            continue
        k = min(n - 1, max(1, int(round(share * n))))
        held |= {ids[i] for i in np.random.default_rng(seed).permutation(n)[:k]}
    return held


# ---- outputs -----------------------------------------------------------------------------------
def _thresholds(episodes: pl.DataFrame, ds: Dataset, tau1, tau2, c1, c2) -> dict[str, dict[str, float]]:
    ks = thresholds.task_num_subtasks(episodes)
    if episodes[S.NUM_SUBTASKS].null_count() == len(episodes) and ds.has(S.SUBTASKS):
        # num_subtasks not filled in: count the subtask rows of each successful episode instead.
        counts = ds.read(S.SUBTASKS).group_by(S.EPISODE_ID).len().rename({"len": S.NUM_SUBTASKS})
        ks = thresholds.task_num_subtasks(episodes.drop(S.NUM_SUBTASKS).join(counts, on=S.EPISODE_ID, how="left"))
    tasks = episodes[S.TASK].fill_null("").unique().to_list()
    pairs = thresholds.task_thresholds({t: ks.get(t, 1) for t in tasks}, tau1, tau2, c1, c2)
    return {t: {"K": ks.get(t, 1), "tau1": p[0], "tau2": p[1]} for t, p in sorted(pairs.items())}


def _metrics(scores: pl.DataFrame, episodes: pl.DataFrame, heldout: pl.DataFrame | None, ths, horizon: int,
             scorer_metrics: dict, summary: pl.DataFrame | None = None, blind: dict | None = None) -> dict[str, Any]:
    """The stage's metrics; ``scores`` may hold the failed episodes' chunks alone when ``summary`` (the
    classes' chunks and episodes over every chunk) is given; ``blind``: the estimated blind spot
    (blind_spot.summary)."""
    out: dict[str, Any] = {k: scorer_metrics.get(k) for k in (
        "val_mse", "constant_mse", "val_mse_success", "constant_mse_success", "val_mse_synthetic",
        "constant_mse_synthetic", "train_mse", "train_seconds", "train_chunks", "val_chunks")}
    if heldout is not None and len(heldout):
        t1, t2 = score_parts.per_row(heldout, ths)
        out.update(detection.heldout_metrics(heldout, t1, t2, horizon))
    out["real_recall"], out["real_failures_with_step"] = detection.real_recall(scores, episodes, horizon)
    failed = scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    out["class_fractions"] = {c: (float((failed[S.SEGMENT_CLASS] == c).mean()) if len(failed) else None)
                              for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE)}
    out["classes"] = {r["class"]: {"chunks": r["chunks"], "episodes": r["episodes"]}
                      for r in (score_parts.class_summary(scores) if summary is None else summary).iter_rows(named=True)}
    out["thresholds"] = ths
    out[blind_spot.KEY] = blind
    out["warnings"] = score_checks.score_warnings(episodes, horizon, out)  # probably-wrong results, said out loud
    return out


def _write(ds: Dataset, scores: pl.DataFrame, config: dict, fp: str, metrics: dict, position: dict | None,
           **extra) -> None:
    """Publish scores, segments and curated (one part each) with the stage record and metrics."""
    curated, metrics["annotations"] = curated_table(ds, scores)  # a person's classes override the scorer's
    tables = {S.SCORES: scores, S.SEGMENTS: segments.segments_frame(scores), S.CURATED: curated}
    _publish(ds, {t: [ds.write_part(t, df)] for t, df in tables.items()}, config, fp, metrics, position, **extra)


def _publish(ds: Dataset, parts: dict[str, list[str]], config: dict, fp: str, metrics: dict, position: dict | None,
             **extra) -> None:
    """List the written ``parts`` of scores, segments and curated in one manifest save, with the stage
    record (holding the failure-position shares under failure_position.KEY) and metrics; then delete
    the parts they replaced."""
    for t, names in parts.items():
        ds.set_parts(t, names)
    ds.manifest.setdefault("metrics", {})[STAGE] = metrics
    ds.record_stage(STAGE, config, fp, **{failure_position.KEY: position}, **extra)
    for t, names in parts.items():
        ds.sweep(t, keep=names)


def _stage_config(config: ScoreConfig, ths: dict) -> dict[str, Any]:
    tau1 = {v["tau1"] for v in ths.values()}
    tau2 = {v["tau2"] for v in ths.values()}
    return {
        "scorer": asdict(config.scorer), "use_gripper": config.use_gripper, "horizon": config.scorer.horizon,
        "object_state": config.object_state, "camera": config.camera,
        "drop_ambiguous_synthetic": config.drop_ambiguous_synthetic,
        "blind_spot": config.blind_spot, "blind_spot_epochs": config.blind_spot_epochs,
        "tau1_scale": config.tau1_scale, "tau2_scale": config.tau2_scale,
        "tau1_override": config.tau1, "tau2_override": config.tau2,
        # The effective pair: one float when every task shares it, else a task -> value mapping.
        "tau1": tau1.pop() if len(tau1) == 1 else {t: v["tau1"] for t, v in ths.items()},
        "tau2": tau2.pop() if len(tau2) == 1 else {t: v["tau2"] for t, v in ths.items()},
        "thresholds": ths,
    }


def stored_thresholds(ds: Dataset) -> dict[str, dict[str, float]] | None:
    """The per-task thresholds the last `carf score` ran with (None if it never ran)."""
    st = ds.stage(STAGE)
    return None if st is None else st["config"].get("thresholds")


def stored_config(ds: Dataset) -> ScoreConfig:
    """The ScoreConfig `carf score` last ran with (its defaults if it never ran)."""
    st = ds.stage(STAGE)
    if st is None:
        return ScoreConfig()
    c = st["config"]
    return ScoreConfig(scorer=ScorerConfig(**c["scorer"]), tau1=c.get("tau1_override"),
                       tau2=c.get("tau2_override"), tau1_scale=c.get("tau1_scale", thresholds.TAU1_SCALE),
                       tau2_scale=c.get("tau2_scale", thresholds.TAU2_SCALE), use_gripper=c.get("use_gripper", True),
                       object_state=c.get("object_state", False), camera=c.get("camera"),
                       drop_ambiguous_synthetic=c.get("drop_ambiguous_synthetic", True),
                       blind_spot=c.get("blind_spot", True),
                       blind_spot_epochs=c.get("blind_spot_epochs", blind_spot.EPOCHS))


def apply_thresholds(ds: Dataset, tau1: float, tau2: float, progress: Any = None) -> ScoreResult:
    """Re-run the stage with the scorer settings it last used and a new pair (for `carf audit --apply`):
    a re-classification of the stored scores while the scorer's inputs are unchanged."""
    return score_dataset(ds, replace(stored_config(ds), tau1=float(tau1), tau2=float(tau2)), progress=progress)


def read_heldout(ds: Dataset) -> pl.DataFrame | None:
    path = ds.subpath(SCORER_DIR, HELDOUT_FILE)
    return pl.read_parquet(path, glob=False) if path.is_file() else None  # a DS path may hold [ ] * ?


def read_blind_spot(ds: Dataset) -> tuple[pl.DataFrame | None, dict | None]:
    """The held-out-kind scorers' g of the counted chunks and what they were computed with (blind_spot.META);
    (None, None) when `carf score` never estimated it."""
    meta_path, path = ds.subpath(SCORER_DIR, blind_spot.META), ds.subpath(SCORER_DIR, blind_spot.FILE)
    if not meta_path.is_file():
        return None, None
    meta = json.loads(meta_path.read_text())
    return (pl.read_parquet(path, glob=False) if path.is_file() else None), meta


def blind_spot_at(ds: Dataset, ths: dict[str, dict[str, float]], check_stage: bool = True) -> dict | None:
    """The estimated blind spot at the per-task thresholds ``ths`` (no model: from the stored g), or None
    when it was never estimated (the audit's pairs, the viewer's thresholds). ``check_stage``: None as well
    when the last `carf score` ran with --no-blind-spot or with another scorer than the estimate's."""
    frame, meta = read_blind_spot(ds)
    if meta is None:
        return None
    st = ds.stage(STAGE) if check_stage else None
    if st is not None and (not st["config"].get("blind_spot", True)
                           or meta.get("scorer_fingerprint") != st.get("scorer_fingerprint")):
        return None
    return blind_spot.summary(frame, ths, meta.get("kinds", []), meta.get("reason"), epochs=meta.get("epochs"),
                              seconds=meta.get("seconds"))


def _estimate(ds: Dataset, config: ScoreConfig, bs_fp: str | None, scorer_fp: str, bank, train_mask, val_all, keep, held,
              ths, progress, retrain: bool) -> dict:
    """The estimated blind spot of this run: recomputed from the stored g when its fingerprint matches (and
    not ``retrain``), else K held-out-kind scorers are trained (blind_spot.held_out_scores) and their g stored."""
    if not config.blind_spot:
        return blind_spot.summary(None, ths, [], "off (`carf score --no-blind-spot`)")
    frame, meta = read_blind_spot(ds)
    if retrain or meta is None or meta.get("fingerprint") != bs_fp:
        kinds = blind_spot.present(blind_spot.kinds_of(bank))
        reason = blind_spot.no_estimate(kinds, len(held))
        t0 = time.perf_counter()
        frame = None if reason else blind_spot.held_out_scores(bank, train_mask, val_all, keep, config.scorer,
                                                               config.blind_spot_epochs, progress)
        meta = {"fingerprint": bs_fp, "scorer_fingerprint": scorer_fp, "kinds": kinds, "reason": reason, "epochs": config.blind_spot_epochs,
                "seconds": None if reason else time.perf_counter() - t0}
        scorer_dir = ds.subpath(SCORER_DIR)
        scorer_dir.mkdir(parents=True, exist_ok=True)
        buf = pa.BufferOutputStream()
        pq.write_table((blind_spot.empty() if frame is None else frame).to_arrow(), buf, compression="zstd")
        atomic_write_bytes(scorer_dir / blind_spot.FILE, buf.getvalue().to_pybytes())
        atomic_write_bytes(scorer_dir / blind_spot.META, json.dumps(meta, indent=2, sort_keys=True).encode())
    return blind_spot_at(ds, ths, check_stage=False)


def reclassify(ds: Dataset, tau1: float | None = None, tau2: float | None = None) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(scores, segments) re-classified from the stored `scores` with new thresholds: pure (no writes, no
    model). A threshold left None keeps the value `carf score` last used for each task (or the default
    formula if it never recorded one)."""
    if not ds.has(S.SCORES):
        raise CarfError("has no scores yet", path=str(ds.path), hint="run `carf score DS` first")
    episodes = ds.read(S.EPISODES)
    ths = _thresholds(episodes, ds, None, None, thresholds.TAU1_SCALE, thresholds.TAU2_SCALE)
    for task, v in (stored_thresholds(ds) or {}).items():
        if task in ths:
            ths[task].update(tau1=v["tau1"], tau2=v["tau2"])
    for v in ths.values():
        v["tau1"] = v["tau1"] if tau1 is None else float(tau1)
        v["tau2"] = v["tau2"] if tau2 is None else float(tau2)
        thresholds.check_pair(v["tau1"], v["tau2"])
    scores = score_parts.classified(ds.read(S.SCORES), episodes, ths)
    return scores, segments.segments_frame(scores)


# ---- the stage ---------------------------------------------------------------------------------
def score_dataset(ds: Dataset, config: ScoreConfig = ScoreConfig(), retrain: bool = False,
                  progress: Any = None) -> ScoreResult:
    """Run the score stage on ``ds``; ``progress`` is an optional rich Progress for the long parts."""
    from carf_data.score import scorer  # torch: imported only when the stage runs

    t_start = time.perf_counter()
    ds.require_stage("label", S.LABELS, "labelled: the scorer trains on progress labels",
                     "labels are stale (the episodes changed after `carf label`)")
    config = resolved(ds, config)
    episodes = ds.read(S.EPISODES)
    notices: list[str] = []
    n_unknown = episodes[S.SUCCESS].null_count()
    if n_unknown:
        notices.append(f"{n_unknown} episode(s) without a success label are not scored")
    success_ids = episodes.filter(pl.col(S.SUCCESS).fill_null(False))[S.EPISODE_ID].sort().to_list()
    n_failed = int((episodes[S.SUCCESS] == False).sum())  # noqa: E712
    if not success_ids:
        raise CarfError("has no successful episodes: the scorer learns from successful episodes and their synthetic "
                        "variants, so it cannot be trained", path=str(ds.path),
                        hint="add successful demonstrations, or fix where labels come from ([labels] in the mapping, "
                             "then re-run `carf ingest`)")
    if n_failed == 0:
        notices.append("no failed episodes: the scorer is trained, but there is nothing to classify")
    ths = _thresholds(episodes, ds, config.tau1, config.tau2, config.tau1_scale, config.tau2_scale)
    lone = sorted(set(episodes[S.TASK].fill_null("")) - set(
        episodes.filter(pl.col(S.SUCCESS).fill_null(False))[S.TASK].fill_null("")))
    if lone:
        notices.append(f"task(s) {', '.join(t or '(none)' for t in lone)} have no successful episode: K = 1 is "
                       "assumed for their thresholds, and the scorer has seen none of their motions")
    horizon = config.scorer.horizon
    objects = _objects(ds) if config.object_state else ()
    if config.object_state and not objects:
        raise CarfError("--object-state needs the objects' state indices, and `carf label` was given none",
                        path=str(ds.path), hint="run `carf label DS --objects I,..` (the index of each object's x)")
    input_fp = ds.table_fingerprint(S.EPISODES, S.STEPS, S.LABELS, S.SYNTHETIC)
    scorer_fp = fingerprint({"inputs": input_fp, "scorer": asdict(config.scorer), "use_gripper": config.use_gripper,
                             "drop_ambiguous_synthetic": config.drop_ambiguous_synthetic, "format": SCORER_FORMAT,
                             **({"objects": list(objects)} if objects else {}),
                             **({"camera": config.camera, "frames": ds.table_fingerprint(S.frames_table(config.camera)),
                                 "image_size": IMAGE_SIZE} if config.camera else {})})
    stage_cfg = _stage_config(config, ths)
    bs_fp = (fingerprint({"scorer": scorer_fp, "epochs": config.blind_spot_epochs, "format": blind_spot.FORMAT})
             if config.blind_spot else None)
    stage_fp = fingerprint({"scorer": scorer_fp, "thresholds": ths, "annotations": annotations.fingerprint(ds),
                            "blind_spot": bs_fp})
    outputs = {"scorer": str(ds.subpath(SCORER_DIR)), **{t: str(ds.table_dir(t)) for t in (S.SCORES, S.SEGMENTS, S.CURATED)}}
    prev = ds.stage(STAGE)
    have_tables = all(ds.has(t) for t in (S.SCORES, S.SEGMENTS, S.CURATED))
    scorer_dir = ds.subpath(SCORER_DIR)  # confined: a DS/scorer symlink that leads out is refused before training
    scorer_cfg = scorer.read_config(scorer_dir)
    stored = dict(ds.manifest.get("metrics", {}).get(STAGE, {}))

    def result(path: str, trained: bool, scores: pl.DataFrame, metrics: dict, position: dict | None) -> ScoreResult:
        return ScoreResult(path, trained, ths, metrics, score_parts.class_summary(scores), notices, time.perf_counter() - t_start,
                           outputs, position)

    # The estimate needs the step data only when the stored one is not of this scorer (or was never made).
    blind_current = not config.blind_spot or (read_blind_spot(ds)[1] or {}).get("fingerprint") == bs_fp
    if not retrain and have_tables and prev and prev.get("scorer_fingerprint") == scorer_fp and blind_current:
        if ds.is_current(STAGE, stage_fp) and failure_position.KEY in prev:
            return result("unchanged", False, ds.read(S.SCORES, [S.EPISODE_ID, S.SEGMENT_CLASS]), stored,
                          prev[failure_position.KEY])
        # Only the thresholds changed: re-classify the stored importances (no model, no steps).
        scores = score_parts.classified(ds.read(S.SCORES), episodes, ths)
        blind = (blind_spot_at(ds, ths, check_stage=False) if config.blind_spot else
                 blind_spot.summary(None, ths, [], "off (`carf score --no-blind-spot`)"))
        metrics = _metrics(scores, episodes, read_heldout(ds), ths, horizon, stored, blind=blind)
        position = failure_position.summary(scores, episodes, horizon)
        _write(ds, scores, stage_cfg, stage_fp, metrics, position, scorer_fingerprint=scorer_fp)
        return result("reclassified", False, scores, metrics, position)

    bank, more = score_bank.build(ds, episodes, config.use_gripper, horizon, objects, config.camera)
    notices += more
    held = _split(episodes, config.scorer.val_share, config.scorer.seed)
    if not held:
        notices.append("no task has 2 successful episodes (or --val-share 0): no held-out validation or detection")
    seqs = bank.seqs
    # Held out: the chosen successful episodes and their variants (a variant's episode_id is its source).
    is_val_seq = seqs[S.EPISODE_ID].is_in(sorted(held)).to_numpy()
    is_train_seq = (seqs["kind"] == "synthetic").to_numpy() | seqs[S.SUCCESS].fill_null(False).to_numpy()
    is_train_seq &= ~is_val_seq
    keep = score_bank.unambiguous(bank) if config.drop_ambiguous_synthetic else np.ones(len(bank), bool)
    # Validation MSE on the kept chunks (what training optimises); detection on every held-out chunk.
    val_all = bank.per_row(is_val_seq)
    val_mask, train_mask = val_all & keep, bank.per_row(is_train_seq) & keep

    trained = False
    reuse = (not retrain and scorer_cfg is not None and scorer_cfg.get("fingerprint") == scorer_fp
             and (scorer_dir / scorer.WEIGHTS_FILE).is_file() and (scorer_dir / HELDOUT_FILE).is_file())
    if reuse:
        model, scorer_cfg = scorer.load(scorer_dir)
        scorer_metrics = scorer_cfg.get("metrics", {})
    else:
        task = progress.add_task("training the scorer", total=None) if progress is not None else None

        def on_batch(done: int, total: int) -> None:
            if progress is not None and (done % 50 == 0 or done == total):
                progress.update(task, completed=done, total=total)

        model, scorer_metrics = scorer.train_scorer(bank.data(train_mask), bank.data(val_mask) if val_mask.any() else None,
                                                    config.scorer, on_batch)
        trained = True

    # Score every chunk of every real episode, part by part, and the held-out synthetic variants (for detection).
    scored = score_parts.score(ds, bank, model, episodes, ths, val_all, val_mask,
                               scorer.mean_label(bank.data(train_mask)) if train_mask.any() else 0.0, progress,
                               ray=config.ray, ray_retries=config.ray_retries, use_gripper=config.use_gripper,
                               objects=objects, camera_name=config.camera)
    if trained:
        heldout = score_parts.heldout_frame(bank, val_all, scored.g, keep)
        scorer_metrics.update(scored.split_mse)
        scorer_dir.mkdir(parents=True, exist_ok=True)
        buf = pa.BufferOutputStream()
        pq.write_table(heldout.to_arrow(), buf, compression="zstd")
        atomic_write_bytes(scorer_dir / HELDOUT_FILE, buf.getvalue().to_pybytes())
        scorer.save(model, scorer_dir, {"fingerprint": scorer_fp, "scorer": asdict(config.scorer),
                                        "use_gripper": config.use_gripper, "objects": list(objects),
                                        "camera": config.camera,
                                        "metrics": scorer_metrics,
                                        "held_out_episodes": sorted(held)})
    else:
        heldout = read_heldout(ds)  # the reused scorer's, written when it was trained
    blind = _estimate(ds, config, bs_fp, scorer_fp, bank, train_mask, val_all, keep, held, ths, progress, retrain)
    del bank, keep, val_all, val_mask, train_mask
    summary = score_parts.summary(scored)
    metrics = _metrics(scored.failed, episodes, heldout, ths, horizon, scorer_metrics, summary, blind=blind)
    metrics["annotations"] = scored.annotations
    position = failure_position.summary(scored.failed, episodes, horizon)
    _publish(ds, scored.parts, stage_cfg, stage_fp, metrics, position, scorer_fingerprint=scorer_fp, trained=trained)
    return ScoreResult("scored", trained, ths, metrics, summary, notices, time.perf_counter() - t_start, outputs,
                       position)
