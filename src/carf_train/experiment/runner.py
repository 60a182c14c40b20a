"""`carf experiment run`: prepare every cell's dataset, then train and evaluate every (method, seed)
on it, ``jobs`` at a time, skipping whatever is finished.

Each job runs in a worker process (spawned, one torch thread, killed with its parent through
PR_SET_PDEATHSIG on Linux) and ends by writing its record atomically, so a kill loses at most the
jobs in flight; the next ``run`` does those again and nothing else. A cell's dataset is prepared
(or prepared again, e.g. in a fresh clone that has the committed records but not the data) only
when one of its runs is unfinished.

Every run of a cell trains on the same dataset with the same normalisation (the cell's
``norm.safetensors``), for the same number of optimiser steps, and is evaluated on the same
``scenes`` initial conditions with the same sampling noise (``carf eval``'s common random numbers):
the methods differ in their loss and in the chunks it sees, nothing else.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import os
import platform
import signal
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_train.experiment import config as config_mod
from carf_train.experiment.plan import (
    Cell,
    Run,
    calibrations,
    cells,
    read_record,
    runs,
    write_record,
)


def _die_with_parent() -> None:
    """Worker initializer: SIGKILL this process when its parent dies (Linux), and one torch thread."""
    if platform.system() == "Linux":
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
        except OSError:
            pass
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)


def _find_cell(path: str, task: str, setting: str) -> Cell:
    exp = config_mod.load(path)
    return next(c for c in cells(exp) if c.task.name == task and c.setting == setting)


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine()}


def _train_eval(cell: Cell, dataset: Path, norm_path: Path | None, method: str, seed: int, run_dir: Path,
                ) -> dict[str, Any]:
    from carf_train.chunks import NormStats
    from carf_train.config import EvalConfig, make_config
    from carf_train.evaluate import evaluate
    from carf_train.train import train

    e = cell.exp
    norm = NormStats.load(norm_path) if norm_path is not None else None
    cfg = make_config(method=method, seed=seed, steps=cell.steps, threads=1, **cell.train)
    t0 = time.perf_counter()
    r = train(dataset, run_dir, cfg, norm=norm)
    train_s = time.perf_counter() - t0
    ev = evaluate(run_dir, cell.task.name, EvalConfig(episodes=e.scenes, seed=e.eval_seed, threads=1,
                                                      task=cell.task.name), out=run_dir / "eval.json")
    last = r.metrics[-1]
    return {
        "experiment": e.name, "task": cell.task.name, "setting": cell.setting, "method": method, "seed": seed,
        "steps": r.steps, "epochs": round(r.epochs, 3), "train_seconds": round(train_s, 2),
        "eval_seconds": round(ev.seconds, 2), "class_counts": r.class_counts,
        "scenes": ev.episodes, "eval_seed": e.eval_seed, "successes": ev.successes,
        "success_rate": ev.success_rate, "wilson95": list(ev.wilson95),
        "outcomes": [int(x) for x in ev.per_episode], "initial_seeds_digest": _seeds_digest(ev.initial_seeds),
        "repulsion_active": r.repulsion_active, "repulsion_ratio": r.repulsion_ratio,
        "last_epoch": {k: last.get(k) for k in ("loss", "L_suc", "L_suc|fail", "L_fail|fail", "repulsion")},
        "train_config": json.loads(cfg.to_json()), "machine": machine(),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _seeds_digest(seeds: list[int]) -> str:
    from carf_train.experiment.plan import digest

    return digest(seeds)


# ---- jobs (top-level functions: they run in worker processes) -----------------------------------
def job_prepare(path: str, task: str, setting: str) -> dict[str, Any]:
    from carf_train.experiment.prepare import prepare_cell

    return prepare_cell(_find_cell(path, task, setting))


def job_run(path: str, task: str, setting: str, method: str, seed: int) -> dict[str, Any]:
    cell = _find_cell(path, task, setting)
    run = Run(cell, method, seed)
    rec = {"fingerprint": run.fingerprint(), **_train_eval(cell, cell.dataset, cell.norm_path, method, seed,
                                                           run.run_dir)}
    write_record(run.record, rec)
    return rec


def job_calibrate(path: str, task: str, successes: int) -> dict[str, Any]:
    from carf_train.config import SUCCESS_ONLY
    from carf_train.experiment.prepare import prepare_calibration

    exp = config_mod.load(path)
    cal = next(c for c in calibrations(exp) if c.cell.task.name == task and c.successes == successes)
    ds = prepare_calibration(cal)
    rec = {"fingerprint": cal.fingerprint(), "calibration_successes": successes,
           **_train_eval(cal.cell, ds, None, SUCCESS_ONLY, 0, cal.data_dir / "run")}
    write_record(cal.record, rec)
    return rec


@dataclass
class Outcome:
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0


def _describe(rec: dict[str, Any]) -> str:
    if "success_rate" not in rec:
        ep = rec["episodes"]
        return f"{ep['success']} successful + {ep['failed']} failed episodes, curated {rec['curated_chunks']}"
    lo, hi = rec["wilson95"]
    return (f"{rec['successes']}/{rec['scenes']} = {100 * rec['success_rate']:.1f}% "
            f"(95% {100 * lo:.0f}-{100 * hi:.0f}), {rec['train_seconds']:.0f} s train + {rec['eval_seconds']:.0f} s eval")


def run_experiment(exp: config_mod.ExperimentConfig, jobs: int = 1, what: str = "runs", progress=None,
                   say: Callable[[str], None] = print, limit: int | None = None,
                   tasks: tuple[str, ...] = (), settings: tuple[str, ...] = ()) -> Outcome:
    """Do every unfinished job of ``exp`` (``what``: "runs" or "calibration"), ``jobs`` in parallel.

    ``limit``: stop submitting after this many jobs (for a quick look); ``tasks`` / ``settings``: only
    these (e.g. the MetaWorld tasks, from the environment that has MetaWorld)."""
    if jobs < 1:
        raise CarfError("--jobs must be >= 1")
    known = {t.name for t in exp.tasks}
    for t in tasks:
        if t not in known:
            raise CarfError(f"--task {t!r} is not a task of the experiment", path=str(exp.path),
                            hint=f"use one of {', '.join(sorted(known))}")
    for s_ in settings:
        if s_ not in config_mod.EPISODE_MODES:
            raise CarfError(f"unknown --setting {s_!r}", hint=f"use {' or '.join(config_mod.EPISODE_MODES)}")

    def wanted(cell: Cell) -> bool:
        return (not tasks or cell.task.name in tasks) and (not settings or cell.setting in settings)

    path = str(exp.path)
    out = Outcome()
    start = time.perf_counter()
    if what == "calibration":
        from carf_train.experiment.prepare import record_cell

        mine = [c for c in calibrations(exp) if wanted(c.cell)]
        todo_runs: list[Any] = [c for c in mine if read_record(c.record, c.fingerprint()) is None]
        out.skipped = [str(c.record) for c in mine if c not in todo_runs]
        needs_cell: dict[str, Cell] = {}
        for key in dict.fromkeys(c.cell.key for c in todo_runs):  # recorded once, before the parallel jobs
            record_cell(next(c.cell for c in todo_runs if c.cell.key == key))
    else:
        mine_runs = [r for r in runs(exp) if wanted(r.cell)]
        todo_runs = [r for r in mine_runs if read_record(r.record, r.fingerprint()) is None]
        out.skipped = [str(r.record) for r in mine_runs if r not in todo_runs]
        needs_cell = {r.cell.key: r.cell for r in todo_runs}
    if limit is not None:
        todo_runs = todo_runs[:limit]
        needs_cell = {k: c for k, c in needs_cell.items() if any(r.cell.key == k for r in todo_runs)}
    ready = {k for k, c in needs_cell.items()
             if read_record(c.dataset_record, c.fingerprint()) is not None and c.norm_path.is_file()
             and c.dataset.is_dir()}
    to_prepare = [c for k, c in needs_cell.items() if k not in ready]
    if out.skipped:
        say(f"{len(out.skipped)} finished record(s) skipped")
    if not todo_runs:
        say("nothing to do: every record is finished")
        return out
    say(f"{len(to_prepare)} dataset(s) to prepare, {len(todo_runs)} job(s) to run, {jobs} at a time")
    bar = progress.add_task(f"experiment {exp.name}", total=len(to_prepare) + len(todo_runs)) if progress else None
    log = exp.results / "experiment.log"
    log.parent.mkdir(parents=True, exist_ok=True)

    def note(line: str) -> None:
        say(line)
        with open(log, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {line}\n")

    queue: list[Any] = list(to_prepare) + list(todo_runs)
    inflight: dict[Future, Any] = {}
    preparing = {c.key for c in to_prepare}
    failed_cells: set[str] = set()
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_die_with_parent) as pool:
        while queue or inflight:
            # submit what can run: a cell's runs wait for its dataset
            i = 0
            while len(inflight) < jobs and i < len(queue):
                item = queue[i]
                if isinstance(item, Cell):
                    fut = pool.submit(job_prepare, path, item.task.name, item.setting)
                elif isinstance(item, Run) and item.cell.key in failed_cells:
                    queue.pop(i)
                    out.failed.append((str(item.record), "its dataset could not be prepared"))
                    continue
                elif isinstance(item, Run) and item.cell.key in preparing:
                    i += 1
                    continue
                elif isinstance(item, Run):
                    fut = pool.submit(job_run, path, item.cell.task.name, item.cell.setting, item.method, item.seed)
                else:
                    fut = pool.submit(job_calibrate, path, item.cell.task.name, item.successes)
                inflight[fut] = queue.pop(i)
            if not inflight:
                break
            finished, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            for fut in finished:
                item = inflight.pop(fut)
                label = _label(item)
                try:
                    rec = fut.result()
                except Exception as e:  # noqa: BLE001 - one job's failure is reported; the others go on
                    msg = str(e) if isinstance(e, CarfError) else "".join(traceback.format_exception_only(e)).strip()
                    out.failed.append((label, msg))
                    note(f"FAILED {label}: {msg}")
                    if isinstance(item, Cell):
                        preparing.discard(item.key)
                        failed_cells.add(item.key)
                else:
                    out.done.append(label)
                    note(f"done {label}: {_describe(rec)}")
                    if isinstance(item, Cell):
                        preparing.discard(item.key)
                if bar is not None:
                    progress.advance(bar)
    out.seconds = time.perf_counter() - start
    return out


def _label(item: Any) -> str:
    if isinstance(item, Cell):
        return f"{item.key} dataset"
    if isinstance(item, Run):
        return f"{item.cell.key} {item.name}"
    return f"{item.cell.task.name} calibration n={item.successes}"
