"""Benchmark of `carf label`: steps labelled per second and peak memory, on one core.

    python benchmarks/label.py                       # 10 million steps (the issue's target: >= 2M steps/s)
    python benchmarks/label.py --steps 1000000 --stage-steps 200000

Three measurements:
1. labelling (the hot path): rescale, hysteresis, dwell, boundaries and progress labels over all
   steps of all episodes at once -- what "steps labelled per second" means;
2. synthetic failures from the successful episodes (rows written per second);
3. the whole stage, `label_dataset`, on a dataset written to disk (Parquet in and out).

Gripper signals are realistic: a smooth close/open ramp, sensor noise, chatter bursts near each switch
and grasps that stop short of fully closed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import tracemalloc
from collections import Counter
from pathlib import Path

os.environ.setdefault("POLARS_MAX_THREADS", "1")  # one core, as the target says
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

from carf_data.label import progress as P  # noqa: E402
from carf_data.label import subtasks as ST  # noqa: E402
from carf_data.label import synthetic as SY  # noqa: E402
from carf_data.label.stage import LabelConfig  # noqa: E402


def make_signals(total: int, seed: int = 0, min_len: int = 300, max_len: int = 1500):
    """Gripper signals of ~total steps: episodes of random length, each closing at ~1/3 and opening at ~2/3."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(min_len, max_len, size=total // ((min_len + max_len) // 2) + 1)
    lengths = lengths[np.cumsum(lengths) <= total]
    lengths = np.append(lengths, total - lengths.sum()) if total > lengths.sum() else lengths
    lengths = lengths[lengths > 0]
    off = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    eid = ST.episode_ids(off)
    t = (np.arange(total) - off[:-1][eid]) / lengths[eid]
    grasp = rng.uniform(0.45, 1.0, size=len(lengths))[eid]  # closes on objects of different widths
    g = grasp * np.clip((t - 1 / 3) * 40, 0, 1) * np.clip((2 / 3 - t) * 40, 0, 1)
    g += rng.normal(0, 0.02, total)
    chatter = rng.random(total) < 0.002
    g[chatter] = 1.0 - g[chatter]
    return np.clip(g, 0, 1).astype(np.float32), off


def measure(fn, repeat: int = 3):
    """Time fn ``repeat`` times (tracemalloc off: it slows allocation), then run it once under
    tracemalloc for the peak of numpy's allocations. Returns the output, (best, median) seconds, peak
    bytes and the RSS growth over the timed runs. The machine is shared: the best run is the one
    least disturbed by other processes, the median says how disturbed the others were."""
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
        del out
    rss = proc.memory_info().rss - rss0
    tracemalloc.start()
    out = fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, (min(times), float(np.median(times))), peak, rss


def bench_label(g, off, cfg: LabelConfig, repeat: int):
    def run():
        dwell = ST.dwell_steps(cfg.min_dwell, np.full(len(off) - 1, ST.FALLBACK_FPS))  # seconds -> steps, per episode
        sub, k = ST.segment(g, off, cfg.close_threshold, cfg.open_threshold, dwell, cfg.rescale, cfg.min_swing)
        return sub, k, P.progress_labels(sub, off, cfg.beta, cfg.t0)

    return measure(run, repeat)


def bench_synthetic(g, off, prog, cfg: LabelConfig, variants: int, action_dim: int, repeat: int):
    action = np.zeros((len(g), action_dim), np.float32)
    action[:, -1] = g
    keys = np.arange(len(off) - 1, dtype=np.uint64)
    return measure(lambda: SY.make_synthetic(g, action, prog, off, keys, action_index=-1, action_open=0.0,
                                             action_closed=1.0, variants=variants,
                                             perturbations=cfg.perturbations, width=cfg.width, seed=cfg.seed),
                   repeat)


def bench_stage(total: int, cfg: LabelConfig, action_dim: int):
    import pyarrow as pa

    from carf_data.core import schema as S
    from carf_data.core.store import Dataset
    from carf_data.label.stage import label_dataset

    g, off = make_signals(total, seed=1)
    lengths = np.diff(off)
    n_eps = len(lengths)
    ids = [f"ep_{i:05d}" for i in range(n_eps)]
    with tempfile.TemporaryDirectory() as tmp:
        ds = Dataset.create(Path(tmp) / "ds")
        eid = ST.episode_ids(off)
        flat = lambda dim: pa.ListArray.from_arrays(  # noqa: E731
            pa.array(np.arange(total + 1, dtype=np.int32) * dim), pa.array(np.zeros(total * dim, np.float32)))
        ds.write(S.STEPS, pa.table({
            S.EPISODE_ID: pa.array(ids).take(pa.array(eid)),
            S.STEP: pa.array(np.arange(total) - off[:-1][eid], pa.int32()),
            S.TIMESTAMP_NS: pa.array(np.arange(total) * 50_000_000, pa.int64()),
            S.STATE: flat(8), S.ACTION: flat(action_dim), S.GRIPPER: pa.array(g, pa.float32()),
            S.EE_POS: pa.nulls(total, pa.list_(pa.float32())),
        }))
        ds.write(S.EPISODES, pa.table({
            S.EPISODE_ID: ids, S.SOURCE: [f"{i}.mcap" for i in ids], S.SOURCE_SHA256: ["0" * 64] * n_eps,
            S.TASK: ["bench"] * n_eps, S.SUCCESS: [i % 3 != 0 for i in range(n_eps)],
            S.NUM_STEPS: pa.array(lengths, pa.int32()), S.FPS: [20.0] * n_eps, S.FAILURE_MODE: [None] * n_eps,
            S.FAILURE_STEP: pa.nulls(n_eps, pa.int32()), S.CAMERAS: [[] for _ in ids],
            S.NUM_SUBTASKS: pa.nulls(n_eps, pa.int16()),
        }))
        ds.record_stage("ingest", {"gripper": {"open": 0.0, "closed": 1.0, "action_index": -1, "action_open": 0.0,
                                              "action_closed": 1.0}}, "bench")
        proc = psutil.Process()
        rss0 = proc.memory_info().rss
        t = time.perf_counter()
        summary = label_dataset(ds, cfg)
        dt = time.perf_counter() - t
        return summary, dt, proc.memory_info().rss - rss0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=10_000_000)
    ap.add_argument("--variants", type=int, default=1, help="synthetic variants per successful episode (benchmark 2)")
    ap.add_argument("--action-dim", type=int, default=7)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs of benchmarks 1 and 2 (best and median shown)")
    ap.add_argument("--stage-steps", type=int, default=1_000_000, help="steps of the on-disk stage run (0: skip)")
    args = ap.parse_args(argv)
    print(machine_line(), flush=True)
    cfg = LabelConfig()
    mib = 1 / 2**20

    g, off = make_signals(args.steps)
    print(f"dataset: {args.steps:,} steps in {len(off) - 1:,} episodes; one core (POLARS_MAX_THREADS=1)")
    (sub, k, prog), (dt, med), peak, rss = bench_label(g, off, cfg, args.repeat)
    print(f"1. labelling: best {dt:.2f} s = {args.steps / dt / 1e6:.2f} M steps/s (median of {args.repeat}: "
          f"{args.steps / med / 1e6:.2f} M steps/s); peak traced memory "
          f"{peak * mib:.0f} MiB ({peak / args.steps:.0f} B/step), RSS growth {rss * mib:.0f} MiB; "
          f"K histogram {dict(sorted(Counter(k.tolist()).items()))}")
    syn, (dt, med), peak, rss = bench_synthetic(g, off, prog, cfg, args.variants, args.action_dim, args.repeat)
    rows = len(syn.row)
    print(f"2. synthetic ({args.variants} variant(s)/episode, action dim {args.action_dim}): {rows:,} rows, best "
          f"{dt:.2f} s = {rows / dt / 1e6:.2f} M rows/s (median {rows / med / 1e6:.2f}); peak traced memory "
          f"{peak * mib:.0f} MiB")
    del syn, sub, prog
    if args.stage_steps:
        summary, dt, rss = bench_stage(args.stage_steps, cfg, args.action_dim)
        print(f"3. whole stage on disk ({args.stage_steps:,} steps, {summary.variants} variants, "
              f"{summary.synthetic_rows:,} synthetic rows): {dt:.2f} s = {args.stage_steps / dt / 1e6:.2f} M steps/s; "
              f"RSS growth {rss * mib:.0f} MiB")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
