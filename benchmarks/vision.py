"""Benchmark of the visuomotor policy (`carf train --camera`, `carf eval` on a camera run; issue 29).

1. **Encoder**: images/s through ``vision.ImageEncoder`` at each ``--sizes`` (forward + backward, as in
   training, and forward alone, as at a re-plan), one batch of ``--images`` frames.
2. **Training**: optimiser steps/s of ``train()`` for the camera policy against the state policy, same
   dataset, method and batch size.
3. **Data path**: samples/s of ``train()`` with a camera (``ChunkData.batch`` gathering the frames of
   each observed step, the shift offsets, the two streams, EMA, metrics) against a bare loop over the
   same model, optimiser, batch size and augmentation on pre-materialised contiguous tensors (images
   included), interleaved over ``--rounds``. Target: ratio >= 0.8.
4. **Eval**: ``evaluate()`` of the camera run in its task: policy (planning), simulation and rendering
   (render + JPEG encode as recorded + decode) milliseconds per control step, from the result's
   ``timing``.

The machine's load average is printed beside every figure: on a shared machine the numbers are noisy
(contention only ever slows a round down; compare the best of the rounds).

    python benchmarks/vision.py [--dataset DS --camera front] [--steps 10] [--rounds 3] [--episodes 2]
        [--sizes 64,96] [--image-size N] [--record-size N] [--json out.json]

Without --dataset it records a small pick_lift dataset with 96-pixel frames (`carf sim record`, ingest;
tests/train_factory.py; ``--record-size`` other than 96) and trains at the default image size (the recorded
size, at most 64), or at ``--image-size``: e.g. ``--record-size 32 --image-size 32 --sizes 32`` for the
visuomotor comparison's regime (experiments/visuomotor.toml).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _load() -> float:
    return os.getloadavg()[0]


def encoder_rate(size: int, n: int, rounds: int) -> dict[str, float]:
    from carf_train.vision import ImageEncoder

    enc = ImageEncoder(size)
    x = torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8)
    enc(x).sum().backward()  # warm-up
    train_s, fwd_s = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        enc.zero_grad()
        enc(x).sum().backward()
        train_s.append(time.perf_counter() - t0)
        with torch.no_grad():
            t0 = time.perf_counter()
            enc(x)
            fwd_s.append(time.perf_counter() - t0)
    return {"size": size, "images": n, "train_images_per_s": n / min(train_s),
            "forward_images_per_s": n / min(fwd_s), "load": _load()}


def bare_loop(data, cfg, steps: int) -> float:
    """Samples/s of forward + backward + AdamW + clipping + EMA on contiguous pre-gathered tensors of
    the success chunks (images included, shift offsets drawn as `carf train` does), nothing else."""
    from carf_train.ema import EMA
    from carf_train.optim import FusedAdamW, clip_grad_norm
    from carf_train.train import FlowModel
    from carf_train.vision import SHIFT_PAD, shift_offsets

    torch.manual_seed(cfg.seed)
    model = FlowModel(cfg, data.n_obs * data.state_dim, data.action_dim)
    opt = FusedAdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = EMA(model, cfg.ema_decay)
    n, b = data.n_success, cfg.batch_size
    allb = data.batch(torch.arange(n))  # materialised once, outside the timing
    obs, act = allb["obs"].contiguous(), allb["actions"].contiguous()
    ims = {c: v.contiguous() for c, v in (allb.get("images") or {}).items()}
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for i in range(steps):
        s = (i * b) % max(1, n - b)
        batch = {"obs": obs[s:s + b], "actions": act[s:s + b], "cls": allb["cls"][s:s + b],
                 "success": allb["success"][s:s + b]}
        batch["x0"], batch["t"] = torch.randn(batch["actions"].shape, generator=gen), torch.rand(b, generator=gen)
        if ims:
            batch["images"] = {c: v[s:s + b] for c, v in ims.items()}
            batch["shift"] = shift_offsets(b * len(ims) * data.n_obs, SHIFT_PAD, gen).reshape(b, len(ims), data.n_obs, 2)
        loss, _, _ = model(batch)
        opt.zero_grad()
        loss.backward()
        clip_grad_norm(model.parameters(), cfg.grad_clip)
        opt.step()
        ema.update(model)
    return steps * b / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path)
    ap.add_argument("--camera", default="front")
    ap.add_argument("--task", default="pick_lift")
    ap.add_argument("--steps", type=int, default=10, help="optimiser steps per round of the camera policy")
    ap.add_argument("--state-steps", type=int, default=100, help="optimiser steps of the state policy")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--sizes", default="64,96")
    ap.add_argument("--images", type=int, default=192, help="encoder batch: 64 + 32 chunks x 2 frames")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--image-size", type=int, default=None, help="train the camera policy at this size")
    ap.add_argument("--record-size", type=int, default=96, help="frame size of the recorded dataset (no --dataset)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from carf_train.chunks import load_chunks
    from carf_train.config import FAILED_CHUNKS, EvalConfig, make_config
    from carf_train.evaluate import evaluate
    from carf_train.train import train

    tmp = Path(tempfile.mkdtemp(prefix="carf-bench-vision-"))
    ds = args.dataset
    if ds is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from train_factory import make_camera_dataset

        ds = make_camera_dataset(tmp / "ds", n_success=8, n_failed=4, image_size=args.record_size).path
    out: dict = {"dataset": str(ds), "threads": args.threads, "load_start": _load(),
                 "note": "shared machine: noisy figures, best of the rounds"}

    out["encoder"] = [encoder_rate(int(s), args.images, args.rounds) for s in args.sizes.split(",")]

    cam = make_config(method="carf", steps=args.steps, cameras=(args.camera,), image_size=args.image_size)
    state = make_config(method="carf", steps=args.state_steps)
    r_state = train(ds, tmp / "state", state)
    r_cam = train(ds, tmp / "cam", cam)
    out["training"] = {"method": "carf", "batch": f"{cam.batch_size} + {cam.fail_size}",
                       "image_size": cam.image_size,
                       "state_steps_per_s": r_state.steps / r_state.seconds,
                       "camera_steps_per_s": r_cam.steps / r_cam.seconds,
                       "slowdown": (r_state.steps / r_state.seconds) / (r_cam.steps / r_cam.seconds), "load": _load()}

    so = make_config(method="success_only", steps=args.steps, cameras=(args.camera,), image_size=args.image_size)
    data = load_chunks(ds, so.horizon, so.n_obs, so.pad, failed=FAILED_CHUNKS["success_only"],
                       cameras=so.cameras, image_size=so.image_size)
    so.image_size = data.image_size
    bare_loop(data, so, 2)  # warm-up
    real, bare = [], []
    for _ in range(args.rounds):
        real.append(train(ds, tmp / "so", so).samples_per_s)
        bare.append(bare_loop(data, so, args.steps))
    out["data_path"] = {"method": "success_only", "steps_per_round": args.steps, "train_samples_per_s": real,
                        "bare_loop_samples_per_s": bare, "ratio_best": max(real) / max(bare),
                        "ratio_median": float(np.median(real) / np.median(bare)), "target": 0.8, "load": _load()}

    ev = evaluate(tmp / "cam", args.task, EvalConfig(episodes=args.episodes, batch_envs=args.episodes, seed=0))
    out["eval"] = {"task": args.task, "episodes": args.episodes, "steps": ev.steps, "steps_per_s": ev.steps_per_s,
                   **(ev.timing or {}), "load": _load()}
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
