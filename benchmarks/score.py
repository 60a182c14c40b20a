"""Benchmark of `carf score`: scorer inference in chunks per second, and training time on the sample.

    python benchmarks/score.py                  # inference on 500k chunks + the bundled sample
    python benchmarks/score.py --chunks 100000 --no-sample

1. Inference (issue 5 target: >= 100,000 chunks/s on this CPU): the default scorer (hidden 256, H = 16)
   on random step arrays shaped like the sample's (obs 20-D = state 19 + gripper, action 8-D), chunks
   gathered from the step arrays per batch as in the stage, ``scorer.predict`` (batched, inference mode).
   Reported for 1 torch thread and for torch's default thread count.
2. Training (target: under 60 s): `carf ingest` + `carf label` of ``samples/`` (as subprocesses), then
   ``score_dataset(retrain=True)`` with the default config in this process: the scorer's training
   seconds, the whole stage's seconds, validation MSE, detection and class fractions. Without
   ``samples/`` a factory dataset of the same size (40 successes + 16 failures x 150 steps) is used.
3. Threshold-only re-scoring (target: well under a second): ``score_dataset`` with a new tau1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from carf_data import chunks, scorer  # noqa: E402
from carf_data.score import ScoreConfig, score_dataset  # noqa: E402
from carf_data.store import Dataset  # noqa: E402


def bench_inference(n_chunks: int, obs_dim: int, action_dim: int, threads: int | None, repeats: int = 3) -> float:
    rng = np.random.default_rng(0)
    lengths = np.full(n_chunks // 150, 150)
    _, _, index = chunks.chunk_index(lengths, 16)
    data = scorer.ChunkData(rng.normal(size=(len(index), obs_dim)).astype(np.float32),
                            rng.normal(size=(len(index), action_dim)).astype(np.float32), index)
    model = scorer.ProgressScorer(obs_dim, action_dim, 16, scorer.ScorerConfig().hidden)
    with scorer.torch_threads(threads):
        scorer.predict(model, scorer.ChunkData(data.obs, data.actions, index[:1000]))  # warm-up
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            scorer.predict(model, data)
            best = min(best, time.perf_counter() - t0)
    return len(index) / best


def sample_dataset(tmp: Path) -> tuple[Dataset, str]:
    samples = ROOT / "samples"
    ds_path = tmp / "ds"
    if (samples / "mapping.toml").is_file():
        carf = [sys.executable, "-m", "carf_cli.app"]
        subprocess.run([*carf, "ingest", str(samples), "--mapping", str(samples / "mapping.toml"), "--out",
                        str(ds_path)], check=True, capture_output=True)
        subprocess.run([*carf, "label", str(ds_path)], check=True, capture_output=True)
        return Dataset.open(ds_path), "samples/ (ingested and labelled with the defaults)"
    from score_factory import make_labelled

    make_labelled(ds_path, variants=4, n_success=40, n_failed=16, num_steps=150, state_dim=19, action_dim=8,
                  changes=(60,))
    return Dataset.open(ds_path), "factory dataset, 40 + 16 episodes x 150 steps (samples/ missing)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=500_000)
    ap.add_argument("--no-sample", action="store_true")
    args = ap.parse_args()
    out = {"torch": torch.__version__, "default_threads": torch.get_num_threads()}
    for threads in (1, None):
        cps = bench_inference(args.chunks, 20, 8, threads)
        key = f"inference_chunks_per_s_threads_{threads or torch.get_num_threads()}"
        out[key] = round(cps)
        print(f"inference, {threads or torch.get_num_threads()} thread(s): {cps:,.0f} chunks/s "
              f"({args.chunks:,} chunks, hidden {scorer.ScorerConfig().hidden})", flush=True)
    if not args.no_sample:
        with tempfile.TemporaryDirectory() as tmp:
            ds, what = sample_dataset(Path(tmp))
            t0 = time.perf_counter()
            r = score_dataset(ds, ScoreConfig(), retrain=True)
            stage = time.perf_counter() - t0
            m = r.metrics
            print(f"training on {what}: scorer {m['train_seconds']:.1f} s ({m['train_chunks']} chunks x "
                  f"{ScoreConfig().scorer.epochs} epochs), whole stage {stage:.1f} s")
            keys = ("val_mse", "constant_mse", "val_mse_success", "constant_mse_success", "recall", "recall_drop",
                    "false_alarm", "real_recall", "progressive_false_alarm", "class_fractions", "thresholds")
            print(json.dumps({k: m.get(k) for k in keys}, indent=1))
            t0 = time.perf_counter()
            th = next(iter(r.thresholds.values()))
            r2 = score_dataset(ds, ScoreConfig(tau1=th["tau1"] * 0.5))
            re = time.perf_counter() - t0
            print(f"threshold-only re-scoring: {re * 1000:.0f} ms ({r2.path})")
            out.update(sample=what, train_seconds=m["train_seconds"], stage_seconds=stage, reclassify_seconds=re,
                       **{k: m.get(k) for k in keys})
    print(json.dumps({k: v for k, v in out.items() if not isinstance(v, dict)}))


if __name__ == "__main__":
    main()
