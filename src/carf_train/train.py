"""`carf train DS --method M --out RUN`: the training loop, top to bottom.

1. read the chunks (``chunks.load_chunks``): the successful-episode chunks every method shares, then
   the failed-episode chunks the method uses (``config.FAILED_CHUNKS``), and the ``steps`` they point at;
2. build the model: the velocity network (+ the classifier for ``cgfm``), and an EMA copy;
3. run ``cfg.steps`` optimiser steps, the same number for every method (``cfg.epochs`` passes over
   the successful chunks instead only when steps is None, as in the paper's preset). Each step draws
   B = ``batch_size`` successful-episode chunks from the success stream and, for a method with failed
   episodes, F = ``cfg.fail_size`` failed-episode chunks on top from the failed stream. Each stream has
   its own generator for its batches and for its noise x0 ~ N(0, I) and flow times t ~ U(0, 1), so
   for a seed the success sub-batch, its noise and its flow times are the same for every method
   (common random numbers: success_only's batches are the success part of every other method's).
   The network runs on each sub-batch apart (so that the success part's arithmetic is success_only's);
   the method's loss (``losses.method_loss``), fused AdamW and foreach clipping (``optim.py``), EMA;
4. write the run folder::

       RUN/model.safetensors       EMA weights (what `carf eval` runs)
       RUN/model_last.safetensors  the raw weights after the last step
       RUN/norm.safetensors        state/action mean and std
       RUN/config.json             the full TrainConfig (+ dataset, dims, class counts, and with
                                   --holdout-fraction the episodes held out, in `extra`)
       RUN/metrics.csv             per epoch: loss and each term (L_suc, L_suc|fail, L_fail|fail, repulsion)
       RUN/summary.json            steps, epochs, seconds, class counts, the chunks of each class the
                                   batches drew (in all, and per step mean / min / max), the repulsion's activity,
                                   the margin L_fail|fail / L_suc|fail per epoch and each class's error at the
                                   end under the EMA weights (``margin``)
       RUN/curves.png              the same, plotted

With ``--camera CAM`` (``cfg.cameras``) the policy is visuomotor (issue 29): a batch carries the frames
the observed steps see, {camera: (B, n_obs, 3, S, S) uint8}, beside the proprioceptive state, and
``vision.VisionObs`` (an image encoder per camera, trained from scratch with the policy through the
method's loss) turns them into the observation the velocity network is conditioned on. Each sub-batch
draws its random-shift offsets from its own noise generator, after its noise and flow times, so the
success sub-batch is still the same for every method. The run folder's config.json then holds the
cameras and the image size, and ``extra.vision`` the proprioceptive state columns and each camera's
codec and frame interval (what ``carf eval`` needs to show the policy what training showed it).

Under ``torchrun --nproc-per-node N`` the loop runs data-parallel (DDP, gloo backend, CPU): every
process draws the same epochs of both streams from the same seeds and takes every N-th batch, so an
epoch is still one pass over the successful chunks and the effective batch is N x (B + F); gradients
are averaged by DDP, metrics are all-reduced, and rank 0 writes the run folder.
"""

from __future__ import annotations

import csv
import gc
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors.torch import save_file
from torch import nn

from carf_data.core import outputs
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_train.cgfm import ChunkClassifier, classifier_loss
from carf_train.chunks import CLASS_INDEX, SUC, BatchStream, ChunkData, NormStats, load_chunks
from carf_train.config import BALANCE_UNIFORM, CGFM, FAILED_CHUNKS, FAILED_NONE, RA_BC, REPELLING, TrainConfig
from carf_train.ema import EMA
from carf_train.losses import TERMS, RunningDelta, method_loss, per_chunk_error
from carf_train.margin import chunk_errors, margin_over_training
from carf_train.optim import FusedAdamW, clip_grad_norm
from carf_train.policy import VelocityNet, flow_path
from carf_train.vision import SHIFT_PAD, VisionObs, shift_offsets

METRIC_COLUMNS = ("epoch", "loss", *TERMS, "classifier", "seconds", "samples_per_s")

# Seed offsets of the four random streams (success / failed batches, success / failed noise and flow
# times): the failed-episode streams never draw from the success streams' generators.
FAIL_BATCH_SEED = 1_000_003
NOISE_SEED = 7919
FAIL_NOISE_SEED = 104_729


class FlowModel(nn.Module):
    """The trained parameters: the velocity network and, for cgfm, the chunk classifier.

    ``forward`` returns the method's loss on a step's success sub-batch and failed sub-batch (or None),
    so that DDP sees one module's forward. A sub-batch is a dict of ``ChunkData.batch``'s tensors plus
    its noise ``x0`` and flow times ``t``. ``share_s``: the successful chunks' share of the method's
    chunks (all_data, cgfm, ra_bc; set by ``train``).

    ``obs_dim``: the size of a batch's ``obs`` (n_obs x the state columns it holds). With cameras
    (``cfg.cameras``), ``vision`` encodes ``obs`` and the batch's ``images`` into the observation the
    networks see (``observe``); cgfm's classifier sees it detached, so that its loss does not train the
    encoder and the velocity network stays all_data's."""

    def __init__(self, cfg: TrainConfig, obs_dim: int, action_dim: int):
        super().__init__()
        self.method, self.lambda1, self.lambda2, self.margin = cfg.method, cfg.lambda1, cfg.lambda2, cfg.repulsion_margin
        self.vision = None
        if cfg.cameras:
            if cfg.image_size is None:
                raise ValueError("a camera policy needs cfg.image_size (train() sets it from the data)")
            self.vision = VisionObs(cfg.cameras, cfg.image_size, cfg.n_obs, obs_dim // cfg.n_obs)
            obs_dim = self.vision.obs_dim
        self.velocity = VelocityNet(action_dim, cfg.horizon, obs_dim, cfg.hidden, cfg.blocks, cfg.time_embed)
        self.classifier = (ChunkClassifier(action_dim, cfg.horizon, obs_dim, cfg.cls_hidden, cfg.time_embed)
                           if cfg.method == CGFM else None)
        self.share_s = 1.0
        self.rabc = RunningDelta(cfg.rabc_kappa) if cfg.method == RA_BC else None

    def observe(self, b: dict[str, Any]) -> torch.Tensor:
        """The observation the networks see: the batch's ``obs``, or with cameras its encoding with the
        batch's ``images`` (random-shifted in train() mode, by ``shift`` where the batch has it)."""
        if self.vision is None:
            return b["obs"]
        return self.vision(b["obs"], b["images"], b.get("shift"))

    def _errors(self, b: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x_t, v_star = flow_path(b["x0"], b["actions"], b["t"])
        obs = self.observe(b)
        return per_chunk_error(self.velocity(x_t, b["t"], obs), v_star), x_t, obs

    def forward(self, s: dict[str, Any], f: dict[str, Any] | None = None):
        err_s, xt_s, obs_s = self._errors(s)
        err_f, xt_f, obs_f = self._errors(f) if f is not None else (None, None, None)
        rabc = None
        if self.rabc is not None:
            n_s, n_f = len(err_s), 0 if err_f is None else len(err_f)
            n = n_s + n_f
            pi = torch.cat([torch.full((n_s,), self.share_s * n / n_s),
                            torch.full((n_f,), (1 - self.share_s) * n / max(n_f, 1))])
            delta = s["importance"] if f is None else torch.cat([s["importance"], f["importance"]])
            rabc = self.rabc.weights(delta, pi)
        loss, terms, present = method_loss(
            self.method, err_s, self.lambda1, self.lambda2, err_f, None if f is None else f["cls"],
            None if f is None else f.get("w_att"), None if f is None else f.get("w_rep"), self.share_s, rabc,
            margin=self.margin)
        if self.classifier is not None:
            c_loss = classifier_loss(self.classifier(xt_s.detach(), s["t"], obs_s.detach()), s["success"])
            if f is not None:  # the same chunks as the velocity, each sub-batch at its share of the data
                c_f = classifier_loss(self.classifier(xt_f.detach(), f["t"], obs_f.detach()), f["success"])
                c_loss = self.share_s * c_loss + (1 - self.share_s) * c_f
            loss = loss + c_loss  # separate parameters: the sum trains both independently
            terms, present = {**terms, "classifier": c_loss}, {**present, "classifier": True}
        return loss, terms, present


@dataclass
class RunResult:
    out: Path
    metrics: list[dict[str, Any]]
    class_counts: dict[str, int]
    seconds: float
    samples_per_s: float
    world_size: int
    steps: int = 0  # optimiser steps taken
    epochs: float = 0.0  # steps / batches per epoch: the derived figure
    repulsion_active: float | None = None  # share of batches with R > 0 (None: the method has no R)
    repulsion_ratio: float | None = None  # mean over batches of lambda2 R / L_suc
    batch_class_counts: dict[str, Any] | None = None  # the chunks of each class the batches drew (batch_counts)
    warnings: list[str] | None = None  # probably-unintended settings, said once (e.g. a camera run on the whole state)
    chunk_error: dict[str, Any] | None = None  # per class, the EMA policy's error at the end (margin.chunk_errors)


def _init_distributed() -> tuple[int, int]:
    """(rank, world size); joins the torchrun process group (gloo) when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def check_data(data: ChunkData, method: str, where: str) -> None:
    """A CarfError if the data cannot support the method."""
    if not bool((data.cls[: data.n_success] == SUC).all()):
        raise ValueError("the successful-episode chunks must come first (chunks.load_chunks)")
    if data.n_success == 0:
        raise CarfError(f"`curated` has no success chunks, which method {method} needs (every method trains on "
                        "the same successful-episode chunks)", path=where, hint="add successful episodes")
    if method == CGFM and data.n_success == len(data):
        raise CarfError("cgfm's classifier needs both successful and failed episodes", path=where,
                        hint="use --method all_data")


def _sub_batch(data: ChunkData, idx: torch.Tensor, gen: torch.Generator) -> dict[str, Any]:
    """The chunks at ``idx`` with their noise x0 ~ N(0, I) and flow times t ~ U(0, 1), drawn from ``gen``
    (with cameras, then the random-shift offsets ``shift`` (B, cameras, n_obs, 2) too)."""
    b = data.batch(idx)
    b["x0"] = torch.randn(b["actions"].shape, generator=gen, dtype=b["actions"].dtype)
    b["t"] = torch.rand(len(idx), generator=gen, dtype=b["actions"].dtype)
    if data.images:
        n = len(idx) * len(data.images) * data.n_obs
        b["shift"] = shift_offsets(n, SHIFT_PAD, gen).reshape(len(idx), len(data.images), data.n_obs, 2)
    return b


def train(dataset: str | os.PathLike, out: str | os.PathLike, cfg: TrainConfig, progress=None,
          data: ChunkData | None = None, norm: NormStats | None = None) -> RunResult:
    """Train ``cfg.method`` on a dataset's chunks and write the run folder ``out``.

    ``progress``: a rich Progress (or None); ``data``: pre-loaded chunks (tests, benchmarks; the method's
    ``load_chunks``); ``norm``: the dataset's normalisation (default: fitted on its successful episodes)."""
    if Path(out).exists() and not Path(out).is_dir():  # before the training time is spent, not after
        raise CarfError("the run folder is a file", path=str(out), hint="pass another --out")
    run_folder = claim_run(dataset, out, cfg.method)  # read only: every rank checks, rank 0 writes
    rank, world = _init_distributed()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    where = str(dataset)
    if data is None:
        data = load_chunks(dataset, cfg.horizon, cfg.n_obs, cfg.pad, norm=norm, failed=FAILED_CHUNKS[cfg.method],
                           soft_width=cfg.soft_width, importance=cfg.method == RA_BC, cameras=cfg.cameras,
                           image_size=cfg.image_size, holdout=cfg.holdout_fraction)
    if cfg.holdout_fraction and not data.held_out:
        raise ValueError("cfg.holdout_fraction > 0 but the chunks given hold nothing out (load_chunks(holdout=...))")
    if data.cameras != cfg.cameras:
        raise ValueError(f"the chunks hold cameras {data.cameras}, the configuration names {cfg.cameras}")
    if cfg.cameras:
        cfg.image_size = data.image_size  # resolved from the recorded size when not given
    class_counts = data.class_counts()
    check_data(data, cfg.method, where)
    obs_dim = data.n_obs * data.state_dim
    n_s = data.n_success
    n_f = len(data) - n_s if FAILED_CHUNKS[cfg.method] != FAILED_NONE else 0
    fail_size = cfg.fail_size if n_f > 0 else 0

    torch.manual_seed(cfg.seed)  # same initial weights on every rank
    model = FlowModel(cfg, obs_dim, data.action_dim)
    model.share_s = n_s / (n_s + n_f)
    ema = EMA(model, cfg.ema_decay)
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    opt = FusedAdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)  # no torch._dynamo import

    # The success stream: B chunks per step, the same for every method at a seed; the failed stream on top.
    succ = BatchStream(torch.arange(n_s), data.cls, cfg.batch_size, BALANCE_UNIFORM, cfg.min_class_share,
                       torch.Generator().manual_seed(cfg.seed), rank, world)
    fail = (BatchStream(torch.arange(n_s, n_s + n_f), data.cls, fail_size, cfg.balance_mode, cfg.min_class_share,
                        torch.Generator().manual_seed(cfg.seed + FAIL_BATCH_SEED), rank, world)
            if fail_size else None)
    noise_s = torch.Generator().manual_seed(cfg.seed + NOISE_SEED * (rank + 1))  # ranks draw different noise
    noise_f = torch.Generator().manual_seed(cfg.seed + FAIL_NOISE_SEED * (rank + 1))

    metrics: list[dict[str, Any]] = []
    task = None
    start = time.perf_counter()
    seen = step = 0
    rep_batches = rep_active = 0
    rep_ratio = 0.0
    names = (*TERMS, "classifier")
    per_step_counts: list[torch.Tensor] = []
    epoch = 0
    total: int | None = None  # the budget in steps, known once the first epoch's batch count is
    while total is None or step < total:
        t0 = time.perf_counter()
        batches = succ.epoch()
        per_epoch = len(batches)  # the same every epoch
        if total is None:
            total = cfg.steps if cfg.steps is not None else cfg.epochs * per_epoch
        batches = batches[: total - step]  # the last epoch ends with the budget
        if task is None and progress is not None and rank == 0:
            task = progress.add_task(f"train {cfg.method}", total=total)
        sums = torch.zeros(1 + len(names), dtype=torch.float64)  # loss, then each term
        counts = torch.zeros(1 + len(names), dtype=torch.float64)
        for idx in batches:
            bs = _sub_batch(data, idx, noise_s)
            f_idx = fail.next() if fail is not None else None
            bf = _sub_batch(data, f_idx, noise_f) if f_idx is not None else None
            drawn = bs["cls"] if bf is None else torch.cat([bs["cls"], bf["cls"]])
            per_step_counts.append(torch.bincount(drawn, minlength=len(S.CLASSES)))
            loss, terms, present = net(bs, bf)
            if not torch.isfinite(loss):
                raise CarfError(f"the loss became {loss.item()} at epoch {epoch}", path=where,
                                hint="lower --lr or check the dataset for extreme values")
            opt.zero_grad()
            loss.backward()
            if cfg.grad_clip > 0:
                clip_grad_norm(model.parameters(), cfg.grad_clip)
            opt.step()
            ema.update(model)
            sums[0] += loss.item()
            counts[0] += 1
            values = {name: terms[name].item() for name in names if present.get(name, False)}  # one sync each
            for j, name in enumerate(names, 1):
                if name in values:
                    sums[j] += values[name]
                    counts[j] += 1
            if "repulsion" in values:  # the repulsion's activity: how often and how strongly
                rep_batches += 1
                rep_active += values["repulsion"] > 0
                rep_ratio += cfg.lambda2 * values["repulsion"] / max(values.get("L_suc", 0.0), 1e-12)
            seen += len(drawn)
            step += 1
            if task is not None:
                progress.advance(task)
        if world > 1:
            dist.all_reduce(sums)
            dist.all_reduce(counts)
        dt = time.perf_counter() - t0
        row: dict[str, Any] = {"epoch": epoch, "loss": sums[0].item() / max(counts[0].item(), 1)}
        for j, name in enumerate(names, 1):
            row[name] = sums[j].item() / counts[j].item() if counts[j] > 0 else None  # never present: empty
        row["seconds"] = dt
        row["samples_per_s"] = len(batches) * (cfg.batch_size + fail_size) * world / dt
        metrics.append(row)
        epoch += 1
    seconds = time.perf_counter() - start
    spread = _replica_spread(model) if world > 1 else 0.0
    has_r = cfg.method in REPELLING
    drawn_counts = batch_counts(torch.stack(per_step_counts), world)
    drawn_counts.update(success_batch_size=cfg.batch_size, fail_batch_size=fail_size)
    result = RunResult(Path(out), metrics, class_counts, seconds, seen * world / max(seconds, 1e-9), world,
                       steps=step, epochs=step / max(per_epoch, 1),
                       repulsion_active=(rep_active / rep_batches if rep_batches else 0.0) if has_r else None,
                       repulsion_ratio=(rep_ratio / rep_batches if rep_batches else 0.0) if has_r else None,
                       batch_class_counts=drawn_counts, warnings=list(data.warnings))
    if rank == 0:
        cfg.extra = {**cfg.extra, "dataset": str(dataset), "state_dim": data.full_state_dim,
                     "action_dim": data.action_dim, "class_counts": class_counts, "world_size": world,
                     "class_index": CLASS_INDEX, "replica_spread": spread,
                     **({"held_out": data.held_out} if data.held_out else {})}
        if cfg.cameras:  # what `carf eval` needs to rebuild the observation (module docstring)
            cfg.extra["vision"] = {"proprio_columns": data.proprio_columns, "cameras": data.camera_info}
        result.chunk_error = chunk_errors(ema.model, data)  # what the repulsion's margin sees at the end
        write_run(Path(out), cfg, model, ema.model, data, metrics, result, run_folder)
    if world > 1:
        dist.barrier()
        # The DDP wrapper's reducer holds the process group: drop it first so that the group (and its
        # gloo threads) is torn down here and not during interpreter exit, which can abort the process.
        del net
        gc.collect()
        dist.destroy_process_group()
    return result


def batch_counts(per_step: torch.Tensor, world: int = 1) -> dict[str, Any]:
    """The chunks of each class the batches drew, from one process's per-step counts (steps, classes): in
    all (summed over the processes under DDP) and per step (one process's batch: mean, min, max over
    every process's steps)."""
    total = per_step.sum(0).double()
    lo, hi = per_step.min(0).values, per_step.max(0).values
    if world > 1:
        dist.all_reduce(total)
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    steps = per_step.shape[0] * world
    return {"total": {c: int(total[i]) for i, c in enumerate(S.CLASSES)},
            "per_step": {c: {"mean": float(total[i]) / steps, "min": int(lo[i]), "max": int(hi[i])}
                         for i, c in enumerate(S.CLASSES)}}


def _replica_spread(model: nn.Module) -> float:
    """max - min over ranks of the sum of all weights: 0 when DDP kept the replicas in sync."""
    total = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum()
    hi, lo = total.clone(), total.clone()
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    return float(hi - lo)


def _save_weights(module: nn.Module, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in module.state_dict().items()}, str(tmp))
    os.replace(tmp, path)


RUNS_DIR = "runs"  # DS/runs/<method>: the default run folder
RUN_FILES = ("model.safetensors", "model_last.safetensors", "norm.safetensors", "config.json", "metrics.csv",
             "curves.png")  # what write_run writes (summary.json too, with a result)


def default_run(dataset: str | os.PathLike, method: str) -> Path:
    """DS/runs/<method>, the run folder of `carf train` without --out (confined: a symlink leading out is refused)."""
    return Dataset(dataset).subpath(RUNS_DIR, method)


def claim_run(dataset: str | os.PathLike, out: str | os.PathLike, method: str) -> outputs.Output:
    """The run folder as carf may write it (core/outputs.py): new, empty or an earlier run's; DS/runs/<method> is
    carf's own folder in the dataset (confined)."""
    out = Path(out)
    owned = out.absolute() == (Path(dataset) / RUNS_DIR / method).absolute()  # compared only: default_run confines
    if owned:
        default_run(dataset, method)
    return outputs.claim(out, "train", "--out", owned=owned)


def write_run(out: Path, cfg: TrainConfig, model: nn.Module, ema_model: nn.Module, data: ChunkData,
              metrics: list[dict[str, Any]], result: RunResult | None = None,
              run_folder: outputs.Output | None = None) -> None:
    run_folder = run_folder or outputs.claim(out, "train", "--out")
    outputs.begin(run_folder, [*RUN_FILES, "summary.json"])
    if result is not None:  # steps, derived epochs and the repulsion's activity (rank 0's batches under DDP)
        (out / "summary.json").write_text(json.dumps(
            {"method": cfg.method, "steps": result.steps, "epochs": result.epochs, "seconds": result.seconds,
             "class_counts": result.class_counts, "repulsion_active": result.repulsion_active,
             "repulsion_ratio": result.repulsion_ratio, "world_size": result.world_size,
             "batch_class_counts": result.batch_class_counts,
             "margin": margin_over_training(metrics), "chunk_error": result.chunk_error,
             **({"held_out": cfg.extra["held_out"]} if cfg.extra.get("held_out") else {}),
             **({"warnings": result.warnings} if result.warnings else {})}, indent=2))
    _save_weights(ema_model, out / "model.safetensors")
    _save_weights(model, out / "model_last.safetensors")
    data.norm.save(out / "norm.safetensors")
    (out / "config.json").write_text(cfg.to_json())
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
        w.writeheader()
        for row in metrics:
            w.writerow({k: ("" if row.get(k) is None else row[k]) for k in METRIC_COLUMNS})
    plot_curves(metrics, out / "curves.png", cfg.method)
    outputs.finish(run_folder, [*RUN_FILES, *(["summary.json"] if result is not None else [])])


def plot_curves(metrics: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [m["epoch"] for m in metrics]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    for name in ("loss", "L_suc", "L_suc|fail", "L_fail|fail", "classifier"):
        ys = [m.get(name) for m in metrics]
        if any(y is not None for y in ys):
            a.plot(epochs, [float("nan") if y is None else y for y in ys], label=name)
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_title(f"{title}: flow-matching terms")
    a.legend(fontsize=8)
    b.plot(epochs, [float("nan") if m.get("repulsion") is None else m["repulsion"] for m in metrics], color="C3")
    b.set_xlabel("epoch")
    b.set_title("repulsion ReLU(sg(L_suc|fail) - L_fail|fail)")
    margin = margin_over_training(metrics)
    if margin is not None:  # the margin opens (R > 0) only below 1
        c = b.twinx()
        c.plot(epochs, [float("nan") if r is None else r for r in margin["fail_over_progressive"]], color="C0",
               linestyle="--")
        c.axhline(1.0, color="C0", linewidth=0.6)
        c.set_ylabel("L_fail|fail / L_suc|fail (dashed)", color="C0")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
