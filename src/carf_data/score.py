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

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from carf_data import (
    annotations,
    camera,
    chunks,
    detection,
    failure_position,
    score_checks,
    segments,
    thresholds,
)
from carf_data import schema as S
from carf_data.errors import CarfError
from carf_data.scorer_config import ScorerConfig
from carf_data.store import Dataset, atomic_write_bytes, fingerprint

SCORER_DIR = "scorer"
HELDOUT_FILE = "heldout.parquet"
STAGE = "score"
SCORER_FORMAT = 2  # bump when what the scorer is trained or validated on changes (forces retraining)


@dataclass(frozen=True)
class ScoreConfig:
    """Everything `carf score` runs with; the CLI reads its defaults from here."""

    scorer: ScorerConfig = field(default_factory=ScorerConfig)
    tau1: float | None = None  # None: the default formula tau1 = c1 / K
    tau2: float | None = None  # None: the default formula tau2 = -c2 / K
    tau1_scale: float = thresholds.TAU1_SCALE
    tau2_scale: float = thresholds.TAU2_SCALE
    use_gripper: bool = True  # append `gripper` to the observation
    # Object-aware state: append, for each object `carf label --objects` names, its position minus the
    # end effector's (`ee_pos`), so "the object is in the hand" is one feature away (issue 16).
    object_state: bool = False
    # The scorer also sees this camera's frame of o_t through a small image encoder (scorer.ImageEncoder).
    camera: str | None = None
    # Train/validate without the synthetic chunks whose inputs equal their source's but whose label is 0
    # (after a flipped window ends): see _unambiguous.
    drop_ambiguous_synthetic: bool = True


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
def _require_labels(ds: Dataset) -> None:
    label = ds.stage("label")
    if label is None or not ds.has(S.LABELS):
        raise CarfError("is not labelled: the scorer trains on progress labels", path=str(ds.path),
                        hint="run `carf label DS` first")
    if ds.is_stale("label"):
        raise CarfError("labels are stale (the episodes changed after `carf label`)", path=str(ds.path),
                        hint="run `carf label DS` again")


def _flat(series: pl.Series, what: str, frame: pl.DataFrame, ids: str, path: str) -> np.ndarray:
    """(N, D) float32 from a list column, after checking every row has the same length D."""
    lens = series.list.len()
    if len(series) == 0:
        return np.zeros((0, 0), np.float32)
    sizes = frame.select(pl.col(ids), lens.alias("_d")).group_by("_d").agg(pl.col(ids).first(), pl.len())
    if len(sizes) > 1:
        sizes = sizes.sort("len", descending=True)
        d0, (d1, eid) = sizes["_d"][0], (sizes["_d"][1], sizes[ids][1])
        raise CarfError(f"{what} has {d1} values here but {d0} in the other episodes", path=path, episode=eid,
                        hint="ingest every episode with the same mapping, or leave this one out")
    d = int(lens[0])
    if d == 0:
        raise CarfError(f"{what} is empty", path=path, episode=str(frame[ids][0]), hint="check the mapping")
    # astype copies: polars hands out read-only buffers, torch wants writable ones.
    return series.explode().to_numpy().astype(np.float32).reshape(-1, d)


def _check_finite(x: np.ndarray, frame: pl.DataFrame, ids: str, what: str, path: str) -> None:
    bad = ~np.isfinite(x).all(1) if x.ndim == 2 else ~np.isfinite(x)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise CarfError(f"{what} holds NaN or inf at step {frame[S.STEP][row]}", path=path,
                        episode=str(frame[ids][row]), hint="fix or drop the episode, then re-ingest")


def _check_contiguous(frame: pl.DataFrame, ids: str, path: str, table: str) -> None:
    bad = frame.select(pl.col(ids), pl.col(S.STEP), pl.int_range(pl.len()).over(ids).alias("_i")).filter(
        pl.col(S.STEP) != pl.col("_i"))
    if len(bad):
        raise CarfError(f"`{table}` steps are not numbered 0..T-1 (gap at step {bad['_i'][0]})", path=path,
                        episode=str(bad[ids][0]), hint="re-run the stage that wrote it")


@dataclass
class _Bank:
    """Step arrays of every real episode followed by every synthetic variant, and the chunks over them."""

    obs: np.ndarray
    actions: np.ndarray
    progress: np.ndarray  # NaN where unlabelled (failed episodes)
    perturbed: np.ndarray  # per step: flipped by a synthetic variant (False for real episodes)
    state_moved: np.ndarray  # per step: the perturbation is in the state (object_offset), not the action
    seqs: pl.DataFrame  # one row per sequence: seq, kind, name, episode_id, task, success, length, onset, onset_label
    seq: np.ndarray  # per chunk
    start: np.ndarray  # per chunk
    index: np.ndarray  # per chunk, (N, H)
    images: np.ndarray | None = None  # decoded camera frames (ScoreConfig.camera), (N_frames, 3, S, S)
    image_row: np.ndarray | None = None  # per step: the frame it sees

    def data(self, mask: np.ndarray) -> "scorer.ChunkData":  # noqa: F821,UP037
        from carf_data import scorer  # torch: imported only when the model is needed

        return scorer.ChunkData(self.obs, self.actions, self.index[mask], self.progress, self.images, self.image_row)


def _objects(ds: Dataset) -> tuple[int, ...]:
    """The state index of each object's x, as `carf label --objects` recorded them."""
    st = ds.stage("label") or {}
    return tuple(int(i) for i in st.get("config", {}).get("objects") or ())


def _object_features(state: np.ndarray, ee: np.ndarray, objects: tuple[int, ...]) -> np.ndarray:
    """(N, 3 * objects): each object's position minus the end effector's."""
    return np.concatenate([state[:, i:i + 3] - ee for i in objects], 1).astype(np.float32)


def _frames(ds: Dataset, steps: pl.DataFrame, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(decoded frames, per row of ``steps`` the frame it sees) of camera ``name``."""
    if name not in ds.cameras():
        raise CarfError(f"has no camera {name!r} (cameras: {', '.join(ds.cameras()) or 'none'})",
                        path=str(ds.path), hint="name a recorded camera with --camera, or leave it out")
    frames = ds.scan(S.frames_table(name)).select(S.EPISODE_ID, S.STEP, S.IMAGE).join(
        steps.select(S.EPISODE_ID).unique().lazy(), on=S.EPISODE_ID, how="semi").collect()
    row = camera.step_frames(steps, frames, path=str(ds.path))
    return camera.decode(frames[S.IMAGE].to_list()), row


def _bank(ds: Dataset, episodes: pl.DataFrame, use_gripper: bool, horizon: int,
          objects: tuple[int, ...] = (), camera_name: str | None = None) -> tuple[_Bank, list[str]]:
    """``objects`` non-empty: append the object-aware features (ScoreConfig.object_state); ``camera_name``:
    decode its frames for the image encoder."""
    path, notices = str(ds.path), []
    eps = episodes.filter(pl.col(S.SUCCESS).is_not_null()).sort(S.EPISODE_ID)
    cols = [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION, S.GRIPPER] + ([S.EE_POS] if objects else [])
    steps = ds.scan(S.STEPS).select(cols).join(
        eps.lazy().select(S.EPISODE_ID), on=S.EPISODE_ID, how="semi").sort(S.EPISODE_ID, S.STEP).collect()
    _check_contiguous(steps, S.EPISODE_ID, path, S.STEPS)
    state = _flat(steps[S.STATE], "the observation (`state`)", steps, S.EPISODE_ID, path)
    actions = _flat(steps[S.ACTION], "the action", steps, S.EPISODE_ID, path)
    grip = steps[S.GRIPPER]
    if use_gripper and grip.null_count() == len(grip):
        use_gripper = False
        notices.append("no gripper signal in `steps`: the scorer sees `state` only")
    elif use_gripper and grip.null_count():
        row = int(np.flatnonzero(grip.is_null().to_numpy())[0])
        raise CarfError("`gripper` is missing at some steps", path=path, episode=str(steps[S.EPISODE_ID][row]),
                        hint="map the gripper for every episode, or pass --no-gripper")
    obs = np.concatenate([state, grip.to_numpy().astype(np.float32)[:, None]], 1) if use_gripper else state
    ee = None
    if objects:
        if steps[S.EE_POS].null_count():
            row = int(np.flatnonzero(steps[S.EE_POS].is_null().to_numpy())[0])
            raise CarfError("--object-state needs the end-effector position, but `ee_pos` is missing", path=path,
                            episode=str(steps[S.EPISODE_ID][row]),
                            hint="map ee_pos under [fields] and re-ingest, or leave out --object-state")
        ee = _flat(steps[S.EE_POS], "the end-effector position (`ee_pos`)", steps, S.EPISODE_ID, path)
        if max(objects) + 3 > state.shape[1]:
            raise CarfError(f"`carf label --objects` names state index {max(objects)}, but the state has "
                            f"{state.shape[1]} values", path=path, hint="relabel with the right --objects")
    _check_finite(obs, steps, S.EPISODE_ID, "the observation", path)
    images, image_row = _frames(ds, steps, camera_name) if camera_name else (None, None)
    _check_finite(actions, steps, S.EPISODE_ID, "the action", path)

    labels = ds.scan(S.LABELS).select(S.EPISODE_ID, S.STEP, S.PROGRESS).collect()
    lab = steps.select(S.EPISODE_ID, S.STEP).join(labels, on=[S.EPISODE_ID, S.STEP], how="left",
                                                  maintain_order="left")
    ok_ids = eps.filter(pl.col(S.SUCCESS))[S.EPISODE_ID]
    missing = lab.filter(pl.col(S.EPISODE_ID).is_in(ok_ids.implode()) & pl.col(S.PROGRESS).is_null())
    if len(missing):
        raise CarfError(f"successful episode has no progress label at step {missing[S.STEP][0]}", path=path,
                        episode=str(missing[S.EPISODE_ID][0]), hint="run `carf label DS` again")
    progress = lab[S.PROGRESS].fill_null(float("nan")).to_numpy().astype(np.float32)
    perturbed = np.zeros(len(progress), bool)
    state_moved = np.zeros(len(progress), bool)

    lengths = steps.group_by(S.EPISODE_ID, maintain_order=True).len()
    seqs = eps.select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""), S.SUCCESS).join(
        lengths, on=S.EPISODE_ID, maintain_order="left").with_columns(
        pl.lit("episode").alias("kind"), pl.col(S.EPISODE_ID).alias("name"),
        pl.lit(None, pl.Int64).alias(detection.ONSET), pl.lit(None, pl.Float32).alias(detection.ONSET_LABEL))
    no_steps = seqs.filter(pl.col("len").is_null())
    if len(no_steps):
        raise CarfError("episode has no steps", path=path, episode=str(no_steps[S.EPISODE_ID][0]),
                        hint="re-ingest it or drop it")

    syn = ds.scan(S.SYNTHETIC).join(ok_ids.to_frame().lazy(), on=S.EPISODE_ID, how="semi").sort(
        S.VARIANT_ID, S.STEP).collect()
    if len(syn):
        _check_contiguous(syn, S.VARIANT_ID, path, S.SYNTHETIC)
        rows = steps.select(S.EPISODE_ID, S.STEP).with_row_index("_row")
        syn = syn.join(rows, on=[S.EPISODE_ID, S.STEP], how="left", maintain_order="left")
        if syn["_row"].null_count():
            bad = syn.filter(pl.col("_row").is_null())
            raise CarfError("synthetic variant has steps its source episode lacks", path=path,
                            episode=str(bad[S.EPISODE_ID][0]), hint="run `carf label DS` again")
        s_act = _flat(syn[S.ACTION], "the synthetic action", syn, S.EPISODE_ID, path)
        if s_act.shape[1] != actions.shape[1]:
            raise CarfError(f"synthetic actions have {s_act.shape[1]} values, `steps` {actions.shape[1]}",
                            path=path, episode=str(syn[S.EPISODE_ID][0]), hint="run `carf label DS` again")
        s_rows = syn["_row"].to_numpy()
        s_obs = obs[s_rows]  # a copy: fancy indexing
        if use_gripper:
            s_obs[:, -1] = syn[S.GRIPPER].to_numpy()
        s_state = state[s_rows]
        has_state = ~syn[S.STATE].is_null().to_numpy() if S.STATE in syn.columns else np.zeros(len(syn), bool)
        if has_state.any():  # object_offset variants carry their perturbed state
            moved = _flat(syn[S.STATE].filter(pl.Series(has_state)), "the synthetic state",
                          syn.filter(pl.Series(has_state)), S.EPISODE_ID, path)
            if moved.shape[1] != state.shape[1]:
                raise CarfError(f"synthetic states have {moved.shape[1]} values, `steps` {state.shape[1]}",
                                path=path, episode=str(syn[S.EPISODE_ID][0]), hint="run `carf label DS` again")
            s_state[has_state] = moved
            s_obs[has_state, :state.shape[1]] = moved
        if objects:
            s_obs = np.concatenate([s_obs, _object_features(s_state, ee[s_rows], objects)], 1)
        s_prog = syn[S.PROGRESS].to_numpy().astype(np.float32)
        # Onset = first perturbed step; the label just before it says whether progress drops there.
        per = syn.with_columns(pl.col(S.PROGRESS).shift(1, fill_value=0.0).over(S.VARIANT_ID).alias("_prev")).group_by(
            S.VARIANT_ID, maintain_order=True).agg(
            pl.col(S.EPISODE_ID).first(), pl.len(),
            pl.col(S.STEP).filter(pl.col(S.PERTURBED)).min().cast(pl.Int64).alias(detection.ONSET),
            pl.col("_prev").filter(pl.col(S.PERTURBED)).first().cast(pl.Float32).alias(detection.ONSET_LABEL))
        syn_seqs = per.join(seqs.select(S.EPISODE_ID, S.TASK), on=S.EPISODE_ID, maintain_order="left").select(
            S.EPISODE_ID, S.TASK, pl.lit(False).alias(S.SUCCESS), pl.col("len").cast(lengths["len"].dtype),
            pl.lit("synthetic").alias("kind"), pl.col(S.VARIANT_ID).alias("name"), detection.ONSET,
            detection.ONSET_LABEL)
        if objects:
            obs = np.concatenate([obs, _object_features(state, ee, objects)], 1)
        obs, actions = np.concatenate([obs, s_obs]), np.concatenate([actions, s_act])
        progress = np.concatenate([progress, s_prog])
        perturbed = np.concatenate([perturbed, syn[S.PERTURBED].to_numpy()])
        state_moved = np.concatenate([state_moved, has_state])
        if image_row is not None:
            image_row = np.concatenate([image_row, image_row[s_rows]])  # a variant sees its source's frames
        seqs = pl.concat([seqs.select(syn_seqs.columns), syn_seqs])
    else:
        if objects:
            obs = np.concatenate([obs, _object_features(state, ee, objects)], 1)
        notices.append("no synthetic failures in `synthetic`: the scorer learns from successful episodes only")
    seqs = seqs.with_row_index("seq")
    seq, start, index = chunks.chunk_index(seqs["len"].to_numpy(), horizon)
    return _Bank(obs, actions, progress, perturbed, state_moved, seqs, seq, start, index, images, image_row), notices


def _unambiguous(bank: _Bank) -> np.ndarray:
    """Per chunk: False for a synthetic chunk whose inputs are exactly its source episode's chunk's
    but whose labels are not (they drop at the onset): a contradiction an MLP can only average.

    The scorer sees the observation at the chunk's start and its H actions, so a synthetic chunk's
    inputs differ from its source's iff one of its actions is perturbed (flips and the action kinds
    perturb the action, flips the gripper too) or its start step's state is (object_offset). Kept:
    chunks of real episodes, chunks that end before the onset (the source's labels), and chunks with
    a perturbed input. Dropped: chunks after a flipped window ends, and object_offset chunks that start
    before the onset but reach past it."""
    syn = (bank.seqs["kind"] == "synthetic").to_numpy()[bank.seq]
    onset = bank.seqs[detection.ONSET].fill_null(np.iinfo(np.int32).max).to_numpy()[bank.seq]
    action_moved = bank.perturbed & ~bank.state_moved
    changed = action_moved[bank.index].any(1) | bank.state_moved[bank.index[:, 0]]
    return ~syn | (bank.start + bank.index.shape[1] - 1 < onset) | changed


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


def _per_row(frame: pl.DataFrame, ths: dict[str, dict[str, float]], task_col: str = S.TASK):
    task = frame[task_col].fill_null("")
    t1 = task.replace_strict({t: v["tau1"] for t, v in ths.items()}, return_dtype=pl.Float64).to_numpy()
    t2 = task.replace_strict({t: v["tau2"] for t, v in ths.items()}, return_dtype=pl.Float64).to_numpy()
    return t1, t2


def _classified(scores: pl.DataFrame, episodes: pl.DataFrame, ths) -> pl.DataFrame:
    """`scores` with segment_class recomputed from importance and the per-task thresholds."""
    meta = episodes.select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""), S.SUCCESS)
    df = scores.drop(S.SEGMENT_CLASS, strict=False).join(meta, on=S.EPISODE_ID, how="left", maintain_order="left")
    t1, t2 = _per_row(df, ths)
    codes = segments.classify_codes(df[S.IMPORTANCE].to_numpy(), t1, t2, df[S.SUCCESS].fill_null(False).to_numpy())
    return df.with_columns(pl.Series(S.SEGMENT_CLASS, segments.class_names(codes), dtype=pl.String)).select(
        S.SCHEMAS[S.SCORES].names)


def _summary(scores: pl.DataFrame) -> pl.DataFrame:
    agg = scores.group_by(S.SEGMENT_CLASS).agg(pl.len().alias("chunks"), pl.col(S.EPISODE_ID).n_unique().alias("episodes"))
    order = pl.DataFrame({S.SEGMENT_CLASS: list(S.CLASSES)})
    return order.join(agg, on=S.SEGMENT_CLASS, how="left").fill_null(0).rename({S.SEGMENT_CLASS: "class"})


def _metrics(scores: pl.DataFrame, episodes: pl.DataFrame, heldout: pl.DataFrame | None, ths, horizon: int,
             scorer_metrics: dict) -> dict[str, Any]:
    out: dict[str, Any] = {k: scorer_metrics.get(k) for k in (
        "val_mse", "constant_mse", "val_mse_success", "constant_mse_success", "val_mse_synthetic",
        "constant_mse_synthetic", "train_mse", "train_seconds", "train_chunks", "val_chunks")}
    if heldout is not None and len(heldout):
        t1, t2 = _per_row(heldout, ths)
        out.update(detection.heldout_metrics(heldout, t1, t2, horizon))
    out["real_recall"], out["real_failures_with_step"] = detection.real_recall(scores, episodes, horizon)
    failed = scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    out["class_fractions"] = {c: (float((failed[S.SEGMENT_CLASS] == c).mean()) if len(failed) else None)
                              for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE)}
    out["classes"] = {r["class"]: {"chunks": r["chunks"], "episodes": r["episodes"]}
                      for r in _summary(scores).iter_rows(named=True)}
    out["thresholds"] = ths
    out["warnings"] = score_checks.score_warnings(episodes, horizon, out)  # probably-wrong results, said out loud
    return out


def _write(ds: Dataset, scores: pl.DataFrame, config: dict, fp: str, metrics: dict, position: dict | None,
           **extra) -> None:
    """Publish scores, segments and curated in one manifest save, with the stage record (holding the
    failure-position shares under failure_position.KEY) and metrics."""
    curated, metrics["annotations"] = annotations.curated(ds, scores)  # a person's classes override the scorer's
    tables = {S.SCORES: scores, S.SEGMENTS: segments.segments_frame(scores), S.CURATED: curated}
    new = {t: ds.write_part(t, df) for t, df in tables.items()}
    for t, part in new.items():
        ds.set_parts(t, [part])
    ds.manifest.setdefault("metrics", {})[STAGE] = metrics
    ds.record_stage(STAGE, config, fp, **{failure_position.KEY: position}, **extra)
    for t, part in new.items():
        ds.sweep(t, keep=[part])


def _stage_config(config: ScoreConfig, ths: dict) -> dict[str, Any]:
    tau1 = {v["tau1"] for v in ths.values()}
    tau2 = {v["tau2"] for v in ths.values()}
    return {
        "scorer": asdict(config.scorer), "use_gripper": config.use_gripper, "horizon": config.scorer.horizon,
        "object_state": config.object_state, "camera": config.camera,
        "drop_ambiguous_synthetic": config.drop_ambiguous_synthetic,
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
                       drop_ambiguous_synthetic=c.get("drop_ambiguous_synthetic", True))


def apply_thresholds(ds: Dataset, tau1: float, tau2: float, progress: Any = None) -> ScoreResult:
    """Re-run the stage with the scorer settings it last used and a new pair (for `carf audit --apply`):
    a re-classification of the stored scores while the scorer's inputs are unchanged."""
    from dataclasses import replace

    return score_dataset(ds, replace(stored_config(ds), tau1=float(tau1), tau2=float(tau2)), progress=progress)


def read_heldout(ds: Dataset) -> pl.DataFrame | None:
    path = ds.path / SCORER_DIR / HELDOUT_FILE
    return pl.read_parquet(path, glob=False) if path.is_file() else None  # a DS path may hold [ ] * ?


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
    scores = _classified(ds.read(S.SCORES), episodes, ths)
    return scores, segments.segments_frame(scores)


# ---- the stage ---------------------------------------------------------------------------------
def score_dataset(ds: Dataset, config: ScoreConfig = ScoreConfig(), retrain: bool = False,
                  progress: Any = None) -> ScoreResult:
    """Run the score stage on ``ds``; ``progress`` is an optional rich Progress for the long parts."""
    from carf_data import scorer  # torch: imported only when the stage runs

    t_start = time.perf_counter()
    _require_labels(ds)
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
                                 "image_size": camera.IMAGE_SIZE} if config.camera else {})})
    stage_cfg = _stage_config(config, ths)
    stage_fp = fingerprint({"scorer": scorer_fp, "thresholds": ths, "annotations": annotations.fingerprint(ds)})
    outputs = {"scorer": str(ds.path / SCORER_DIR), **{t: str(ds.path / t) for t in (S.SCORES, S.SEGMENTS, S.CURATED)}}
    prev = ds.stage(STAGE)
    have_tables = all(ds.has(t) for t in (S.SCORES, S.SEGMENTS, S.CURATED))
    scorer_dir = ds.path / SCORER_DIR
    scorer_cfg = scorer.read_config(scorer_dir)
    stored = dict(ds.manifest.get("metrics", {}).get(STAGE, {}))

    def result(path: str, trained: bool, scores: pl.DataFrame, metrics: dict, position: dict | None) -> ScoreResult:
        return ScoreResult(path, trained, ths, metrics, _summary(scores), notices, time.perf_counter() - t_start,
                           outputs, position)

    if not retrain and have_tables and prev and prev.get("scorer_fingerprint") == scorer_fp:
        if ds.is_current(STAGE, stage_fp) and failure_position.KEY in prev:
            return result("unchanged", False, ds.read(S.SCORES, [S.EPISODE_ID, S.SEGMENT_CLASS]), stored,
                          prev[failure_position.KEY])
        # Only the thresholds changed: re-classify the stored importances (no model, no steps).
        scores = _classified(ds.read(S.SCORES), episodes, ths)
        metrics = _metrics(scores, episodes, read_heldout(ds), ths, horizon, stored)
        position = failure_position.summary(scores, episodes, horizon)
        _write(ds, scores, stage_cfg, stage_fp, metrics, position, scorer_fingerprint=scorer_fp)
        return result("reclassified", False, scores, metrics, position)

    bank, more = _bank(ds, episodes, config.use_gripper, horizon, objects, config.camera)
    notices += more
    held = _split(episodes, config.scorer.val_share, config.scorer.seed)
    if not held:
        notices.append("no task has 2 successful episodes (or --val-share 0): no held-out validation or detection")
    seqs = bank.seqs
    # Held out: the chosen successful episodes and their variants (a variant's episode_id is its source).
    is_val_seq = seqs[S.EPISODE_ID].is_in(sorted(held)).to_numpy()
    is_train_seq = (seqs["kind"] == "synthetic").to_numpy() | seqs[S.SUCCESS].fill_null(False).to_numpy()
    is_train_seq &= ~is_val_seq
    keep = _unambiguous(bank) if config.drop_ambiguous_synthetic else np.ones(len(bank.seq), bool)
    is_real = (seqs["kind"] == "episode").to_numpy()
    # Validation MSE on the kept chunks (what training optimises); detection on every held-out chunk.
    val_all = is_val_seq[bank.seq]
    val_mask, train_mask = val_all & keep, is_train_seq[bank.seq] & keep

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

    # Score every chunk of every real episode, and the held-out synthetic variants (for detection).
    score_mask = is_real[bank.seq] | val_all
    pred = scorer.predict(model, bank.data(score_mask))
    g = chunks.importance(pred)
    seq_ids, starts = bank.seq[score_mask], bank.start[score_mask]
    real = is_real[seq_ids]
    names = seqs["name"].to_numpy()
    scores = pl.DataFrame({
        S.EPISODE_ID: pl.Series(names[seq_ids[real]], dtype=pl.String),
        S.START_STEP: pl.Series(starts[real], dtype=pl.Int32),
        S.PROGRESS_PRED: pl.Series(pred[real]).cast(pl.List(pl.Float32)),
        S.IMPORTANCE: pl.Series(g[real], dtype=pl.Float32),
    }).with_columns(pl.lit("").alias(S.SEGMENT_CLASS))
    scores = _classified(scores, episodes, ths)

    if trained:
        heldout = _heldout_frame(bank, score_mask, val_all, g, keep)
        scorer_metrics.update(_split_mse(bank, score_mask, val_mask, train_mask, pred))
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
    metrics = _metrics(scores, episodes, heldout, ths, horizon, scorer_metrics)
    position = failure_position.summary(scores, episodes, horizon)
    _write(ds, scores, stage_cfg, stage_fp, metrics, position, scorer_fingerprint=scorer_fp, trained=trained)
    return result("scored", trained, scores, metrics, position)


def _split_mse(bank: _Bank, score_mask, val_mask, train_mask, pred) -> dict[str, float | None]:
    """Validation MSE of the held-out successful episodes and of their synthetic variants apart. After a
    flipped window ends, a variant's inputs equal its source's while its label is 0: that part of the
    synthetic error cannot be learned, so the success-only number says more about the scorer's fit."""
    out: dict[str, float | None] = {}
    sel = val_mask[score_mask]
    syn = (bank.seqs["kind"] == "synthetic").to_numpy()[bank.seq[score_mask]]
    target = bank.progress[bank.index[score_mask]]
    mean = float(bank.progress[bank.index[train_mask]].mean()) if train_mask.any() else 0.0
    for name, m in (("success", sel & ~syn), ("synthetic", sel & syn)):
        out[f"val_mse_{name}"] = float(np.mean((pred[m] - target[m]) ** 2)) if m.any() else None
        out[f"constant_mse_{name}"] = float(np.mean((target[m] - mean) ** 2)) if m.any() else None
    return out


def _heldout_frame(bank: _Bank, score_mask: np.ndarray, val_mask: np.ndarray, g_scored: np.ndarray,
                   keep: np.ndarray) -> pl.DataFrame:
    """One row per held-out chunk: predicted g and the label gain, for detection metrics and the audit."""
    sel = val_mask[score_mask]
    rows = np.flatnonzero(val_mask)
    seq = bank.seq[rows]
    idx = bank.index[rows]
    seqs = bank.seqs
    kind = pl.Series(np.where((seqs["kind"] == "synthetic").to_numpy(), detection.KIND_SYNTHETIC,
                              detection.KIND_SUCCESS), dtype=pl.String)
    return pl.DataFrame({
        detection.KIND: kind.gather(seq),
        detection.SEQUENCE: seqs["name"].gather(seq),
        S.TASK: seqs[S.TASK].gather(seq),
        S.START_STEP: pl.Series(bank.start[rows], dtype=pl.Int32),
        S.IMPORTANCE: pl.Series(g_scored[sel], dtype=pl.Float32),
        detection.LABEL_GAIN: pl.Series(chunks.importance(bank.progress[idx]), dtype=pl.Float32),
        detection.ONSET: seqs[detection.ONSET].gather(seq),
        detection.ONSET_LABEL: seqs[detection.ONSET_LABEL].gather(seq),
        detection.AMBIGUOUS: pl.Series(~keep[rows], dtype=pl.Boolean),
    })
