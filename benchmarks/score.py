"""Benchmark of `carf score`: scorer inference in chunks per second, and training time on the sample.

    python benchmarks/score.py                  # inference on 500k chunks + the bundled sample
    python benchmarks/score.py --chunks 100000 --no-sample
    python benchmarks/score.py --no-sample --train-chunks 60000 --rss-episodes 200,2000   # issue 14 figures

1. Inference (issue 5 target: >= 100,000 chunks/s on this CPU): the default scorer (hidden 256, H = 16)
   on random step arrays shaped like the sample's (obs 20-D = state 19 + gripper, action 8-D), chunks
   gathered from the step arrays per batch as in the stage, ``scorer.predict`` (batched, inference mode).
   Reported for 1 torch thread and for torch's default thread count.
2. Training (target: under 60 s): `carf ingest` + `carf label` of ``samples/`` (as subprocesses), then
   ``score_dataset(retrain=True)`` with the default config in this process: the scorer's training
   seconds, the whole stage's seconds, validation MSE, detection and class fractions. Without
   ``samples/`` a factory dataset of the same size (40 successes + 16 failures x 150 steps) is used.
3. Threshold-only re-scoring (target: well under a second): ``score_dataset`` with a new tau1.
4. Training overhead (issue 14 target: >= 0.8): samples/s of ``scorer.train_scorer`` (its own
   ``train_seconds``, the loop alone), on in-memory step arrays and on the same arrays in mapped files
   as the stage trains on them (``score_bank``), against a bare loop in this process over the same
   chunks gathered once into in-memory tensors (same MLP, AdamW, batch 64, one shuffle per epoch), alternating, best of
   ``--repeat``, on CPU seconds (steadier than wall seconds on a shared machine) and wall seconds.
5. Peak RSS of the score stage (issue 14 target: RSS(largest) / RSS(smallest) <= 1.2): for each count in
   ``--rss-episodes``, a factory dataset (2/3 successful, 300 steps, 4 synthetic variants per success,
   `carf label`'s defaults otherwise) is built by one subprocess and scored by a fresh one with
   ``--rss-epochs`` epochs (peak memory does not depend on the number of epochs); the scoring process's
   ``ru_maxrss`` is reported.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from carf_data.core.store import Dataset  # noqa: E402
from carf_data.score import scorer  # noqa: E402
from carf_data.score.stage import ScoreConfig, score_dataset  # noqa: E402


def bench_inference(n_chunks: int, obs_dim: int, action_dim: int, threads: int | None, repeats: int = 3) -> float:
    rng = np.random.default_rng(0)
    lengths = np.full(n_chunks // 150, 150)
    n = int(lengths.sum())
    data = scorer.ChunkData.over(rng.normal(size=(n, obs_dim)).astype(np.float32),
                                 rng.normal(size=(n, action_dim)).astype(np.float32), lengths, 16)
    model = scorer.ProgressScorer(obs_dim, action_dim, 16, scorer.ScorerConfig().hidden)
    with scorer.torch_threads(threads):
        scorer.predict(model, scorer.ChunkData(data.obs, data.actions, data.rows[:1000], data.last, 16))  # warm-up
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            scorer.predict(model, data)
            best = min(best, time.perf_counter() - t0)
    return len(data) / best


def _mapped(data: scorer.ChunkData, folder: str) -> scorer.ChunkData:
    """The same chunks over step arrays in mapped files, as `carf score` trains on them (score_bank)."""
    from carf_data.score.bank import Scratch

    scratch = Scratch(folder)
    arrays = {}
    for name in ("obs", "actions", "last", "progress"):
        x = getattr(data, name)
        arrays[name] = scratch.array(x.shape, x.dtype)
        arrays[name][:] = x
    scratch.release()
    return scorer.ChunkData(arrays["obs"], arrays["actions"], data.rows, arrays["last"], data.horizon,
                            arrays["progress"], release=scratch.release)


def bench_training(n_chunks: int, epochs: int, repeats: int) -> dict[str, float]:
    """train_scorer's samples/s on in-memory and on mapped step arrays (the stage's), against a bare loop
    over pre-gathered tensors, best of ``repeats`` each."""
    rng = np.random.default_rng(0)
    lengths = np.full(max(1, n_chunks // 150), 150)
    n_steps = int(lengths.sum())
    data = scorer.ChunkData.over(rng.normal(size=(n_steps, 20)).astype(np.float32),
                                 rng.normal(size=(n_steps, 8)).astype(np.float32), lengths, 16,
                                 rng.random(n_steps).astype(np.float32))
    index = data.index()
    cfg = scorer.ScorerConfig(epochs=epochs)
    best = {f"{k}_{c}": np.inf for k in ("carf", "mapped", "bare") for c in ("cpu", "wall")}
    tmp = tempfile.mkdtemp(prefix="carf-bench-")
    mapped = _mapped(data, tmp)
    with scorer.torch_threads(1):
        x = torch.cat([torch.from_numpy(data.obs[index[:, 0]]), torch.from_numpy(data.actions[index]).flatten(1)], 1)
        y = torch.from_numpy(data.progress[index])
        for _ in range(repeats):
            for key, d in (("carf", data), ("mapped", mapped)):
                c0, t0 = time.process_time(), time.perf_counter()
                _, m = scorer.train_scorer(d, None, cfg)
                call_cpu, call_wall = time.process_time() - c0, time.perf_counter() - t0
                # train_seconds is the loop alone (not the final MSE pass); its CPU is the call's, pro rata.
                best[f"{key}_wall"] = min(best[f"{key}_wall"], m["train_seconds"])
                best[f"{key}_cpu"] = min(best[f"{key}_cpu"], call_cpu * m["train_seconds"] / call_wall)
            torch.manual_seed(0)
            net = scorer.ProgressScorer(20, 8, 16, cfg.hidden).net
            opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
            c0, t0 = time.process_time(), time.perf_counter()
            for _e in range(epochs):
                perm = torch.randperm(len(x))
                for s in range(0, len(x), cfg.batch_size):
                    b = perm[s:s + cfg.batch_size]
                    loss = torch.mean((net(x[b]) - y[b]) ** 2)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
            best["bare_cpu"] = min(best["bare_cpu"], time.process_time() - c0)
            best["bare_wall"] = min(best["bare_wall"], time.perf_counter() - t0)
    n = len(index) * epochs
    out = {f"train_samples_per_s_{k}": round(n / v) for k, v in best.items()}
    for key in ("carf", "mapped"):
        out[f"train_ratio_{key}_cpu"] = round(best["bare_cpu"] / best[f"{key}_cpu"], 3)
        out[f"train_ratio_{key}_wall"] = round(best["bare_wall"] / best[f"{key}_wall"], 3)
    out["train_chunks"] = len(index)
    return out


_BUILD = ("import sys, warnings; sys.path.insert(0, sys.argv[3]); from score_factory import make_labelled; "
          "n = int(sys.argv[1]); ok = (2 * n) // 3; "
          "make_labelled(sys.argv[2], variants=4, n_success=ok, n_failed=n - ok, num_steps=300, state_dim=19, "
          "action_dim=8, changes=(100, 200))")
_RSS = ("import sys, resource; from carf_data.score.stage import ScoreConfig, score_dataset; "
        "from carf_data.score.config import ScorerConfig; from carf_data.core.store import Dataset; "
        "score_dataset(Dataset.open(sys.argv[1]), ScoreConfig(scorer=ScorerConfig(epochs=int(sys.argv[2]))), "
        "retrain=True); print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")


def score_rss(episodes: int, epochs: int, tmp: Path) -> float:
    """Peak RSS (MiB) of a fresh process that scores a factory dataset of ``episodes`` episodes (2/3
    successful, 300 steps, 4 synthetic variants each), built beforehand by another process."""
    path = tmp / f"rss_{episodes}"
    subprocess.run([sys.executable, "-c", _BUILD, str(episodes), str(path), str(ROOT / "tests")], check=True,
                   capture_output=True, text=True)
    out = subprocess.run([sys.executable, "-c", _RSS, str(path), str(epochs)], check=True, capture_output=True,
                         text=True)
    return int(out.stdout.split()[-1]) / 1024  # Linux: KiB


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
    ap.add_argument("--train-chunks", type=int, default=0, help="also time training against a bare loop")
    ap.add_argument("--train-epochs", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rss-episodes", default="", help="comma-separated episode counts, e.g. 200,2000")
    ap.add_argument("--rss-epochs", type=int, default=1)
    args = ap.parse_args()
    out = {"torch": torch.__version__, "default_threads": torch.get_num_threads()}
    for threads in (1, None):
        cps = bench_inference(args.chunks, 20, 8, threads)
        key = f"inference_chunks_per_s_threads_{threads or torch.get_num_threads()}"
        out[key] = round(cps)
        print(f"inference, {threads or torch.get_num_threads()} thread(s): {cps:,.0f} chunks/s "
              f"({args.chunks:,} chunks, hidden {scorer.ScorerConfig().hidden})", flush=True)
    if args.train_chunks:
        t = bench_training(args.train_chunks, args.train_epochs, args.repeat)
        out.update(t)
        print(f"training: carf {t['train_samples_per_s_carf_cpu']:,} samples/CPU-s in memory, "
              f"{t['train_samples_per_s_mapped_cpu']:,} on mapped arrays (the stage's), bare loop "
              f"{t['train_samples_per_s_bare_cpu']:,}; ratio {t['train_ratio_carf_cpu']:.2f} in memory, "
              f"{t['train_ratio_mapped_cpu']:.2f} mapped (CPU; wall {t['train_ratio_carf_wall']:.2f} / "
              f"{t['train_ratio_mapped_wall']:.2f}; target >= 0.8; {t['train_chunks']:,} chunks x "
              f"{args.train_epochs} epoch(s); load {os.getloadavg()[0]:.1f})", flush=True)
    if args.rss_episodes:
        counts = [int(c) for c in args.rss_episodes.split(",")]
        with tempfile.TemporaryDirectory() as tmp:
            rss = {n: score_rss(n, args.rss_epochs, Path(tmp)) for n in counts}
        for n, a in rss.items():
            out[f"peak_rss_mib_{n}"] = round(a, 1)
            print(f"peak RSS of `carf score` on {n} episodes: {a:.0f} MiB", flush=True)
        lo, hi = min(counts), max(counts)
        out["rss_ratio"] = round(rss[hi] / rss[lo], 3)
        print(f"RSS({hi}) / RSS({lo}) = {out['rss_ratio']:.2f} (target <= 1.2)")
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
