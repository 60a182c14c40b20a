"""Benchmark of `carf train`'s data path and `carf eval`'s rollouts.

1. Training samples/s through ``carf_train.train.train`` (the real data path: chunk gather indices,
   class-balanced batch sampler, EMA, metrics) against a bare PyTorch loop over the same model,
   optimiser and batch size on pre-materialised in-memory tensors, in the same process.
   Target: ratio >= 0.8 (loading is not the bottleneck). A second bare loop adds the gradient
   clipping and EMA update that `carf train` does, so that its ratio isolates the data path.
2. Rollout steps/s of ``carf_train.evaluate.evaluate`` in the pick_lift MuJoCo task, next to the
   task's own steps/s with a constant action (the simulator alone).
3. ``--step``: milliseconds per optimiser step of the training step alone (forward, backward, gradient
   clipping, AdamW, EMA on one batch of the velocity network), torch.optim's AdamW with
   ``nn.utils.clip_grad_norm_`` (the step before issue 30) against ``carf_train.optim`` (fused AdamW,
   foreach clipping), interleaved in one process, with each part timed apart; and, each in a fresh
   interpreter, the seconds to import ``carf_train.train`` and build the optimiser, and whether that
   imported ``torch._dynamo``.
4. ``--methods M1,M2,..``: ms per step of ``train()`` for each method on the same data (the price of
   the failed-episode sub-batch: success_only against carf, all_data, ...).

Every mode prints the machine's load average (1 min) beside its ratios.

    python benchmarks/train.py --dataset DS [--epochs 2] [--rounds 3] [--episodes 20] [--threads 1] [--json out.json]
    python benchmarks/train.py --step [--steps 300] [--rounds 5]
    python benchmarks/train.py --methods success_only,carf,all_data,ra_bc [--steps 300] [--rounds 3]

Without --dataset it records a small pick_lift dataset with the sim's expert (tests/train_factory.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def bare_loop(data, cfg, steps: int, extras: bool = False) -> float:
    """Samples/s of forward + backward + AdamW step on contiguous in-memory tensors of the success
    chunks, nothing else (``extras``: plus the gradient clipping and EMA update `carf train` does, to
    isolate its data path). Same optimiser as `carf train` (carf_train.optim.FusedAdamW)."""
    from carf_train.ema import EMA
    from carf_train.optim import FusedAdamW, clip_grad_norm
    from carf_train.train import FlowModel

    torch.manual_seed(cfg.seed)
    model = FlowModel(cfg, data.n_obs * data.state_dim, data.action_dim)
    opt = FusedAdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = EMA(model, cfg.ema_decay) if extras else None
    allb = data.batch(torch.arange(data.n_success))  # materialised once, outside the timing
    obs, act, cls, suc = (allb[k].contiguous() for k in ("obs", "actions", "cls", "success"))
    n, b = data.n_success, cfg.batch_size
    t0 = time.perf_counter()
    for i in range(steps):
        s = (i * b) % max(1, n - b)
        batch = {"obs": obs[s:s + b], "actions": act[s:s + b], "cls": cls[s:s + b], "success": suc[s:s + b]}
        batch["x0"], batch["t"] = torch.randn_like(batch["actions"]), torch.rand(len(batch["obs"]))
        loss, _, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        if ema is not None:
            clip_grad_norm(model.parameters(), cfg.grad_clip)
        opt.step()
        if ema is not None:
            ema.update(model)
    return steps * b / (time.perf_counter() - t0)


def _load() -> float:
    return os.getloadavg()[0]


def step_times(data, cfg, steps: int, fused: bool) -> dict[str, float]:
    """ms per step of one training step on batches of ``data`` (the velocity network's flow loss),
    with each part timed apart: forward + backward, clipping, AdamW, EMA."""
    from carf_train.ema import EMA
    from carf_train.optim import FusedAdamW, clip_grad_norm
    from carf_train.policy import VelocityNet, flow_path

    torch.manual_seed(cfg.seed)
    net = VelocityNet(data.action_dim, cfg.horizon, data.n_obs * data.state_dim, cfg.hidden, cfg.blocks,
                      cfg.time_embed)
    if fused:
        opt, clip = FusedAdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay), clip_grad_norm
    else:
        opt, clip = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay), \
            torch.nn.utils.clip_grad_norm_
    ema = EMA(net, cfg.ema_decay)
    b = data.batch(torch.arange(min(len(data), cfg.batch_size)))
    obs, x1 = b["obs"], b["actions"]
    parts = {"forward_backward": 0.0, "clip": 0.0, "adamw": 0.0, "ema": 0.0}
    clock = time.perf_counter
    for _ in range(steps):
        t0 = clock()
        x0 = torch.randn_like(x1)
        t = torch.rand(x1.shape[0])
        x_t, v = flow_path(x0, x1, t)
        loss = (net(x_t, t, obs) - v).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        t1 = clock()
        clip(net.parameters(), cfg.grad_clip)
        t2 = clock()
        opt.step()
        t3 = clock()
        ema.update(net)
        t4 = clock()
        for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            parts[k] += dt
    out = {k: 1000 * v / steps for k, v in parts.items()}
    out["step"] = sum(out.values())
    return out


def start_cost(fused: bool) -> dict[str, float | bool]:
    """In a fresh interpreter: seconds to import carf_train.train, to build the optimiser, and whether
    torch._dynamo got imported."""
    build = ("from carf_train.optim import FusedAdamW; o = FusedAdamW(m.parameters(), 1e-3, 0.0)" if fused else
             "o = torch.optim.AdamW(m.parameters(), lr=1e-3)")
    code = ("import sys, time, json; t0 = time.perf_counter(); import torch; import carf_train.train as T; "
            "t1 = time.perf_counter(); from carf_train.config import TrainConfig; "
            "m = T.FlowModel(TrainConfig(hidden=8, blocks=1), 4, 2); " + build + "; t2 = time.perf_counter(); "
            "print(json.dumps({'import_s': t1 - t0, 'optimiser_s': t2 - t1, "
            "'dynamo_imported': 'torch._dynamo' in sys.modules}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def step_benchmark(args) -> dict:
    from carf_train.chunks import load_chunks
    from carf_train.config import make_config

    ds = _dataset(args)
    cfg = make_config(method="success_only")
    data = load_chunks(ds, cfg.horizon, cfg.n_obs, cfg.pad, failed="none")
    step_times(data, cfg, 20, True)  # warm-up
    step_times(data, cfg, 20, False)
    rounds: dict[str, list[dict[str, float]]] = {"torch_optim": [], "fused": []}
    loads = [_load()]
    for _ in range(args.rounds):
        rounds["torch_optim"].append(step_times(data, cfg, args.steps, False))
        rounds["fused"].append(step_times(data, cfg, args.steps, True))
        loads.append(_load())
    med = {k: {p: float(np.median([r[p] for r in v])) for p in v[0]} for k, v in rounds.items()}
    starts = {"torch_optim": start_cost(False), "fused": start_cost(True)}
    return {"mode": "step", "date": time.strftime("%Y-%m-%d"), "batch_size": cfg.batch_size,
            "hidden": cfg.hidden, "blocks": cfg.blocks, "steps_per_round": args.steps, "rounds": args.rounds,
            "load_1min": loads, "cpus": os.cpu_count(), "ms_per_step_median": med,
            "ms_per_step_best": {k: min(r["step"] for r in v) for k, v in rounds.items()},
            "ratio_step_fused_over_torch_optim": med["fused"]["step"] / med["torch_optim"]["step"],
            "ratio_adamw": med["fused"]["adamw"] / med["torch_optim"]["adamw"],
            "ratio_clip": med["fused"]["clip"] / med["torch_optim"]["clip"], "start": starts}


def methods_benchmark(args) -> dict:
    from carf_train.config import make_config
    from carf_train.train import train

    ds = _dataset(args)
    methods = args.methods.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="carf-bench-"))
    times: dict[str, list[float]] = {m: [] for m in methods}
    counts: dict[str, dict] = {}
    loads = [_load()]
    for _ in range(args.rounds):
        for m in methods:
            r = train(ds, tmp / m, make_config(method=m, steps=args.steps))
            times[m].append(1000 * r.seconds / r.steps)
            counts[m] = json.loads((tmp / m / "summary.json").read_text()).get("batch_class_counts")
        loads.append(_load())
    med = {m: float(np.median(v)) for m, v in times.items()}
    base = med[methods[0]]
    return {"mode": "methods", "date": time.strftime("%Y-%m-%d"), "steps": args.steps, "rounds": args.rounds,
            "load_1min": loads, "cpus": os.cpu_count(), "ms_per_step_rounds": times, "ms_per_step_median": med,
            f"ratio_over_{methods[0]}": {m: v / base for m, v in med.items()}, "batch_class_counts": counts}


def _dataset(args) -> Path:
    if args.dataset is not None:
        return args.dataset
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from train_factory import make_pick_lift_dataset

    return make_pick_lift_dataset(Path(tempfile.mkdtemp(prefix="carf-bench-")) / "ds", n_success=20, n_failed=10).path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--method", default="success_only")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--step", action="store_true", help="time the optimiser step (mode 3)")
    ap.add_argument("--methods", help="time train() per method, comma-separated (mode 4)")
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.step or args.methods:
        out = step_benchmark(args) if args.step else methods_benchmark(args)
        print(json.dumps(out, indent=2))
        if args.json:
            args.json.write_text(json.dumps(out, indent=2))
        return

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
    data = load_chunks(ds, cfg.horizon, cfg.n_obs, cfg.pad, failed="none")
    load_s = time.perf_counter() - t0

    # The machine is shared: interleave the two paths, several rounds, and compare best-of and
    # median (contention only ever slows a round down).
    bare_loop(data, cfg, 5)  # warm-up (first-call allocations)
    steps = args.epochs * -(-data.n_success // cfg.batch_size)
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
        "dataset": str(ds), "chunks": len(data), "class_counts": data.class_counts(), "method": cfg.method,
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
