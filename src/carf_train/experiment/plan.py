"""What an experiment consists of, and where each piece lives under its results folder::

    <results>/records/<task>-<setting>/dataset.json         what the dataset held (committed)
    <results>/records/<task>-<setting>/<method>-s<seed>.json one run's result (committed)
    <results>/records/<task>-<setting>/<method>-s<seed>+<option>=<value>...json
                                                            a variant's: a method's or a setting's own
                                                            training options, each one named (committed)
    <results>/calibration/<task>/n<successes>-scenes<seed>.json
                                                            success_only at another success count, on the
                                                            calibration scenes (committed)
    <results>/<name>.md, <name>.png, <name>.json            `carf experiment report` (committed)
    <results>/records/<task>-<setting>/dataset+<method>.json  a [method.<method>]'s dataset variant (committed)
    <results>/data/<task>-<setting>/                        recordings, dataset, norm (not committed)
    <results>/data/<task>-<setting>/dataset+<method>/       the dataset variant (not committed)
    <results>/runs/<task>-<setting>/<method>-s<seed>/       run folders (not committed)

A record is finished when it exists with the fingerprint of what it was made from (the task's
data counts, the setting, the method, the seed, the budget, the scenes): a re-run skips it; a
changed experiment file makes exactly the records it touches stale. Several experiment files can
share one results folder (a cell's records serve every file that has the same cell), each with a
report of its own. The options every run of a cell shares ([train] and the task's ``train``) are the
cell's defaults; an option a method's or a setting's table sets to something else is in the record's
path, so a variant has records of its own beside the cell's.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from carf_train.experiment.config import ExperimentConfig, TaskSpec, own_options, resolve_train

FORMAT = 1  # of the recordings and datasets; part of every fingerprint
# of the run and calibration records; part of their fingerprints. 2 (issue 23): every method sees the same
# successes, all_data trains on every chunk, records carry provenance. Format-1 records are stale.
RUN_FORMAT = 2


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
        """The cell's default TrainConfig fields: the file's [train], then the task's own ``train`` (their
        method and setting tables left out)."""
        return {**own_options(self.exp.train), **own_options(self.task.train)}

    def train_for(self, method: str) -> dict:
        """One method's TrainConfig fields in this cell: [train], its setting's and method's tables, then
        the task's ``train`` and its tables (the more specific wins); a [method] table's method resolves
        as its loss does."""
        loss = self.exp.loss(method)
        spec = self.exp.method_specs.get(method)
        return {**resolve_train(self.exp.train, self.setting, loss),
                **resolve_train(self.task.train, self.setting, loss), **(spec.train if spec else {})}

    # ---- dataset variants ([method.<name>] with label_args / score_args) ----
    def dataset_args(self, method: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(`carf label` options, `carf score` options) of the dataset ``method`` trains on."""
        spec = self.exp.method_specs.get(method)
        extra = ((), ()) if spec is None else (spec.label_args, spec.score_args)
        return (*self.task.label_args, *extra[0]), (*self.task.score_args, *extra[1])

    def has_variant(self, method: str) -> bool:
        """Whether ``method`` trains on a dataset of its own (a [method] table with label / score options)."""
        spec = self.exp.method_specs.get(method)
        return spec is not None and spec.has_dataset

    def dataset_for(self, method: str) -> Path:
        """The dataset ``method``'s runs train on: the cell's, or its [method] variant's."""
        return self.data_dir / f"dataset+{method}" if self.has_variant(method) else self.dataset

    def variant_record(self, method: str) -> Path:
        return self.record_dir / f"dataset+{method}.json"

    def variant_fingerprint(self, method: str) -> str:
        """What a dataset variant depends on: the cell's dataset and its label / score options."""
        label, score = self.dataset_args(method)
        return digest({"cell": self.fingerprint(), "label_args": list(label), "score_args": list(score)})

    def variant(self, method: str) -> dict:
        """The options of ``method``'s runs that are not the cell's defaults."""
        base = self.train
        return {k: v for k, v in sorted(self.train_for(method).items()) if k not in base or base[k] != v}

    def run_settings(self, method: str | None = None) -> dict:
        """What a run of this cell has beyond its data: the budget, the training options, the scenes
        (``method``: that method's options; None: the cell's defaults)."""
        e = self.exp
        return {"steps": self.steps, "train": self.train if method is None else self.train_for(method),
                "scenes": e.scenes, "eval_seed": e.eval_seed}

    def train_config(self, method: str, seed: int) -> dict:
        """The TrainConfig a run of ``method`` at ``seed`` trains with, as its record holds it (no ``extra``)."""
        from carf_train.config import make_config

        cfg = json.loads(make_config(method=self.exp.loss(method), seed=seed, steps=self.steps, threads=1,
                                     **self.train_for(method)).to_json())
        cfg.pop("extra", None)
        return cfg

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
        for key in ("label_args", "score_args", "failures", "images", "cameras"):  # only when given: files without them keep their records
            if not t[key]:
                t.pop(key)
        for key in ("image_size", "translation_range"):  # only when given, as above
            if t.get(key) is None:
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
        return f"{self.method}-s{self.seed}{variant_suffix(self.cell.variant(self.method))}"

    @property
    def run_dir(self) -> Path:
        return self.cell.exp.results / "runs" / self.cell.key / self.name

    @property
    def record(self) -> Path:
        return self.cell.record_dir / f"{self.name}.json"

    def fingerprint(self) -> str:
        variant = ({"dataset": self.cell.variant_fingerprint(self.method)} if self.cell.has_variant(self.method)
                   else {})  # only for a variant: the records of the others keep their fingerprints
        return digest({"cell": self.cell.fingerprint(), "method": self.method, "seed": self.seed,
                       "format": RUN_FORMAT, **self.cell.run_settings(self.method), **variant})


@dataclass(frozen=True)
class Variant:
    """A cell's dataset variant for one [method.<name>] (prepared after the cell's own dataset)."""

    cell: Cell
    method: str

    @property
    def key(self) -> str:
        return f"{self.cell.key}+{self.method}"

    @property
    def record(self) -> Path:
        return self.cell.variant_record(self.method)

    @property
    def dataset(self) -> Path:
        return self.cell.dataset_for(self.method)

    def fingerprint(self) -> str:
        return self.cell.variant_fingerprint(self.method)


@dataclass(frozen=True)
class Calibration:
    """success_only trained on the first ``successes`` demonstrations of a task (seed 0, first setting)."""

    cell: Cell
    successes: int

    @property
    def eval_seed(self) -> int:
        return self.cell.exp.calibration_scenes_seed

    @property
    def record(self) -> Path:
        from carf_train.config import SUCCESS_ONLY

        suffix = variant_suffix(self.cell.variant(SUCCESS_ONLY))
        return (self.cell.exp.results / "calibration" / slug(self.cell.task.name)
                / f"n{self.successes}-scenes{self.eval_seed}{suffix}.json")

    @property
    def run_dir(self) -> Path:
        """The run folder: one per record (the scenes and a variant's options in its name)."""
        return self.data_dir / f"run-{self.record.stem}"

    @property
    def legacy_record(self) -> Path:
        """Where a calibration record was before issue 23 (evaluated on the test scenes)."""
        return self.cell.exp.results / "calibration" / slug(self.cell.task.name) / f"n{self.successes}.json"

    @property
    def data_dir(self) -> Path:
        return self.cell.exp.results / "data" / "calibration" / f"{slug(self.cell.task.name)}-n{self.successes}"

    def fingerprint(self) -> str:
        from carf_train.config import SUCCESS_ONLY

        return digest({"data": self.cell.data_fingerprint(), "successes": self.successes, "format": RUN_FORMAT,
                       **self.cell.run_settings(SUCCESS_ONLY), "eval_seed": self.eval_seed})

    def train_config(self) -> dict:
        from carf_train.config import SUCCESS_ONLY

        return self.cell.train_config(SUCCESS_ONLY, 0)


def variant_suffix(options: dict) -> str:
    """``+name=value`` per option (sorted), in characters safe in a file name; "" for none."""
    def safe(v: object) -> str:
        return re.sub(r"[^A-Za-z0-9._-]", "_", json.dumps(v) if isinstance(v, bool | None | list) else str(v))

    return "".join(f"+{safe(k)}={safe(v)}" for k, v in sorted(options.items()))


def variants(exp: ExperimentConfig) -> list[Variant]:
    """Every dataset variant: per cell, one per [method.<name>] table."""
    return [Variant(c, m) for c in cells(exp) for m in exp.methods if c.has_variant(m)]


def cells(exp: ExperimentConfig) -> list[Cell]:
    """In the order of the table: tasks first, then settings."""
    return [Cell(exp, t, s) for t in exp.tasks for s in t.settings]


def runs(exp: ExperimentConfig) -> list[Run]:
    """Every run, cells in table order; within a cell seed by seed, so that a partial experiment has
    every method at the same seeds."""
    return [Run(c, m, s) for c in cells(exp) for s in exp.seeds for m in exp.methods]


def baseline_runs(exp: ExperimentConfig) -> dict[tuple[str, int], Run]:
    """(cell key, seed) -> the success_only run the comparisons of ``exp`` pair against: its own, or those
    of the experiment its ``baseline`` names (the cells with the same task, setting and success count)."""
    from carf_train.config import SUCCESS_ONLY

    other = exp.baseline_experiment()
    mine = {(c.task.name, c.setting, c.task.successes) for c in cells(exp)}
    return {(r.cell.key, r.seed): r for r in runs(other) if r.method == SUCCESS_ONLY
            and (r.cell.task.name, r.cell.setting, r.cell.task.successes) in mine}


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
