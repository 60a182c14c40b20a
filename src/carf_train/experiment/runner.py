"""`carf experiment run`: prepare every cell's dataset, then train and evaluate every (method, seed)
on it, ``jobs`` at a time, skipping whatever is finished.

Each job runs in a worker process (spawned, one torch thread, killed with its parent through
PR_SET_PDEATHSIG on Linux), or with ``ray`` as one Ray task on any node of a cluster (the experiment
file, the results folder and the data must then be paths every node sees under the same name), and
returns its record; the driver alone writes it, atomically, so a kill loses at most the jobs in
flight; the next ``run`` does those again and nothing else. A record whose fingerprint matches but
that is stale otherwise (its dataset or its resolved training configuration changed: see
``provenance``) is kept and reported, and ``rerun_stale`` redoes it. A cell's dataset is prepared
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
import math
import multiprocessing as mp
import os
import platform
import signal
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_train.experiment import config as config_mod
from carf_train.experiment.plan import (
    Calibration,
    Cell,
    Run,
    Variant,
    baseline_runs,
    calibrations,
    cells,
    read_record,
    runs,
    write_record,
)
from carf_train.experiment.provenance import judge_calibration, judge_run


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


def _one_thread() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)


def _train_eval(cell: Cell, dataset: Path, norm_path: Path | None, method: str, seed: int, run_dir: Path,
                eval_seed: int | None = None) -> dict[str, Any]:
    from carf_train.chunks import NormStats
    from carf_train.config import EvalConfig, make_config
    from carf_train.evaluate import evaluate
    from carf_train.experiment.provenance import provenance
    from carf_train.train import train

    _one_thread()
    e = cell.exp
    eval_seed = e.eval_seed if eval_seed is None else eval_seed
    norm = NormStats.load(norm_path) if norm_path is not None else None
    cfg = make_config(method=e.loss(method), seed=seed, steps=cell.steps, threads=1, **cell.train_for(method))
    t0 = time.perf_counter()
    r = train(dataset, run_dir, cfg, norm=norm)
    train_s = time.perf_counter() - t0
    ev = evaluate(run_dir, cell.task.name, EvalConfig(episodes=e.scenes, seed=eval_seed, threads=1,
                                                      task=cell.task.name), out=run_dir / "eval.json")
    last = r.metrics[-1]
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else {}
    return {
        "experiment": e.name, "task": cell.task.name, "setting": cell.setting, "method": method, "seed": seed,
        "steps": r.steps, "epochs": round(r.epochs, 3), "train_seconds": round(train_s, 2),
        "eval_seconds": round(ev.seconds, 2), "class_counts": r.class_counts,
        # what the training side records of its batches' classes (per step), as summary.json holds it
        **{k: v for k, v in summary.items() if "class_count" in k and k != "class_counts"},
        "scenes": ev.episodes, "eval_seed": eval_seed, "successes": ev.successes,
        "success_rate": ev.success_rate, "wilson95": list(ev.wilson95),
        "outcomes": [int(x) for x in ev.per_episode], "initial_seeds_digest": _seeds_digest(ev.initial_seeds),
        "repulsion_active": r.repulsion_active, "repulsion_ratio": r.repulsion_ratio,
        "last_epoch": {k: last.get(k) for k in ("loss", "L_suc", "L_suc|fail", "L_fail|fail", "repulsion")},
        # what the margin sees at the end (margin.chunk_errors without the per-chunk errors): run folders are not
        # committed, so the record keeps the per-class means and the failure-critical / progressive ratio
        **({"chunk_error": {k: ({kk: vv for kk, vv in v.items() if kk != "errors"} if isinstance(v, dict) else v)
                            for k, v in ce.items()}} if isinstance(ce := summary.get("chunk_error"), dict) else {}),
        "train_config": json.loads(cfg.to_json()), "variant": cell.variant(method), "machine": machine(),
        "provenance": provenance(dataset, run_dir / "norm.safetensors"),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _seeds_digest(seeds: list[int]) -> str:
    from carf_train.experiment.plan import digest

    return digest(seeds)


# ---- jobs (top-level functions: they run in worker processes or as Ray tasks, and return the record
# that the driver writes) ---------------------------------------------------------------------------
def job_prepare(path: str, task: str, setting: str) -> dict[str, Any]:
    from carf_train.experiment.prepare import prepare_cell

    _one_thread()
    return prepare_cell(_find_cell(path, task, setting))


def job_prepare_variant(path: str, task: str, setting: str, method: str) -> dict[str, Any]:
    from carf_train.experiment.prepare import prepare_variant

    _one_thread()
    return prepare_variant(Variant(_find_cell(path, task, setting), method))


def job_run(path: str, task: str, setting: str, method: str, seed: int) -> dict[str, Any]:
    cell = _find_cell(path, task, setting)
    run = Run(cell, method, seed)
    return {"fingerprint": run.fingerprint(), **_train_eval(cell, cell.dataset_for(method), cell.norm_path, method,
                                                            seed, run.run_dir)}


def _find_calibration(path: str, task: str, successes: int) -> Calibration:
    exp = config_mod.load(path)
    return next(c for c in calibrations(exp) if c.cell.task.name == task and c.successes == successes)


def job_calibrate(path: str, task: str, successes: int) -> dict[str, Any]:
    from carf_train.config import SUCCESS_ONLY
    from carf_train.experiment.prepare import prepare_calibration

    cal = _find_calibration(path, task, successes)
    ds = prepare_calibration(cal)
    return {"fingerprint": cal.fingerprint(), "calibration_successes": successes,
            **_train_eval(cal.cell, ds, None, SUCCESS_ONLY, 0, cal.run_dir, eval_seed=cal.eval_seed)}


def _record_path(item: Any) -> Path:
    return item.dataset_record if isinstance(item, Cell) else item.record


def _waits_on(item: Any) -> tuple[str, ...]:
    """The preparation keys a job waits for: a variant its cell's; a run its cell's and its variant's."""
    if isinstance(item, Variant):
        return (item.cell.key,)
    if isinstance(item, Run):
        return (item.cell.key, *((Variant(item.cell, item.method).key,) if item.cell.has_variant(item.method) else ()))
    return ()


# ---- where the jobs run: local worker processes, or Ray tasks -----------------------------------------
class _LocalPool:
    def __init__(self, pool: ProcessPoolExecutor):
        self.pool = pool

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return self.pool.submit(fn, *args)

    def wait(self, pending: list[Any]) -> list[Any]:
        return list(wait(pending, return_when=FIRST_COMPLETED)[0])

    def result(self, handle: Any) -> Any:
        return handle.result()


class _RayPool:
    def __init__(self, ray: Any):
        from carf_data.executor.cluster import RETRIES

        self.ray, self.retries, self.remote = ray, RETRIES, {}

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        if fn not in self.remote:
            self.remote[fn] = self.ray.remote(num_cpus=1, max_retries=self.retries)(fn)
        return self.remote[fn].remote(*args)

    def wait(self, pending: list[Any]) -> list[Any]:
        return list(self.ray.wait(pending, num_returns=1)[0])

    def result(self, handle: Any) -> Any:
        try:
            return self.ray.get(handle)
        except self.ray.exceptions.RayTaskError as e:  # the task's own exception, not Ray's wrapper
            raise e.cause if isinstance(getattr(e, "cause", None), BaseException) else e from None


@contextmanager
def _pool(jobs: int, ray_address: str | None):
    if ray_address is None:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                 initializer=_die_with_parent) as pool:
            yield _LocalPool(pool)
        return
    from carf_data.executor import cluster

    with cluster.connected(ray_address, num_cpus=jobs if ray_address == cluster.LOCAL else None) as ray:
        yield _RayPool(ray)


@dataclass
class Outcome:
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    stale_kept: list[tuple[str, str]] = field(default_factory=list)  # (record, why): --rerun-stale redoes them
    planned: list[str] = field(default_factory=list)  # what a dry run would do
    estimate_s: float | None = None  # a dry run's estimate of the jobs' time, on one core
    seconds: float = 0.0


def _describe(rec: dict[str, Any]) -> str:
    if "success_rate" not in rec:
        ep = rec["episodes"]
        return f"{ep['success']} successful + {ep['failed']} failed episodes, curated {rec['curated_chunks']}"
    lo, hi = rec["wilson95"]
    return (f"{rec['successes']}/{rec['scenes']} = {100 * rec['success_rate']:.1f}% "
            f"(95% {100 * lo:.0f}-{100 * hi:.0f}), {rec['train_seconds']:.0f} s train + {rec['eval_seconds']:.0f} s eval")


def _seconds(rec: dict[str, Any] | None) -> float | None:
    try:
        return float(rec["train_seconds"]) + float(rec["eval_seconds"])  # type: ignore[index]
    except (TypeError, KeyError, ValueError):
        return None


def estimate(items: list[Any]) -> tuple[float, int]:
    """Seconds (one core) the jobs ``items`` would take, from the recorded run times: a job's own earlier
    record (stale or not), else the mean of its cell's records of the same method, else of its cell's,
    else of every record found; and how many jobs had no record of their own."""
    from carf_train.experiment.provenance import read

    def recs(folder: Path) -> list[tuple[str, float]]:
        out = []
        for f in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            t = _seconds(read(f))
            if t is not None:
                out.append((f.name, t))
        return out

    cache: dict[Path, list[tuple[str, float]]] = {}
    guessed, total, fallback = 0, 0.0, []
    for item in items:
        if isinstance(item, Cell):
            continue
        own = _seconds(read(item.record))
        if own is None and isinstance(item, Calibration):
            own = _seconds(read(item.legacy_record))
        if own is not None:
            total += own
            fallback.append(own)
            continue
        guessed += 1
        folder = item.record.parent
        found = cache.setdefault(folder, recs(folder))
        method = getattr(item, "method", "success_only")
        same = [t for n, t in found if n.startswith(f"{method}-s")]
        pick = same or [t for _, t in found]
        if pick:
            total += sum(pick) / len(pick)
            fallback.append(sum(pick) / len(pick))
        else:
            total += float("nan")
    if math.isnan(total) and fallback:  # jobs with nothing recorded beside them: the mean of the others
        mean = sum(fallback) / len(fallback)
        total = sum(fallback) + mean * (len([i for i in items if not isinstance(i, Cell)]) - len(fallback))
    return total, guessed


def run_experiment(exp: config_mod.ExperimentConfig, jobs: int = 1, what: str = "runs", progress=None,
                   say: Callable[[str], None] = print, limit: int | None = None,
                   tasks: tuple[str, ...] = (), settings: tuple[str, ...] = (), rerun_stale: bool = False,
                   dry_run: bool = False, ray: str | None = None) -> Outcome:
    """Do every unfinished job of ``exp`` (``what``: "runs" or "calibration"), ``jobs`` in parallel.

    ``limit``: stop submitting after this many jobs (for a quick look); ``tasks`` / ``settings``: only
    these (e.g. the MetaWorld tasks, from the environment that has MetaWorld); ``rerun_stale``: redo the
    records that are stale though their fingerprint matches; ``dry_run``: say what would be done, and how
    long it would take from the recorded run times, and do nothing; ``ray``: run the jobs as Ray tasks
    on the cluster at this address (``local``: a Ray instance on this machine, ``jobs`` CPUs)."""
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
    digests: dict[str, str | None] = {}
    mine: list[Any] = ([c for c in calibrations(exp) if wanted(c.cell)] if what == "calibration"
                       else [r for r in runs(exp) if wanted(r.cell)])
    todo_runs: list[Any] = []
    for item in mine:
        st = judge_calibration(item) if isinstance(item, Calibration) else judge_run(item, digests)
        finished = st.record is not None and st.record.get("fingerprint") == item.fingerprint()
        if not finished or (rerun_stale and st.stale):
            todo_runs.append(item)
        else:
            out.skipped.append(str(item.record))
            if st.stale:
                out.stale_kept.append((str(item.record), "; ".join(st.reasons)))
    needs_cell: dict[str, Cell] = {r.cell.key: r.cell for r in todo_runs if isinstance(r, Run)}
    if limit is not None:
        todo_runs = todo_runs[:limit]
        needs_cell = {k: c for k, c in needs_cell.items() if any(r.cell.key == k for r in todo_runs)}
    ready = {k for k, c in needs_cell.items()
             if read_record(c.dataset_record, c.fingerprint()) is not None and c.norm_path.is_file()
             and c.dataset.is_dir()}
    needs_variant = {v.key: v for v in (Variant(r.cell, r.method) for r in todo_runs
                                        if isinstance(r, Run) and r.cell.has_variant(r.method))}
    to_prepare: list[Any] = [c for k, c in needs_cell.items() if k not in ready]
    to_prepare += [v for v in needs_variant.values()  # a cell prepared again prepares its variants again
                   if v.cell.key not in ready or read_record(v.record, v.fingerprint()) is None
                   or not v.dataset.is_dir()]
    if exp.baseline_from is not None and what == "runs":
        base = [r for r in baseline_runs(exp).values() if wanted(r.cell)]
        have = sum(judge_run(r).current for r in base)
        say(f"success_only from {exp.baseline_from.name}: {have} of {len(base)} record(s) current"
            + ("" if have == len(base) else f" (run `carf experiment run {exp.baseline_from}` for the others)"))
    if out.skipped:
        say(f"{len(out.skipped)} finished record(s) skipped")
    if out.stale_kept:
        say(f"{len(out.stale_kept)} of them stale (their dataset or resolved training configuration changed), "
            "kept: --rerun-stale redoes them")
    if dry_run:
        out.planned = [_label(x) for x in to_prepare + todo_runs]
        out.estimate_s, guessed = estimate(todo_runs)
        redo = sum(1 for r in todo_runs if r.record.is_file())
        per = (f"{len(todo_runs)} job(s) ({len(todo_runs) - redo} new, {redo} redoing a stale record; "
               f"{len(todo_runs) - guessed} with a recorded time of their own)")
        say(f"plan: {len(mine)} {'calibration' if what == 'calibration' else 'run'}(s), "
            f"{len(out.skipped)} finished; would prepare {len(to_prepare)} dataset(s) and run {per}")
        if todo_runs and not math.isnan(out.estimate_s):
            say(f"estimated from the recorded run times: {out.estimate_s / 3600:.2f} h of one core, about "
                f"{out.estimate_s / 3600 / jobs:.2f} h with --jobs {jobs} (training + evaluation; dataset "
                "preparation not counted)")
        return out
    if not todo_runs:
        say("nothing to do: every record is finished")
        return out
    where = f"as Ray tasks on {ray}" if ray else f"{jobs} at a time"
    say(f"{len(to_prepare)} dataset(s) to prepare, {len(todo_runs)} job(s) to run, {where}")
    if what == "calibration":
        from carf_train.experiment.prepare import record_cell

        for key in dict.fromkeys(c.cell.key for c in todo_runs):  # recorded once, before the parallel jobs
            record_cell(next(c.cell for c in todo_runs if c.cell.key == key))
    bar = progress.add_task(f"experiment {exp.name}", total=len(to_prepare) + len(todo_runs)) if progress else None
    log = exp.results / "experiment.log"
    log.parent.mkdir(parents=True, exist_ok=True)

    def note(line: str) -> None:
        say(line)
        with open(log, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {line}\n")

    queue: list[Any] = list(to_prepare) + list(todo_runs)
    inflight: dict[Any, Any] = {}
    preparing = {c.key for c in to_prepare}  # cells' and variants' keys
    failed_cells: set[str] = set()
    room = jobs if ray is None else len(queue)  # Ray queues the tasks by the cluster's free CPUs itself
    with _pool(jobs, ray) as pool:
        while queue or inflight:
            # submit what can run: a cell's runs wait for its dataset
            i = 0
            while len(inflight) < room and i < len(queue):
                item = queue[i]
                if isinstance(item, Cell):
                    fut = pool.submit(job_prepare, path, item.task.name, item.setting)
                elif any(k in failed_cells for k in _waits_on(item)):
                    queue.pop(i)
                    out.failed.append((str(item.record), "its dataset could not be prepared"))
                    continue
                elif any(k in preparing for k in _waits_on(item)):
                    i += 1
                    continue
                elif isinstance(item, Variant):
                    fut = pool.submit(job_prepare_variant, path, item.cell.task.name, item.cell.setting, item.method)
                elif isinstance(item, Run):
                    fut = pool.submit(job_run, path, item.cell.task.name, item.cell.setting, item.method, item.seed)
                else:
                    fut = pool.submit(job_calibrate, path, item.cell.task.name, item.successes)
                inflight[fut] = queue.pop(i)
            if not inflight:
                break
            for fut in pool.wait(list(inflight)):
                item = inflight.pop(fut)
                label = _label(item)
                try:
                    rec = pool.result(fut)
                    write_record(_record_path(item), rec)  # the driver alone publishes a record
                except Exception as e:  # noqa: BLE001 - one job's failure is reported; the others go on
                    msg = str(e) if isinstance(e, CarfError) else "".join(traceback.format_exception_only(e)).strip()
                    out.failed.append((label, msg))
                    note(f"FAILED {label}: {msg}")
                    if isinstance(item, Cell | Variant):
                        preparing.discard(item.key)
                        failed_cells.add(item.key)
                else:
                    out.done.append(label)
                    note(f"done {label}: {_describe(rec)}")
                    if isinstance(item, Cell | Variant):
                        preparing.discard(item.key)
                if bar is not None:
                    progress.advance(bar)
    out.seconds = time.perf_counter() - start
    return out


def _label(item: Any) -> str:
    if isinstance(item, Cell):
        return f"{item.key} dataset"
    if isinstance(item, Variant):
        return f"{item.cell.key} dataset+{item.method}"
    if isinstance(item, Run):
        return f"{item.cell.key} {item.name}"
    return f"{item.cell.task.name} calibration n={item.successes}"
