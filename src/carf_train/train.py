"""`carf train DS --method M --out RUN`: the training loop, top to bottom.

1. read the ``curated`` chunks and the ``steps`` they point at (``chunks.load_chunks``);
2. build the model: the velocity network (+ the classifier for ``cgfm``), and an EMA copy;
3. run ``cfg.steps`` optimiser steps, the same number for every method (``cfg.epochs`` passes
   instead only when steps is None, as in the paper's preset): the batches come in epochs of
   ceil(N / B) (class-balanced for the class-aware methods; the last epoch is cut where the budget
   ends), and for each batch sample t ~ U(0, 1) and x0 ~ N(0, I), compute the method's loss
   (``losses.method_loss``), step AdamW, update the EMA;
4. write the run folder::

       RUN/model.safetensors       EMA weights (what `carf eval` runs)
       RUN/model_last.safetensors  the raw weights after the last step
       RUN/norm.safetensors        state/action mean and std
       RUN/config.json             the full TrainConfig (+ dataset, dims, class counts in `extra`)
       RUN/metrics.csv             per epoch: loss and each term (L_suc, L_suc|fail, L_fail|fail, repulsion)
       RUN/summary.json            steps, epochs, seconds, class counts and the repulsion's activity
       RUN/curves.png              the same, plotted

Under ``torchrun --nproc-per-node N`` the loop runs data-parallel (DDP, gloo backend, CPU): every
process draws the same epoch's batches from the same seed and takes every N-th, so an epoch is
still one pass over the data and the effective batch is N x B; gradients are averaged by DDP,
metrics are all-reduced, and rank 0 writes the run folder.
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
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_train.cgfm import ChunkClassifier, classifier_loss
from carf_train.chunks import CLASS_INDEX, SUC, ChunkData, NormStats, epoch_batches, load_chunks
from carf_train.config import CARF_SOFT, CGFM, REPELLING, SUCCESS_ONLY, TrainConfig
from carf_train.ema import EMA
from carf_train.losses import TERMS, method_loss, per_chunk_error
from carf_train.policy import VelocityNet, flow_path

METRIC_COLUMNS = ("epoch", "loss", *TERMS, "classifier", "seconds", "samples_per_s")


class FlowModel(nn.Module):
    """The trained parameters: the velocity network and, for cgfm, the chunk classifier.

    ``forward`` returns the method's loss on a batch, so that DDP sees one module's forward."""

    def __init__(self, cfg: TrainConfig, obs_dim: int, action_dim: int):
        super().__init__()
        self.method, self.lambda1, self.lambda2 = cfg.method, cfg.lambda1, cfg.lambda2
        self.velocity = VelocityNet(action_dim, cfg.horizon, obs_dim, cfg.hidden, cfg.blocks, cfg.time_embed)
        self.classifier = (ChunkClassifier(action_dim, cfg.horizon, obs_dim, cfg.cls_hidden, cfg.time_embed)
                           if cfg.method == CGFM else None)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, cls: torch.Tensor, success: torch.Tensor,
                w_att: torch.Tensor | None = None, w_rep: torch.Tensor | None = None):
        x1 = actions
        x0 = torch.randn_like(x1)
        t = torch.rand(x1.shape[0], dtype=x1.dtype)  # uniform flow time
        x_t, v_star = flow_path(x0, x1, t)
        err = per_chunk_error(self.velocity(x_t, t, obs), v_star)
        loss, terms, present = method_loss(self.method, err, cls, self.lambda1, self.lambda2, w_att, w_rep)
        if self.classifier is not None:
            c_loss = classifier_loss(self.classifier(x_t.detach(), t, obs), success)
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


def _init_distributed() -> tuple[int, int]:
    """(rank, world size); joins the torchrun process group (gloo) when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def check_data(data: ChunkData, method: str, where: str) -> ChunkData:
    """The chunks a method trains on, or a CarfError if the data cannot support it."""
    has_success = bool((data.cls == SUC).any())
    if method == SUCCESS_ONLY:
        data = data.subset(data.cls == SUC)
    if not has_success and method != CGFM:
        raise CarfError(f"`curated` has no success chunks, which method {method} needs", path=where,
                        hint="add successful episodes, or use --method all_data")
    if method == CGFM and (data.success.min() == data.success.max()):
        raise CarfError("cgfm's classifier needs both successful and failed episodes in `curated`", path=where,
                        hint="use --method all_data")
    return data


def train(dataset: str | os.PathLike, out: str | os.PathLike, cfg: TrainConfig, progress=None,
          data: ChunkData | None = None, norm: NormStats | None = None) -> RunResult:
    """Train ``cfg.method`` on a dataset's curated chunks and write the run folder ``out``.

    ``progress``: a rich Progress (or None); ``data``: pre-loaded chunks (tests, benchmarks);
    ``norm``: the dataset's normalisation (default: fitted on its successful episodes)."""
    if Path(out).exists() and not Path(out).is_dir():  # before the training time is spent, not after
        raise CarfError("the run folder is a file", path=str(out), hint="pass another --out")
    run_folder = claim_run(dataset, out, cfg.method)  # read only: every rank checks, rank 0 writes
    rank, world = _init_distributed()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    where = str(dataset)
    if data is None:
        data = load_chunks(dataset, cfg.horizon, cfg.n_obs, cfg.pad, norm=norm,
                           soft_width=cfg.soft_width if cfg.method == CARF_SOFT else None)
    class_counts = data.class_counts()
    data = check_data(data, cfg.method, where)
    obs_dim = data.n_obs * data.state_dim

    torch.manual_seed(cfg.seed)  # same initial weights on every rank
    model = FlowModel(cfg, obs_dim, data.action_dim)
    ema = EMA(model, cfg.ema_decay)
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    torch.manual_seed(cfg.seed + 7919 * (rank + 1))  # ranks draw different noise and flow times

    metrics: list[dict[str, Any]] = []
    batch_gen = torch.Generator().manual_seed(cfg.seed)
    task = None
    start = time.perf_counter()
    seen = step = 0
    rep_batches = rep_active = 0
    rep_ratio = 0.0
    names = (*TERMS, "classifier")
    epoch = 0
    total: int | None = None  # the budget in steps, known once the first epoch's batch count is
    while total is None or step < total:
        t0 = time.perf_counter()
        batches = _my_batches(data, cfg, batch_gen, rank, world)
        per_epoch = len(batches)  # the same every epoch
        if total is None:
            total = cfg.steps if cfg.steps is not None else cfg.epochs * per_epoch
        batches = batches[: total - step]  # the last epoch ends with the budget
        if task is None and progress is not None and rank == 0:
            task = progress.add_task(f"train {cfg.method}", total=total)
        sums = torch.zeros(1 + len(names), dtype=torch.float64)  # loss, then each term
        counts = torch.zeros(1 + len(names), dtype=torch.float64)
        for idx in batches:
            b = data.batch(idx)
            loss, terms, present = net(b["obs"], b["actions"], b["cls"], b["success"], b.get("w_att"), b.get("w_rep"))
            if not torch.isfinite(loss):
                raise CarfError(f"the loss became {loss.item()} at epoch {epoch}", path=where,
                                hint="lower --lr or check the dataset for extreme values")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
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
            seen += len(idx)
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
        row["samples_per_s"] = len(batches) * cfg.batch_size * world / dt
        metrics.append(row)
        epoch += 1
    seconds = time.perf_counter() - start
    spread = _replica_spread(model) if world > 1 else 0.0
    has_r = cfg.method in REPELLING
    result = RunResult(Path(out), metrics, class_counts, seconds, seen * world / max(seconds, 1e-9), world,
                       steps=step, epochs=step / max(per_epoch, 1),
                       repulsion_active=(rep_active / rep_batches if rep_batches else 0.0) if has_r else None,
                       repulsion_ratio=(rep_ratio / rep_batches if rep_batches else 0.0) if has_r else None)
    if rank == 0:
        cfg.extra = {**cfg.extra, "dataset": str(dataset), "state_dim": data.state_dim,
                     "action_dim": data.action_dim, "class_counts": class_counts, "world_size": world,
                     "class_index": CLASS_INDEX, "replica_spread": spread}
        write_run(Path(out), cfg, model, ema.model, data, metrics, result, run_folder)
    if world > 1:
        dist.barrier()
        # The DDP wrapper's reducer holds the process group: drop it first so that the group (and its
        # gloo threads) is torn down here and not during interpreter exit, which can abort the process.
        del net
        gc.collect()
        dist.destroy_process_group()
    return result


def _my_batches(data: ChunkData, cfg: TrainConfig, gen: torch.Generator, rank: int, world: int) -> torch.Tensor:
    """This rank's share of one epoch's batches (every rank draws the same batches from the same seed)."""
    batches = epoch_batches(data.cls, cfg.batch_size, cfg.balance_mode, cfg.min_class_share, gen)
    per_rank = max(1, len(batches) // world)  # equal counts on every rank, or DDP would wait forever
    return batches[(rank + world * torch.arange(per_rank)) % len(batches)]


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
             "repulsion_ratio": result.repulsion_ratio, "world_size": result.world_size}, indent=2))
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
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
