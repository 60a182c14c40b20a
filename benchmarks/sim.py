"""Benchmark and measurements of the MuJoCo tasks (figures for docs/sim.md).

    MUJOCO_GL=egl python benchmarks/sim.py speed     # control steps/s per task, with and without rendering
    MUJOCO_GL=egl python benchmarks/sim.py record    # seconds to record 100 pick_lift episodes with images
    python benchmarks/sim.py rates --seeds 100       # expert success and injected-failure fail rates
                                                     # (--mode stop: failures end 1 s after the failure)
    python benchmarks/sim.py natural --seeds 100     # how often the near-miss expert fails by itself, and
                                                     # how many of those failures get a detected failure step
    python benchmarks/sim.py keypoint --seeds 40     # how often each keypoint perturbation really fails,
                                                     # translations by size (near-success failures, issue 28)

Options: --tasks pick_lift,pick_place,sequence (default: all), --seeds N, --steps N (speed).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

from carf_train.sim import TASKS, make_task  # noqa: E402
from carf_train.sim.failures import FailureConfig  # noqa: E402
from carf_train.sim.recorder import RecordConfig, failure_kinds_for, record, run_episode  # noqa: E402


def speed(tasks: list[str], steps: int) -> None:
    print(f"{'task':12s} {'render':>7s} {'steps/s':>9s}")
    for name in tasks:
        for render in (False, True):
            task = make_task(name, render=render, image_size=96)
            task.reset(0)
            rng = np.random.default_rng(0)
            actions = rng.uniform(-0.01, 0.01, (steps, task.action_dim)).astype(np.float32)
            t0 = time.perf_counter()
            for a in actions:
                if task.steps >= task.max_steps:
                    task.reset(task.steps)  # MetaWorld refuses steps past its time limit
                task.step(a)
                if render:
                    task.render()
            dt = time.perf_counter() - t0
            task.close()
            print(f"{name:12s} {str(render):>7s} {steps / dt:9.0f}")


def record_time(n: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        s = record("pick_lift", n, 0, d, RecordConfig(images=True))
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in s.paths)
    print(f"recorded {n} pick_lift episodes with 96x96 images at 10 Hz in {dt:.1f} s "
          f"({dt / n * 1000:.0f} ms/episode, {size / 1e6:.1f} MB)")


def rates(tasks: list[str], seeds: int, mode: str = "continue") -> None:
    cfg = RecordConfig(images=False, failure=FailureConfig(mode=mode))
    print(f"mode: {mode}")
    print("| task | episodes | expert success | " + "failure kind: really failed |")
    for name in tasks:
        task = make_task(name)
        ok = sum(run_episode(task, name, s, None, cfg).success for s in range(seeds))
        cells = []
        for kind in failure_kinds_for(name):
            failed = sum(not run_episode(task, name, 100_000 + s, kind, cfg).success for s in range(seeds))
            cells.append(f"{kind} {failed}/{seeds}")
        print(f"| {name} | {seeds} | {ok}/{seeds} | {', '.join(cells)} |", flush=True)


def keypoint(tasks: list[str], seeds: int, mode: str = "continue") -> None:
    """Fail rate of each keypoint perturbation (the task's own check at its time limit) and the median
    failure step; translations in three size bands, from near miss to a clear miss."""
    bands = [(0.005, 0.01), (0.01, 0.02), (0.02, 0.03)]
    print(f"mode: {mode}; failure seeds 100000..{100_000 + seeds - 1}")
    print("| task | kind | size (m) | really failed | median failure step |")
    print("| --- | --- | --- | --- | --- |")
    for name in tasks:
        task = make_task(name)
        for kind in failure_kinds_for(name, keypoint=True)[len(failure_kinds_for(name)):]:
            for lo, hi in (bands if kind == "translation" else [(None, None)]):
                fc = FailureConfig(mode=mode)
                if lo is not None:
                    fc = FailureConfig(mode=mode, translation_min=lo, translation_max=hi)
                cfg = RecordConfig(images=False, failure=fc)
                eps = [run_episode(task, name, 100_000 + s, kind, cfg) for s in range(seeds)]
                steps = sorted(e.failure_step for e in eps if not e.success and e.failure_step is not None)
                med = steps[len(steps) // 2] if steps else "–"
                size = f"{lo}-{hi}" if lo is not None else "–"
                print(f"| {name} | {kind} | {size} | {sum(not e.success for e in eps)}/{seeds} | {med} |", flush=True)


def natural(tasks: list[str], seeds: int, sigmas: list[float]) -> None:
    from dataclasses import replace

    from carf_train.sim.recorder import NATURAL

    print("| task | grasp sigma (m) | episodes | failed | with a detected failure step | median failure step |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in tasks:
        task = make_task(name)
        for sigma in sigmas:
            cfg = replace(RecordConfig(images=False), natural_grasp_sigma=sigma)
            eps = [run_episode(task, name, 200_000 + s, NATURAL, cfg) for s in range(seeds)]
            failed = [e for e in eps if not e.success]
            steps = [e.failure_step for e in failed if e.failure_step is not None]
            med = f"{np.median(steps):.0f}" if steps else "–"
            print(f"| {name} | {sigma} | {seeds} | {len(failed)} | {len(steps)} | {med} |", flush=True)
        task.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["speed", "record", "rates", "natural", "keypoint", "all"], nargs="?", default="all")
    ap.add_argument("--sigmas", default="0.008,0.012,0.016", help="near-miss grasp errors, m (natural)")
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--mode", choices=["continue", "stop"], default="continue", help="episode mode of the failures (rates)")
    args = ap.parse_args()
    print(machine_line(), flush=True)
    tasks = [t for t in args.tasks.split(",") if t]
    if args.what in ("speed", "all"):
        speed(tasks, args.steps)
    if args.what in ("record", "all"):
        record_time(100)
    if args.what in ("rates", "all"):
        rates(tasks, args.seeds, args.mode)
    if args.what in ("keypoint", "all"):
        keypoint(tasks, args.seeds, args.mode)
    if args.what in ("natural", "all"):
        natural(tasks, args.seeds, [float(x) for x in args.sigmas.split(",")])


if __name__ == "__main__":
    main()
