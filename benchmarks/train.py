"""Benchmark of `carf train`'s data path and `carf eval`'s rollouts.

1. Training samples/s through ``carf_train.train.train`` (the real data path: chunk gather indices,
   class-balanced batch sampler, EMA, metrics) against a bare PyTorch loop over the same model,
   optimiser and batch size on pre-materialised in-memory tensors, in the same process.
   Target: ratio >= 0.8 (loading is not the bottleneck). A second bare loop adds the gradient
   clipping and EMA update that `carf train` does, so that its ratio isolates the data path.
2. Rollout steps/s of ``carf_train.evaluate.evaluate`` in the pick_lift MuJoCo task, next to the
   task's own steps/s with a constant action (the simulator alone).

    python benchmarks/train.py --dataset DS [--epochs 2] [--rounds 3] [--episodes 20] [--threads 1] [--json out.json]

Without --dataset it records a small pick_lift dataset with the sim's expert (tests/train_factory.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def bare_loop(data, cfg, steps: int, extras: bool = False) -> float:
    """Samples/s of forward + backward + AdamW step on contiguous in-memory tensors, nothing else
    (``extras``: plus the gradient clipping and EMA update `carf train` does, to isolate its data path)."""
    from carf_train.ema import EMA
    from carf_train.train import FlowModel

    torch.manual_seed(cfg.seed)
    model = FlowModel(cfg, data.n_obs * data.state_dim, data.action_dim)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = EMA(model, cfg.ema_decay) if extras else None
    allb = data.batch(torch.arange(len(data)))  # materialised once, outside the timing
    obs, act, cls, suc = (allb[k].contiguous() for k in ("obs", "actions", "cls", "success"))
    n, b = len(data), cfg.batch_size
    t0 = time.perf_counter()
    for i in range(steps):
        s = (i * b) % max(1, n - b)
        loss, _, _ = model(obs[s:s + b], act[s:s + b], cls[s:s + b], suc[s:s + b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if ema is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if ema is not None:
            ema.update(model)
    return steps * b / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--method", default="carf")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from carf_train.chunks import load_chunks
    from carf_train.config import EvalConfig, make_config
    from carf_train.evaluate import evaluate
    from carf_train.sim import make_task
    from carf_train.train import train

    tmp = Path(tempfile.mkdtemp(prefix="carf-bench-"))
    ds = args.dataset
    if ds is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from train_factory import make_pick_lift_dataset

        ds = make_pick_lift_dataset(tmp / "ds", n_success=20, n_failed=10).path
    cfg = make_config(method=args.method, epochs=args.epochs)

    t0 = time.perf_counter()
    data = load_chunks(ds, cfg.horizon, cfg.n_obs, cfg.pad)
    load_s = time.perf_counter() - t0

    # The machine is shared: interleave the two paths, several rounds, and compare best-of and
    # median (contention only ever slows a round down).
    bare_loop(data, cfg, 5)  # warm-up (first-call allocations)
    steps = args.epochs * -(-len(data) // cfg.batch_size)
    real, bare, bare_x = [], [], []
    for _ in range(args.rounds):
        r = train(ds, tmp / "run", cfg)  # the real path: it reloads the tables (timed apart: load_chunks_s)
        real.append(r.samples_per_s)
        bare.append(bare_loop(data, cfg, steps))
        bare_x.append(bare_loop(data, cfg, steps, extras=True))
    real_sps, bare_sps = max(real), max(bare)

    ev = evaluate(tmp / "run", "pick_lift", EvalConfig(episodes=args.episodes, seed=0))
    task = make_task("pick_lift", render=False)
    task.reset(0)
    a = np.zeros(task.action_dim, np.float32)
    t0 = time.perf_counter()
    for _ in range(500):
        task.step(a)
    sim_sps = 500 / (time.perf_counter() - t0)

    out = {
        "dataset": str(ds), "chunks": len(data), "class_counts": data.class_counts(), "method": args.method,
        "batch_size": cfg.batch_size, "threads": args.threads, "load_chunks_s": load_s,
        "epochs_per_round": args.epochs, "rounds": args.rounds,
        "train_samples_per_s_rounds": real, "bare_loop_samples_per_s_rounds": bare,
        "train_samples_per_s_best": real_sps, "bare_loop_samples_per_s_best": bare_sps,
        "ratio_best": real_sps / bare_sps, "ratio_median": float(np.median(real) / np.median(bare)),
        "bare_with_clip_and_ema_samples_per_s_rounds": bare_x,
        "data_path_ratio_best": real_sps / max(bare_x),
        "data_path_ratio_median": float(np.median(real) / np.median(bare_x)),
        "eval_episodes": args.episodes, "eval_steps": ev.steps, "eval_steps_per_s": ev.steps_per_s,
        "sim_only_steps_per_s": sim_sps, "eval_success_rate": ev.success_rate,
    }
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
