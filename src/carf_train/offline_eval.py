"""`carf eval RUN --dataset DS`: a trained policy against recorded episodes it did not train on, no simulator.

A run trained with ``--holdout-fraction`` left some successful and some failed episodes out
(``chunks.held_out_episodes``, named in its ``config.json`` ``extra.held_out``). For every chunk of those
episodes (the rows of `curated`: observation at t, the H recorded actions from t, built as in training,
``chunks.build_chunks`` with the run's normalisation), the policy samples ``samples`` chunks from the
observation, each from its own noise (one generator seeded with ``seed``, drawn in the chunks' order:
every method evaluated on a dataset at a seed sees the same noise), and each sampled chunk is compared
with the recorded one in normalised units (each action dimension divided by its training std):

- **successful episodes**: the RMSE per action dimension, ``sqrt(mean over chunks, samples, H of
  (a_hat_j - a_j)^2)``, and over every dimension (``rmse``); beside them the same for the *mean-action
  predictor* (always the training mean: about 1 on data like the training data), the number a policy
  that learnt nothing reaches;
- **failed episodes**: the same RMSE over every dimension at the chunks `curated` calls failure-critical
  and at those it calls progressive, and their ratio ``failure_critical / progressive``: above 1, the
  policy's chunks stay further from what the robot did where it failed than from what it did while it was
  still making progress (what CARF's repulsion aims at); the mean-action predictor's distances beside them.

What these numbers do and do not predict: docs/method.md ("Offline evaluation on recorded episodes").
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from carf_data.core import outputs
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_train.chunks import CLASS_INDEX, ChunkData, build_chunks, load_tables
from carf_train.config import EvalConfig
from carf_train.evaluate import Policy
from carf_train.policy import euler_sample

BATCH = 1024  # chunks sampled together


@dataclass
class OfflineResult:
    run: str
    method: str
    dataset: str
    seed: int
    samples: int  # sampled chunks per recorded chunk
    flow_steps: int
    success: dict[str, Any]  # episodes, chunks, rmse_per_dim, rmse, baseline_rmse_per_dim, baseline_rmse
    failed: dict[str, Any] | None  # episodes, progressive / failure_critical {chunks, rmse, baseline_rmse}, ratio
    saved: str | None = None

    def to_json(self) -> str:
        return json.dumps({"kind": "offline", **asdict(self)}, indent=2)


def held_out_of(run: str | os.PathLike, policy: Policy) -> dict[str, list[str]]:
    """The run's held-out episodes, or a CarfError saying how to get a run that has some."""
    held = policy.cfg.extra.get("held_out") or {}
    if not held.get("success"):
        why = ("was trained on every successful episode" if not policy.cfg.holdout_fraction else
               f"holds out no successful episode (--holdout-fraction {policy.cfg.holdout_fraction:g} of too few)")
        raise CarfError(f"{why}, so there is nothing to evaluate it on offline", path=str(run),
                        hint="train it again with `carf train DS --holdout-fraction 0.2 ...`, or evaluate it in a "
                             "simulator with `carf eval RUN --task T`")
    return held


def offline_evaluate(run: str | os.PathLike, dataset: str | os.PathLike | None = None, cfg: EvalConfig | None = None,
                     out: str | os.PathLike | None = None, sample=None) -> OfflineResult:
    """Evaluate the run on its held-out episodes of ``dataset`` (default: the dataset it was trained on); save
    the result JSON to ``out`` (default ``RUN/eval/offline_seed<S>.json``) and return it.

    ``sample(obs, x0) -> chunks`` (normalised) replaces the policy's sampler (tests: a known predictor)."""
    cfg = cfg or EvalConfig()
    if cfg.samples < 1 or (cfg.flow_steps is not None and cfg.flow_steps < 1):
        raise CarfError("--samples and --flow-steps must be >= 1")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    run = Path(run)
    policy = Policy(run, cfg.flow_steps, cfg.guidance_scale)
    if policy.cameras:
        raise CarfError(f"is a camera run ({', '.join(policy.cameras)}); offline evaluation reads states only so far",
                        path=str(run), hint="evaluate it in a simulator with `carf eval RUN --task T`")
    held = held_out_of(run, policy)
    dataset = Path(dataset if dataset is not None else policy.cfg.extra.get("dataset", ""))
    out = Path(out) if out else run / "eval" / f"offline_seed{cfg.seed}.json"
    if out.is_dir():
        raise CarfError("is a folder; --out names the result JSON file", path=str(out), hint="e.g. --out RUN/offline.json")
    outputs.claim_file(out, "--out", ours=_is_result)
    curated, steps = _held_out_tables(dataset, held, run)
    data = build_chunks(curated, steps, policy.cfg.horizon, policy.cfg.n_obs, policy.cfg.pad, norm=policy.norm,
                        where=str(dataset))
    if data.state_dim != policy.state_dim or data.action_dim != policy.action_dim:
        raise CarfError(f"has state/action dims {data.state_dim}/{data.action_dim}, the run was trained on "
                        f"{policy.state_dim}/{policy.action_dim}", path=str(dataset),
                        hint="evaluate on the dataset the run was trained on")
    if sample is None:
        def sample(obs: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
            return euler_sample(policy.velocity, obs, tuple(x0.shape[1:]), policy.flow_steps, x0=x0)
    err, base = _errors(data, cfg.samples, torch.Generator().manual_seed(cfg.seed), sample)
    cls = data.cls.numpy()
    ok = cls == CLASS_INDEX[S.SUCCESS_CLASS]
    success = {"episodes": held["success"], "chunks": int(ok.sum()),
               "rmse_per_dim": _rmse(err[ok], per_dim=True), "rmse": _rmse(err[ok]),
               "baseline_rmse_per_dim": _rmse(base[ok], per_dim=True), "baseline_rmse": _rmse(base[ok])}
    failed = None
    if held.get("failed"):
        failed = {"episodes": held["failed"]}
        for c in (S.FAILURE_CRITICAL, S.PROGRESSIVE):
            m = cls == CLASS_INDEX[c]
            failed[c] = {"chunks": int(m.sum()), "rmse": _rmse(err[m]) if m.any() else None,
                         "baseline_rmse": _rmse(base[m]) if m.any() else None}
        fc, pr = failed[S.FAILURE_CRITICAL]["rmse"], failed[S.PROGRESSIVE]["rmse"]
        failed["ratio"] = fc / pr if fc is not None and pr else None
        fcb, prb = failed[S.FAILURE_CRITICAL]["baseline_rmse"], failed[S.PROGRESSIVE]["baseline_rmse"]
        failed["baseline_ratio"] = fcb / prb if fcb is not None and prb else None
    result = OfflineResult(str(run), policy.cfg.method, str(dataset), cfg.seed, cfg.samples, policy.flow_steps,
                           success, failed)
    out.parent.mkdir(parents=True, exist_ok=True)
    result.saved = str(out)
    out.write_text(result.to_json())
    outputs.add_files([out])
    return result


def _held_out_tables(dataset: Path, held: dict[str, list[str]], run: Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """The `curated` rows (success, progressive, failure-critical) of the held-out episodes and their steps."""
    if not (dataset / "carf.json").is_file():
        raise CarfError("is not a carf dataset (the run names it as its training data)", path=str(dataset),
                        hint="pass the dataset the run was trained on with --dataset DS")
    curated, _ = load_tables(dataset, steps=False)
    ids = [e for kind in ("success", "failed") for e in held.get(kind, [])]
    missing = sorted(set(ids) - set(curated.get_column(S.EPISODE_ID).unique().to_list()))
    if missing:
        raise CarfError(f"has no `curated` chunks of {len(missing)} of the run's held-out episodes "
                        f"(e.g. {missing[0]})", path=str(dataset),
                        hint=f"evaluate on the dataset the run was trained on ({run / 'config.json'} names it)")
    rows = curated.filter(pl.col(S.EPISODE_ID).is_in(ids)).sort([S.EPISODE_ID, S.START_STEP])
    steps = (Dataset.open(dataset).read(S.STEPS, [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION])
             .filter(pl.col(S.EPISODE_ID).is_in(ids)).sort([S.EPISODE_ID, S.STEP]))
    return rows, steps


def _errors(data: ChunkData, samples: int, gen: torch.Generator, sample) -> tuple[np.ndarray, np.ndarray]:
    """Per chunk and action dimension: the mean over samples and H of the squared error of the sampled chunks
    (N, A), and of the mean-action predictor (the normalised zero) (N, A)."""
    n, h, a = len(data), data.horizon, data.action_dim
    err = np.zeros((n, a), np.float64)
    base = np.zeros((n, a), np.float64)
    for lo in range(0, n, BATCH):
        idx = torch.arange(lo, min(lo + BATCH, n))
        b = data.batch(idx)
        x0 = torch.randn((len(idx) * samples, h, a), generator=gen)
        obs = b["obs"].repeat_interleave(samples, 0)
        with torch.no_grad():
            chunks = sample(obs, x0).reshape(len(idx), samples, h, a)
        target = b["actions"][:, None]
        err[lo:lo + len(idx)] = ((chunks - target) ** 2).double().mean((1, 2)).numpy()
        base[lo:lo + len(idx)] = (b["actions"] ** 2).double().mean(1).numpy()
    return err, base


def _rmse(sq: np.ndarray, per_dim: bool = False):
    """The root of the mean squared error over chunks (per dimension, or over every dimension too)."""
    if per_dim:
        return [float(x) for x in np.sqrt(sq.mean(0))]
    return float(np.sqrt(sq.mean()))


def _is_result(path: Path) -> bool:
    """Whether ``path`` holds an earlier offline result (which a new one may replace)."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and d.get("kind") == "offline" and {"method", "success"} <= d.keys()
