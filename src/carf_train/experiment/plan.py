"""What an experiment consists of, and where each piece lives under its results folder::

    <results>/records/<task>-<setting>/dataset.json         what the dataset held (committed)
    <results>/records/<task>-<setting>/<method>-s<seed>.json one run's result (committed)
    <results>/calibration/<task>/n<successes>.json          success_only at another success count (committed)
    <results>/<name>.md, <name>.png, <name>.json            `carf experiment report` (committed)
    <results>/data/<task>-<setting>/                        recordings, dataset, norm (not committed)
    <results>/runs/<task>-<setting>/<method>-s<seed>/       run folders (not committed)

A record is finished when it exists with the fingerprint of what it was made from (the task's
data counts, the setting, the method, the seed, the budget, the scenes): a re-run skips it; a
changed experiment file makes exactly the records it touches stale. Several experiment files can
share one results folder (a cell's records serve every file that has the same cell), each with a
report of its own.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from carf_train.experiment.config import ExperimentConfig, TaskSpec

FORMAT = 1  # of the records; part of every fingerprint


def slug(task: str) -> str:
    return task.replace("/", "-")


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Cell:
    """One (task, setting): one dataset, shared by every method and seed."""

    exp: ExperimentConfig
    task: TaskSpec
    setting: str

    @property
    def key(self) -> str:
        return f"{slug(self.task.name)}-{self.setting}"

    @property
    def data_dir(self) -> Path:
        return self.exp.results / "data" / self.key

    @property
    def steps(self) -> int:
        """Optimiser steps per run in this cell: the task's own budget, else the experiment's."""
        return self.task.steps or self.exp.steps

    @property
    def train(self) -> dict:
        """TrainConfig fields for this cell's runs: the file's [train], then the task's own ``train``."""
        return {**self.exp.train, **self.task.train}

    def run_settings(self) -> dict:
        """What every run of this cell shares beyond its data: the budget, the training options, the scenes."""
        e = self.exp
        return {"steps": self.steps, "train": self.train, "scenes": e.scenes, "eval_seed": e.eval_seed}

    @property
    def recordings(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def dataset(self) -> Path:
        return self.data_dir / "dataset"

    @property
    def norm_path(self) -> Path:
        return self.data_dir / "norm.safetensors"

    @property
    def record_dir(self) -> Path:
        return self.exp.results / "records" / self.key

    @property
    def dataset_record(self) -> Path:
        return self.record_dir / "dataset.json"

    @property
    def recorded_successes(self) -> int:
        """Successes recorded: enough for the calibration counts too (the dataset takes the first ones)."""
        return max(self.task.successes, *self.task.calibrate) if self.task.calibrate else self.task.successes

    def data_fingerprint(self) -> str:
        """What the recordings depend on: not the success count (success i always has seed + i, so the
        first n recordings do not change when more are recorded)."""
        t = asdict(self.task)
        for key in ("calibrate", "successes", "steps", "train"):  # steps, train: the runs', not the data's
            t.pop(key)
        for key in ("label_args", "score_args"):  # only when given: files without them keep their records
            if not t[key]:
                t.pop(key)
        return digest({"format": FORMAT, "task": t, "setting": self.setting, "record_seed": self.exp.record_seed})

    def fingerprint(self) -> str:
        """What the cell's dataset depends on: the recordings and how many successes it takes."""
        return digest({"data": self.data_fingerprint(), "successes": self.task.successes})


@dataclass(frozen=True)
class Run:
    """One (task, setting, method, seed): a training run and its evaluation."""

    cell: Cell
    method: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}-s{self.seed}"

    @property
    def run_dir(self) -> Path:
        return self.cell.exp.results / "runs" / self.cell.key / self.name

    @property
    def record(self) -> Path:
        return self.cell.record_dir / f"{self.name}.json"

    def fingerprint(self) -> str:
        return digest({"cell": self.cell.fingerprint(), "method": self.method, "seed": self.seed,
                       **self.cell.run_settings()})


@dataclass(frozen=True)
class Calibration:
    """success_only trained on the first ``successes`` demonstrations of a task (seed 0, first setting)."""

    cell: Cell
    successes: int

    @property
    def record(self) -> Path:
        return self.cell.exp.results / "calibration" / slug(self.cell.task.name) / f"n{self.successes}.json"

    @property
    def data_dir(self) -> Path:
        return self.cell.exp.results / "data" / "calibration" / f"{slug(self.cell.task.name)}-n{self.successes}"

    def fingerprint(self) -> str:
        return digest({"data": self.cell.data_fingerprint(), "successes": self.successes, **self.cell.run_settings()})


def cells(exp: ExperimentConfig) -> list[Cell]:
    """In the order of the table: tasks first, then settings."""
    return [Cell(exp, t, s) for t in exp.tasks for s in t.settings]


def runs(exp: ExperimentConfig) -> list[Run]:
    """Every run, cells in table order; within a cell seed by seed, so that a partial experiment has
    every method at the same seeds."""
    return [Run(c, m, s) for c in cells(exp) for s in exp.seeds for m in exp.methods]


def calibrations(exp: ExperimentConfig) -> list[Calibration]:
    out = []
    for t in exp.tasks:
        first = Cell(exp, t, t.settings[0])
        out += [Calibration(first, n) for n in t.calibrate]
    return out


def read_record(path: Path, fingerprint: str) -> dict[str, Any] | None:
    """The record at ``path`` if it is finished and made from ``fingerprint``, else None."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("fingerprint") == fingerprint else None


def write_record(path: Path, rec: dict[str, Any]) -> None:
    """Atomically: a temporary name, then a rename (a kill leaves the old record or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
