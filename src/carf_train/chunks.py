"""Training chunks: (observation at t, the H actions from t, the chunk's class), read from the
``curated``, ``scores`` and ``steps`` tables through their documented schema (``carf_data.core.schema``).

A chunk is ``(episode_id, start_step=t, class)``. Every method trains on the same **successful-episode
chunks** (the ``success`` rows of ``curated``), which come first, sorted by (episode, start step), so
that they have the same indices for every method; after them come the **failed-episode chunks** the
method uses (``config.FAILED_CHUNKS``): none (success_only); ``curated``'s progressive and
failure-critical rows (carf and its ablations); every ``scores`` row of a failed episode with carf_soft's
weights; or every ``scores`` row of a failed episode, the indeterminate ones (which ``curated`` drops)
included, as class ``indeterminate`` (all_data, cgfm, ra_bc). A person's class (``annotations``) is in
``curated`` already; a chunk they called indeterminate is indeterminate here. ra_bc also takes every
chunk's importance g (``scores``, successful episodes' chunks included).

- **Observation**: the state at t and the ``n_obs - 1`` states before it, oldest first; before an
  episode's first step the first state is repeated (the policy sees "no motion yet").
- **Action chunk**: the actions at t .. t+H-1. Past the episode's last step, ``pad="repeat_last"``
  repeats the last action (the convention of Diffusion Policy / LeRobot: a policy near the end of an
  episode learns to keep doing what ends it); ``pad="drop"`` drops chunks that would need padding.
- **Normalisation**: every state and action dimension is standardised, (x - mean) / std, with the
  mean and std of the steps of the dataset's *successful* episodes (all episodes only if there is
  none); a constant dimension gets std 1. Every method trained on a dataset gets the same statistics,
  whichever chunks it trains on, so that no method's input scaling depends on which failed episodes
  sit beside the successes (before, success_only on the same 30 successes scored 32..58 of 100
  depending on the failures in the dataset: docs/method.md section 3). The statistics are saved in
  the run folder (``norm.safetensors``) and used again by ``carf eval``.
- **carf_soft** trains on every chunk of a failed episode (from ``scores``, indeterminate ones
  included) with weights from its importance g: ``w_att = sigmoid((g - tau1) / s)``,
  ``w_rep = sigmoid((tau2 - g) / s)``, ``s = soft_width * (tau1 - tau2)``, with the per-task
  thresholds ``carf score`` stored in ``carf.json``; for batching, all its failed-episode chunks
  form one class (``progressive``). A chunk a person annotated (``annotations``) gets the hard
  weights of their class instead: progressive (1, 0), failure-critical (0, 1), indeterminate: left out.

**Cameras** (``carf train --camera CAM``, issue 29): the observation is then the *proprioceptive*
part of the state (the columns the mapping names under ``[fields] proprio``; the whole state, with a
warning, when it names none) and the frames of each camera the n_obs observed steps see
(``carf_train.camera``: decoded once, (F, 3, S, S) uint8, and each flat step row's frame index). The
states are normalised with the whole state's statistics (saved whole, so that ``carf eval`` normalises
the task's state as here) and then cut to those columns.

**Held out** (``load_chunks(holdout=f)``, ``carf train --holdout-fraction``): the episodes
``held_out_episodes`` picks (a share of the successful and of the failed episodes, by the hash of their
ids: the same for every method and seed) are left out of the chunks and of the normalisation, for
``carf eval RUN --dataset DS`` (``offline_eval.py``).

The chunks are not materialised: the states and actions of the used episodes sit in two flat
float32 tensors and a chunk is two rows of gather indices (``obs_index`` (N, n_obs) and
``act_index`` (N, H)), so a batch is one ``index_select`` per tensor.

**Two streams of batches** (``BatchStream``; train.py draws one batch of each per step). The success
stream draws B successful-episode chunks per step from its own generator, in epochs of ceil(N_s / B)
batches of a fresh permutation (wrapped to fill the last batch): for a seed, every method draws the
same success batches. A method with failed-episode chunks draws F of them on top, from a second
stream with its own generator and its own epochs of ceil(N_f / F) batches, so that the failed chunks
never change the success stream.

**Class-balanced failed sub-batches** (``balance="quota"``, the default of the class-aware methods):
every failed sub-batch gives each failed class present in the data a fixed quota,
``share_c = max(freq_c, min_class_share)`` renormalised to sum 1, ``n_c = round(F * share_c)``
(at least 1). Within a class the chunks are drawn in a fresh random permutation, cycled when a
class needs more draws per epoch than it has chunks, so a small class (a few failure-critical
chunks) is oversampled rather than absent and every per-class loss term is defined in every batch.
``balance="uniform"`` draws a plain permutation (wrapped to fill the last batch).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
from safetensors.numpy import load_file, save_file

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_train.config import (
    BALANCE_UNIFORM,
    FAILED_ALL,
    FAILED_CURATED,
    FAILED_NONE,
    FAILED_SOFT,
    IMAGE_SIZE,
    SOFT_WIDTH,
)

# Class indices used in tensors (order of schema.CLASSES: the curated classes, then indeterminate).
CLASS_INDEX = {name: i for i, name in enumerate(S.CLASSES)}
SUC, SUC_FAIL, FAIL_FAIL, INDET = (CLASS_INDEX[S.SUCCESS_CLASS], CLASS_INDEX[S.PROGRESSIVE],
                                   CLASS_INDEX[S.FAILURE_CRITICAL], CLASS_INDEX[S.INDETERMINATE])


@dataclass
class NormStats:
    """Per-dimension mean and std of states and actions: x_norm = (x - mean) / std."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def fit(cls, states: np.ndarray, actions: np.ndarray) -> NormStats:
        def std(x: np.ndarray) -> np.ndarray:
            s = x.std(0)
            return np.where(s < 1e-6, 1.0, s).astype(np.float32)  # a constant dimension stays as is

        return cls(states.mean(0).astype(np.float32), std(states), actions.mean(0).astype(np.float32), std(actions))

    def norm_state(self, x):
        return (x - _like(self.state_mean, x)) / _like(self.state_std, x)

    def norm_action(self, x):
        return (x - _like(self.action_mean, x)) / _like(self.action_std, x)

    def denorm_action(self, x):
        return x * _like(self.action_std, x) + _like(self.action_mean, x)

    def save(self, path: str | os.PathLike) -> None:
        save_file({k: np.ascontiguousarray(v) for k, v in self.__dict__.items()}, str(path))

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        return cls(**load_file(str(path)))


def _like(a: np.ndarray, x):
    return torch.as_tensor(a, dtype=x.dtype, device=x.device) if isinstance(x, torch.Tensor) else a


@dataclass
class ChunkData:
    """All chunks of a training set, as gather indices into flat normalised state/action tensors."""

    states: torch.Tensor  # (num_steps, state_dim) normalised
    actions: torch.Tensor  # (num_steps, action_dim) normalised
    obs_index: torch.Tensor  # (N, n_obs) rows of `states`, oldest first
    act_index: torch.Tensor  # (N, H) rows of `actions`
    cls: torch.Tensor  # (N,) int64 class index (CLASS_INDEX)
    success: torch.Tensor  # (N,) float32: 1 if the chunk's episode succeeded (trajectory-level label)
    norm: NormStats
    w_att: torch.Tensor | None = None  # (N,) carf_soft's attraction weights (None for other methods)
    w_rep: torch.Tensor | None = None  # (N,) carf_soft's repulsion weights
    importance: torch.Tensor | None = None  # (N,) every chunk's g from `scores` (ra_bc; None otherwise)
    # -- cameras (None / empty for a state policy): the decoded frames and the frame each flat step row sees
    images: dict[str, torch.Tensor] | None = None  # camera -> (F, 3, S, S) uint8
    frame_of_row: dict[str, torch.Tensor] | None = None  # camera -> (num_steps,) int64 rows of images[camera]
    proprio_columns: list[int] | None = None  # the steps.state columns `states` holds (None: all of them)
    camera_info: dict[str, Any] = field(default_factory=dict)  # camera -> {"codec", "every"} (camera.CameraFrames)
    warnings: list[str] = field(default_factory=list)  # said once by `carf train` (e.g. no proprio role)
    # the episodes left out of these chunks (held_out_episodes): {"success": [...], "failed": [...]}; empty: none
    held_out: dict[str, list[str]] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.cls.shape[0])

    @property
    def n_success(self) -> int:
        """The successful-episode chunks: rows 0 .. n_success - 1."""
        return int((self.cls == SUC).sum())

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[1])

    @property
    def full_state_dim(self) -> int:
        """The dimension of the dataset's (and the task's) whole state vector."""
        return int(self.norm.state_mean.shape[0])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.images or ())

    @property
    def image_size(self) -> int | None:
        return int(next(iter(self.images.values())).shape[-1]) if self.images else None

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def horizon(self) -> int:
        return int(self.act_index.shape[1])

    @property
    def n_obs(self) -> int:
        return int(self.obs_index.shape[1])

    def class_counts(self) -> dict[str, int]:
        counts = torch.bincount(self.cls, minlength=len(S.CLASSES)).tolist()
        return dict(zip(S.CLASSES, counts, strict=True))

    def batch(self, idx: torch.Tensor) -> dict[str, Any]:
        """The chunks at ``idx``: obs (B, n_obs*state_dim), actions (B, H, action_dim), cls, success
        (and carf_soft's w_att, w_rep, ra_bc's importance where the data has them; with cameras, images
        {camera: (B, n_obs, 3, S, S) uint8}, the frames the observed steps see)."""
        rows = self.obs_index[idx].reshape(-1)
        obs = self.states[rows].reshape(len(idx), -1)
        act = self.actions[self.act_index[idx].reshape(-1)].reshape(len(idx), self.horizon, -1)
        out = {"obs": obs, "actions": act, "cls": self.cls[idx], "success": self.success[idx]}
        if self.images:
            assert self.frame_of_row is not None
            out["images"] = {c: im[self.frame_of_row[c][rows]].reshape(len(idx), self.n_obs, *im.shape[1:])
                             for c, im in self.images.items()}
        if self.w_att is not None and self.w_rep is not None:
            out["w_att"], out["w_rep"] = self.w_att[idx], self.w_rep[idx]
        if self.importance is not None:
            out["importance"] = self.importance[idx]
        return out

    def subset(self, mask: torch.Tensor) -> ChunkData:
        def pick(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x[mask]

        return replace(self, obs_index=self.obs_index[mask], act_index=self.act_index[mask], cls=self.cls[mask],
                       success=self.success[mask], w_att=pick(self.w_att), w_rep=pick(self.w_rep),
                       importance=pick(self.importance))


def _flat(df: pl.DataFrame, column: str, where: str) -> np.ndarray:
    """A list<float32> column as an (n, d) array; every row must have the same length d."""
    lens = df.get_column(column).list.len()
    if lens.n_unique() > 1:
        bad = df.filter(lens != lens.mode().first()).get_column(S.EPISODE_ID).first()
        raise CarfError(f"`{column}` vectors have different lengths ({lens.min()}..{lens.max()})", path=where,
                        episode=bad, hint="re-ingest with one mapping for all episodes")
    d = int(lens.first()) if len(lens) else 0
    out = df.get_column(column).explode().to_numpy().astype(np.float32, copy=False).reshape(len(df), d)
    if not np.isfinite(out).all():
        row = int(np.nonzero(~np.isfinite(out).all(1))[0][0])
        raise CarfError(f"`{column}` has NaN or inf at step {df[S.STEP][row]}", path=where,
                        episode=df[S.EPISODE_ID][row], hint="fix the recording or drop the episode")
    return out


def load_tables(path: str | os.PathLike, steps: bool = True) -> tuple[pl.DataFrame, pl.DataFrame | None]:
    """The ``curated`` rows and the ``steps`` of the episodes they name, sorted by (episode, step)
    (``steps=False``: None instead)."""
    ds = Dataset.open(path)
    if not ds.has(S.CURATED):
        raise CarfError("has no `curated` table", path=str(path), hint="run `carf score DS` first")
    if ds.is_stale("score"):  # as `carf score` refuses stale labels
        raise CarfError("the `curated` chunks are stale (the labels, episodes or annotations changed after "
                        "`carf score`)",
                        path=str(path), hint="run `carf score DS` again")
    curated = ds.read(S.CURATED, [S.EPISODE_ID, S.START_STEP, S.CLASS])
    if curated.is_empty():
        raise CarfError("the `curated` table is empty", path=str(path), hint="check `carf score`'s thresholds")
    bad = curated.filter(~pl.col(S.CLASS).is_in(list(S.CURATED_CLASSES)))
    if not bad.is_empty():
        raise CarfError(f"`curated` has class {bad[S.CLASS][0]!r}", path=str(path), episode=bad[S.EPISODE_ID][0],
                        hint=f"classes must be {', '.join(S.CURATED_CLASSES)}")
    if not steps:
        return curated, None
    return curated, _steps_of(path, curated)


def build_chunks(curated: pl.DataFrame, steps: pl.DataFrame, horizon: int, n_obs: int, pad: str = "repeat_last",
                 norm: NormStats | None = None, where: str = "dataset") -> ChunkData:
    """Chunk gather indices for every row of ``curated`` (episode_id, start_step, class), in its order
    (see the module docstring for the conventions). Optional columns ``w_att``, ``w_rep`` (carf_soft) and
    ``importance`` (ra_bc) become the chunks' weights and g."""
    steps = steps.sort([S.EPISODE_ID, S.STEP])
    states = _flat(steps, S.STATE, where)
    actions = _flat(steps, S.ACTION, where)
    # Per episode: first row in the flat arrays and length; steps must be 0..n-1 without gaps.
    eps = (steps.with_row_index("row").group_by(S.EPISODE_ID, maintain_order=True)
           .agg(pl.col("row").first().alias("first"), pl.len().alias("n"), pl.col(S.STEP).max().alias("last")))
    gaps = eps.filter(pl.col("last") != pl.col("n") - 1)
    if not gaps.is_empty():
        raise CarfError("steps are not numbered 0..n-1 without gaps", path=where, episode=gaps[S.EPISODE_ID][0],
                        hint="re-ingest the episode")
    ch = curated.with_row_index("_order").join(eps, on=S.EPISODE_ID, how="left").sort("_order")
    missing = ch.filter(pl.col("n").is_null())
    if not missing.is_empty():
        raise CarfError("`curated` names an episode that has no steps", path=where,
                        episode=missing[S.EPISODE_ID][0], hint="re-run `carf score DS`")
    out = ch.filter((pl.col(S.START_STEP) < 0) | (pl.col(S.START_STEP) >= pl.col("n")))
    if not out.is_empty():
        raise CarfError(f"`curated` start_step {out[S.START_STEP][0]} is outside the episode", path=where,
                        episode=out[S.EPISODE_ID][0], hint="re-run `carf score DS`")
    if pad == "drop":
        ch = ch.filter(pl.col(S.START_STEP) + horizon <= pl.col("n"))
        if ch.is_empty():
            raise CarfError(f"no chunk of H={horizon} steps fits without padding", path=where, hint="use pad=repeat_last")
    first = ch["first"].to_numpy().astype(np.int64)[:, None]
    last = first + ch["n"].to_numpy().astype(np.int64)[:, None] - 1
    row = first + ch[S.START_STEP].to_numpy().astype(np.int64)[:, None]
    obs_index = np.clip(row + np.arange(-(n_obs - 1), 1), first, None)  # repeat the first state before t=0
    act_index = np.minimum(row + np.arange(horizon), last)  # repeat the last action past the end
    cls = np.array(ch[S.CLASS].replace_strict(CLASS_INDEX, return_dtype=pl.Int64).to_numpy())
    # Trajectory-level label: an episode is successful iff its chunks are of class success.
    success = (cls == SUC).astype(np.float32)
    if norm is None:
        norm = fit_norm(curated, steps, states, actions)

    def column(name: str) -> torch.Tensor | None:
        return torch.from_numpy(ch[name].to_numpy().astype(np.float32)) if name in ch.columns else None

    return ChunkData(
        states=torch.from_numpy(norm.norm_state(states).astype(np.float32)),
        actions=torch.from_numpy(norm.norm_action(actions).astype(np.float32)),
        obs_index=torch.from_numpy(obs_index), act_index=torch.from_numpy(act_index),
        cls=torch.from_numpy(cls), success=torch.from_numpy(success), norm=norm,
        w_att=column("w_att"), w_rep=column("w_rep"), importance=column(S.IMPORTANCE))


def fit_norm(curated: pl.DataFrame, steps: pl.DataFrame, states: np.ndarray | None = None,
             actions: np.ndarray | None = None) -> NormStats:
    """The normalisation of a dataset: fitted on the steps of its successful episodes (the episodes with
    chunks of class success), or on all steps if there is none. ``steps`` sorted by (episode, step);
    ``states``/``actions``: its flattened columns, if already at hand."""
    steps = steps.sort([S.EPISODE_ID, S.STEP])
    states = _flat(steps, S.STATE, "dataset") if states is None else states
    actions = _flat(steps, S.ACTION, "dataset") if actions is None else actions
    ok = curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS).get_column(S.EPISODE_ID).unique()
    mask = steps.get_column(S.EPISODE_ID).is_in(ok.implode()).to_numpy() if len(ok) else np.ones(len(steps), bool)
    return NormStats.fit(states[mask], actions[mask])


def dataset_norm(path: str | os.PathLike) -> NormStats:
    """``fit_norm`` of a dataset's `curated` and `steps` tables: the statistics every method shares."""
    curated, steps = load_tables(path)
    return fit_norm(curated, steps)


def held_out_episodes(path: str | os.PathLike, curated: pl.DataFrame, fraction: float) -> dict[str, list[str]]:
    """The episodes a run with ``holdout_fraction`` does not train on (`carf eval RUN --dataset DS` evaluates
    on them): of the successful episodes (those with `success` chunks in ``curated``) and of the failed
    episodes (`episodes`), each, ``max(1, round(fraction * n))`` but never all of a kind (none of a kind with
    fewer than 2 episodes, none when ``fraction`` is 0): those whose sha256(episode_id) sorts first. The
    choice depends on the episode ids alone, so every method and seed trained on a dataset holds out the same
    episodes, and adding recordings moves an episode into the held-out set only if its hash sorts before."""
    import hashlib

    if not fraction:
        return {}
    ok = sorted(curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS).get_column(S.EPISODE_ID).unique().to_list())
    eps = Dataset.open(path).read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS])
    bad = sorted(eps.filter(pl.col(S.SUCCESS) == False).get_column(S.EPISODE_ID).to_list())  # noqa: E712

    def pick(ids: list[str]) -> list[str]:
        if len(ids) < 2:
            return []
        k = min(len(ids) - 1, max(1, round(fraction * len(ids))))
        return sorted(sorted(ids, key=lambda e: hashlib.sha256(e.encode()).hexdigest())[:k])

    return {"success": pick(ok), "failed": pick(bad)}


def load_chunks(path: str | os.PathLike, horizon: int, n_obs: int, pad: str = "repeat_last",
                norm: NormStats | None = None, failed: str = FAILED_CURATED, soft_width: float = SOFT_WIDTH,
                importance: bool = False, cameras: tuple[str, ...] = (), image_size: int | None = None,
                holdout: float = 0.0) -> ChunkData:
    """The training chunks of a dataset: its successful-episode chunks first (sorted, the same for every
    method), then the failed-episode chunks ``failed`` names (``config.FAILED_CHUNKS``; module docstring);
    ``importance``: every chunk's g from `scores` (ra_bc); ``cameras``: the frames of these cameras and
    the proprioceptive state (module docstring), decoded at ``image_size`` (None: the recorded size, at
    most ``config.IMAGE_SIZE``); ``holdout``: the episodes ``held_out_episodes`` picks at this fraction are
    left out (of the chunks and of the normalisation), and named in the result's ``held_out``."""
    curated, _ = load_tables(path, steps=False)
    where = str(Path(path))
    held = held_out_episodes(path, curated, holdout)
    left_out = [e for ids in held.values() for e in ids]
    if left_out:
        curated = curated.filter(~pl.col(S.EPISODE_ID).is_in(left_out))
    cols = [S.EPISODE_ID, S.START_STEP, S.CLASS]
    ok = curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS).select(cols).sort(cols[:2])
    if failed == FAILED_NONE:
        fail = ok.clear()
    elif failed == FAILED_CURATED:
        fail = curated.filter(pl.col(S.CLASS) != S.SUCCESS_CLASS).select(cols).sort(cols[:2])
    elif failed == FAILED_SOFT:
        fail = soft_rows(path, curated, soft_width).filter(pl.col(S.CLASS) != S.SUCCESS_CLASS)
        ok = ok.with_columns(w_att=pl.lit(0.0), w_rep=pl.lit(0.0))
    elif failed == FAILED_ALL:
        fail = every_failed_chunk(path, curated)
    else:
        raise ValueError(f"unknown failed-chunk set {failed!r}")
    rows = pl.concat([ok, fail.select(ok.columns)])
    if left_out:  # the failed chunks of every_failed_chunk / soft_rows come from `scores` too
        rows = rows.filter(~pl.col(S.EPISODE_ID).is_in(left_out))
    if importance:
        rows = _with_importance(path, rows)
    steps = _steps_of(path, rows)
    norm = norm or fit_norm(curated, steps)  # the statistics of the curated successes, as for every method
    data = build_chunks(rows, steps, horizon, n_obs, pad, norm=norm, where=where)
    data.held_out = held
    if holdout and not held["success"]:
        n_ok = curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS).get_column(S.EPISODE_ID).n_unique()
        data.warnings.append(f"--holdout-fraction {holdout:g} holds out no successful episode (the dataset has "
                             f"{n_ok}; at least 2 are needed): `carf eval RUN --dataset DS` will have nothing to "
                             "evaluate on")
    return with_cameras(data, path, steps, cameras, image_size) if cameras else data


def with_cameras(data: ChunkData, path: str | os.PathLike, steps: pl.DataFrame, cameras: tuple[str, ...],
                 image_size: int | None = None) -> ChunkData:
    """``data`` (built from ``steps``) with the frames of ``cameras`` and its states cut to the
    proprioceptive columns (module docstring)."""
    from carf_data.core.state_layout import role_columns
    from carf_train.camera import read_camera

    steps = steps.sort([S.EPISODE_ID, S.STEP])  # the order of the flat tensors (build_chunks)
    ds = Dataset.open(path)
    found = [read_camera(path, c, steps) for c in cameras]
    size = image_size or min(IMAGE_SIZE, *(c.recorded_size for c in found))
    cols = role_columns(ds.manifest, "proprio", str(path))
    notes = list(data.warnings)
    if cols is None:
        notes.append(f"the mapping names no [fields] proprio, so the camera policy sees the whole state "
                     f"({data.state_dim} values, object poses included if the state has them); name the robot's "
                     "own fields under [fields] proprio and re-run `carf ingest` to give it the robot state only")
        cols = np.arange(data.state_dim)
    if len(cols) and int(cols.max()) >= data.state_dim:
        raise CarfError(f"[fields] proprio names state column {int(cols.max())}, the state has {data.state_dim}",
                        path=str(path), hint="re-run `carf ingest` with this mapping")
    return replace(data, states=data.states[:, torch.from_numpy(cols)].contiguous(),
                   images={c.camera: c.decode(size) for c in found},
                   frame_of_row={c.camera: c.frame_of_row for c in found},
                   proprio_columns=[int(x) for x in cols],
                   camera_info={c.camera: {"codec": c.codec, "every": c.every} for c in found}, warnings=notes)


def every_failed_chunk(path: str | os.PathLike, curated: pl.DataFrame) -> pl.DataFrame:
    """Every chunk of every failed episode (all_data, cgfm, ra_bc): `curated`'s progressive and
    failure-critical rows (a person's class where they gave one), and every other `scores` row of a failed
    episode as class indeterminate (what `curated` drops). Sorted by (episode, start step)."""
    ds = Dataset.open(path)
    if not ds.has(S.SCORES):
        raise CarfError("has no `scores` table, which holds the indeterminate chunks this method trains on",
                        path=str(path), hint="run `carf score DS` first")
    cols = [S.EPISODE_ID, S.START_STEP, S.CLASS]
    failed_eps = ds.read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS]).filter(pl.col(S.SUCCESS) == False)  # noqa: E712
    scored = ds.read(S.SCORES, [S.EPISODE_ID, S.START_STEP]).join(failed_eps, on=S.EPISODE_ID, how="semi")
    kept = curated.filter(pl.col(S.CLASS) != S.SUCCESS_CLASS).select(cols)
    rest = (scored.join(kept, on=[S.EPISODE_ID, S.START_STEP], how="anti")
            .with_columns(**{S.CLASS: pl.lit(S.INDETERMINATE)}).select(cols))
    return pl.concat([kept, rest.cast(kept.schema)]).sort(cols[:2])


def _with_importance(path: str | os.PathLike, rows: pl.DataFrame) -> pl.DataFrame:
    """``rows`` with each chunk's importance g from `scores` (in order); every chunk must have one."""
    ds = Dataset.open(path)
    if not ds.has(S.SCORES):
        raise CarfError("has no `scores` table (the chunks' importance g)", path=str(path),
                        hint="run `carf score DS` first")
    g = ds.read(S.SCORES, [S.EPISODE_ID, S.START_STEP, S.IMPORTANCE])
    out = (rows.with_row_index("_order").join(g, on=[S.EPISODE_ID, S.START_STEP], how="left").sort("_order")
           .drop("_order"))
    missing = out.filter(pl.col(S.IMPORTANCE).is_null())
    if not missing.is_empty():
        raise CarfError(f"chunk {missing[S.START_STEP][0]} has no importance in `scores`", path=str(path),
                        episode=missing[S.EPISODE_ID][0], hint="run `carf score DS` again")
    return out


def soft_rows(path: str | os.PathLike, curated: pl.DataFrame, soft_width: float) -> pl.DataFrame:
    """carf_soft's chunks: the success rows of `curated` (weights 0) and every `scores` row of a failed
    episode, as class progressive with w_att = sigmoid((g - tau1)/s), w_rep = sigmoid((tau2 - g)/s)."""
    ds = Dataset.open(path)
    ths = ((ds.stage("score") or {}).get("config") or {}).get("thresholds")
    if not ds.has(S.SCORES) or not ths:
        raise CarfError("carf_soft needs the `scores` table and the thresholds of `carf score`", path=str(path),
                        hint="run `carf score DS` first")
    eps = ds.read(S.EPISODES, [S.EPISODE_ID, S.TASK, S.SUCCESS])
    scores = (ds.read(S.SCORES, [S.EPISODE_ID, S.START_STEP, S.IMPORTANCE])
              .join(eps.filter(pl.col(S.SUCCESS) == False), on=S.EPISODE_ID, how="inner"))  # noqa: E712
    missing = set(scores[S.TASK].unique().to_list()) - set(ths)
    if missing:
        raise CarfError(f"no stored thresholds for task {sorted(missing)[0]!r}", path=str(path),
                        hint="run `carf score DS` again")
    tau = pl.DataFrame({S.TASK: list(ths), "tau1": [float(ths[t]["tau1"]) for t in ths],
                        "tau2": [float(ths[t]["tau2"]) for t in ths]})
    width = soft_width * (pl.col("tau1") - pl.col("tau2"))
    g = pl.col(S.IMPORTANCE)
    fail = (scores.join(tau, on=S.TASK, how="left")
            .with_columns(w_att=1 / (1 + ((pl.col("tau1") - g) / width).exp()),
                          w_rep=1 / (1 + ((g - pl.col("tau2")) / width).exp()),
                          **{S.CLASS: pl.lit(S.PROGRESSIVE)})
            .select(S.EPISODE_ID, S.START_STEP, S.CLASS, "w_att", "w_rep"))
    fail = _annotated_weights(ds, fail)
    ok = (curated.filter(pl.col(S.CLASS) == S.SUCCESS_CLASS).select(S.EPISODE_ID, S.START_STEP, S.CLASS)
          .with_columns(w_att=pl.lit(0.0), w_rep=pl.lit(0.0)))
    return pl.concat([ok, fail.cast({"w_att": pl.Float64, "w_rep": pl.Float64})]).sort([S.EPISODE_ID, S.START_STEP])


def _annotated_weights(ds: Dataset, fail: pl.DataFrame) -> pl.DataFrame:
    """A person's class (`annotations`, docs/annotations.md) overrides g's soft weights: progressive
    (1, 0), failure-critical (0, 1); a chunk annotated indeterminate is left out."""
    from carf_data.annotate import (
        annotations,  # the one rule for which annotation covers a chunk (the latest wins)
    )

    ann = annotations.read(ds)
    if ann.is_empty():
        return fail
    person = annotations.resolve(fail.select(S.EPISODE_ID, S.START_STEP), ann)[S.CLASS]
    hard = person.is_not_null()
    return fail.with_columns(
        w_att=pl.when(hard).then((person == S.PROGRESSIVE).cast(pl.Float64)).otherwise(pl.col("w_att")),
        w_rep=pl.when(hard).then((person == S.FAILURE_CRITICAL).cast(pl.Float64)).otherwise(pl.col("w_rep")),
    ).filter(~hard | (person != S.INDETERMINATE))


def _steps_of(path: str | os.PathLike, rows: pl.DataFrame) -> pl.DataFrame:
    episodes = rows.select(S.EPISODE_ID).unique()
    return (Dataset.open(path).read(S.STEPS, [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION])
            .join(episodes, on=S.EPISODE_ID, how="semi").sort([S.EPISODE_ID, S.STEP]))


def quota_counts(present: np.ndarray, freq: np.ndarray, batch_size: int, min_share: float) -> np.ndarray:
    """Chunks per class in one batch: n_c = round(B * max(freq_c, min_share) / sum), >= 1, sum B."""
    share = np.where(present, np.maximum(freq, min_share), 0.0)
    share = share / share.sum()
    raw = share * batch_size
    counts = np.floor(raw).astype(np.int64)
    counts = np.where(present & (counts == 0), 1, counts)
    # Hand out what rounding left over (or take back an excess) by the largest remainders.
    order = np.argsort(-(raw - np.floor(raw)))
    while counts.sum() < batch_size:
        for c in order:
            if present[c] and counts.sum() < batch_size:
                counts[c] += 1
    while counts.sum() > batch_size:
        c = int(np.argmax(counts))
        counts[c] -= 1
    return counts


def epoch_batches(cls: torch.Tensor, batch_size: int, mode: str, min_share: float,
                  generator: torch.Generator) -> torch.Tensor:
    """(num_batches, B) chunk indices for one epoch (see the module docstring: quota / uniform)."""
    n = int(cls.shape[0])
    num_batches = max(1, math.ceil(n / batch_size))
    if mode == BALANCE_UNIFORM:
        reps = math.ceil(num_batches * batch_size / n)
        perm = torch.cat([torch.randperm(n, generator=generator) for _ in range(reps)])
        return perm[: num_batches * batch_size].reshape(num_batches, batch_size)
    k = len(S.CLASSES)
    freq = torch.bincount(cls, minlength=k).numpy()
    counts = quota_counts(freq > 0, freq / n, batch_size, min_share)
    parts = []
    for c in range(k):
        if counts[c] == 0:
            continue
        members = torch.nonzero(cls == c).squeeze(1)
        need = int(counts[c]) * num_batches
        reps = math.ceil(need / len(members))
        draws = torch.cat([members[torch.randperm(len(members), generator=generator)] for _ in range(reps)])
        parts.append(draws[:need].reshape(num_batches, int(counts[c])))
    return torch.cat(parts, 1)


class BatchStream:
    """One process's batches of ``size`` chunks out of ``members`` (chunk indices), epoch after epoch.

    An epoch is ``epoch_batches`` over the members' classes (quota or uniform) from ``generator`` alone,
    so two streams with their own generators never change each other's draws. Under DDP every rank draws
    the same epoch and takes every ``world``-th batch (equal counts on every rank)."""

    def __init__(self, members: torch.Tensor, cls: torch.Tensor, size: int, mode: str, min_share: float,
                 generator: torch.Generator, rank: int = 0, world: int = 1):
        self.members, self.cls, self.size = members, cls[members], size
        self.mode, self.min_share, self.gen, self.rank, self.world = mode, min_share, generator, rank, world
        self._queue: list[torch.Tensor] = []

    def epoch(self) -> torch.Tensor:
        """(batches, size) chunk indices: this rank's share of the next epoch."""
        local = epoch_batches(self.cls, self.size, self.mode, self.min_share, self.gen)
        per_rank = max(1, len(local) // self.world)  # equal counts on every rank, or DDP would wait forever
        local = local[(self.rank + self.world * torch.arange(per_rank)) % len(local)]
        return self.members[local]

    def next(self) -> torch.Tensor:
        """The next batch (size,), starting a new epoch when the last one is used up."""
        if not self._queue:
            self._queue = list(self.epoch().unbind(0))[::-1]
        return self._queue.pop()
