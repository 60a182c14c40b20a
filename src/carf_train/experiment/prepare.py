"""One dataset per (task, setting), prepared as a user would: ``carf sim record``'s recorder, then the
``carf ingest``, ``carf label`` and ``carf score`` commands (run as subprocesses, their output in
``data/<cell>/logs/``), then the normalisation every method of the cell shares: fitted once on the
dataset's successful episodes and saved as ``norm.safetensors``.

Each step is skipped when its output is current (the recordings carry a marker with the cell's
fingerprint; ingest, label and score are incremental and idempotent themselves), so a killed
preparation continues where it stopped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from carf_data.core import outputs
from carf_data.core.errors import CarfError
from carf_train.experiment.plan import Calibration, Cell, Variant

MARKER = ".experiment.json"


def _carf(args: list[str], log: Path) -> None:
    """Run one carf command; its output goes to ``log``; a failure is a CarfError naming the log."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "COLUMNS": "120", "OMP_NUM_THREADS": "1"}
    with open(log, "a") as f:
        f.write(f"$ carf {' '.join(args)}\n")
        f.flush()
        rc = subprocess.call([sys.executable, "-m", "carf_cli.app", *args], stdout=f, stderr=subprocess.STDOUT,
                             env=env, stdin=subprocess.DEVNULL)
    if rc != 0:
        tail = log.read_text().strip().splitlines()[-1:] or [""]
        raise CarfError(f"`carf {args[0]}` failed (exit {rc}): {tail[0]}", path=str(log))


def record_cell(cell: Cell) -> Path:
    """The cell's recordings: recorded again when the marker's fingerprint differs, or extended when more
    successes are needed (the first ones come out byte-identical: success i has seed + i)."""
    from carf_train.sim.failures import FailureConfig
    from carf_train.sim.recorder import RecordConfig, record

    rec = cell.recordings
    marker = rec / MARKER
    fp = cell.data_fingerprint()
    try:
        m = json.loads(marker.read_text())
        if m.get("fingerprint") == fp and m.get("successes", 0) >= cell.recorded_successes:
            return rec
        stale = m.get("fingerprint") != fp
    except (OSError, ValueError):
        stale = True
    if (rec / MARKER).is_file() and outputs.read_marker(rec) is None:  # recorded before carf listed its files
        outputs.write_marker(rec, "sim record", outputs.list_files(rec))
    if stale and rec.exists():  # only the files the recorder listed (a folder of someone else's is refused)
        left = outputs.remove_listed(rec, outputs.claim(rec, "sim record", "the recordings folder").previous)
        if left:
            raise CarfError(f"the recordings folder still holds files carf did not write (e.g. {left[0]})",
                            path=str(rec), hint="move them out of the experiment's results folder")
    t = cell.task
    failure = replace(FailureConfig(), mode=cell.setting)
    if t.translation_range is not None:
        failure = replace(failure, translation_min=t.translation_range[0], translation_max=t.translation_range[1])
    cfg = replace(RecordConfig(), seed=cell.exp.record_seed, images=t.images,
                  image_size=t.image_size or RecordConfig.image_size, cameras=t.cameras or RecordConfig.cameras,
                  natural_grasp_sigma=t.natural_sigma,
                  failure_kinds=t.failures, failure=failure)
    summary = record(t.name, cell.recorded_successes, t.injected, rec, cfg, n_natural=t.natural)
    marker.write_text(json.dumps({"fingerprint": fp, "successes": cell.recorded_successes, "tried": summary.tried, "expert_misses": summary.expert_misses,
                                  "failures_that_succeeded": summary.failures_that_succeeded,
                                  "natural_tried": summary.natural_tried, "natural_kept": summary.natural_kept,
                                  "natural_with_step": summary.natural_with_step}))
    outputs.add_files([marker])  # listed with the recordings: replaced with them, and nothing else
    return rec


def sources(cell: Cell, successes: int) -> list[str]:
    """The files of a dataset: the first ``successes`` successes and every failure. A task name with a
    slash (``metaworld/pick-place-v3``) records into a subfolder, so the files are searched recursively
    and ordered by their path below ``success/`` (the recorder's numbering)."""
    def found(kind: str) -> list[Path]:
        root = cell.recordings / kind
        return sorted(root.rglob("*.mcap"), key=lambda p: p.relative_to(root).as_posix())

    ok = found("success")[:successes]
    if not ok:
        raise CarfError("no successful recordings to build the dataset from", path=str(cell.recordings / "success"),
                        hint="remove the cell's recordings folder so that `carf experiment run` records them again")
    return [str(p) for p in ok + found("failure")]


def paper_setup(label_args: tuple[str, ...] | list[str], score_args: tuple[str, ...] | list[str]) -> tuple[
        list[str], list[str]]:
    """The options with the paper's scorer setup pinned where they leave it to carf's defaults: `carf label` /
    `carf score` default to object-aware kinds and state when the mapping names objects (docs/method.md §2.7),
    and the experiment's methods keep the paper's flips without object state unless their task or method says
    otherwise (`carf_pipeline`'s label_args / score_args). object_offset's shift likewise stays the one the
    table's `carf_pipeline` records were made with (LEGACY_OBJECT_SHIFT, 1-3 spreads; carf label's default
    is now 0.25-3) unless the options give one. Pinned here, not in the experiment file, so that no
    fingerprint changes."""
    from carf_data.label.config import PAPER_KINDS
    from carf_data.label.synthetic_kinds import LEGACY_OBJECT_SHIFT

    label, score = list(label_args), list(score_args)
    if not any(a == "--kinds" or a.startswith("--kinds=") for a in label):
        label += ["--kinds", ",".join(PAPER_KINDS)]
    if not any(a == "--object-shift" or a.startswith("--object-shift=") for a in label):
        label += ["--object-shift", ",".join(map(str, LEGACY_OBJECT_SHIFT))]
    if not any(a in ("--object-state", "--no-object-state") for a in score):
        score += ["--no-object-state"]
    return label, score


def build_dataset(cell: Cell, files: list[str], dataset: Path, logs: Path, method: str | None = None) -> None:
    """Ingest, label and score ``files`` into ``dataset`` with the task's options (``method``: with that
    method's dataset variant's, Cell.dataset_args), the paper's setup where they give none (paper_setup)."""
    label_args, score_args = paper_setup(*((cell.task.label_args, cell.task.score_args) if method is None else
                                           cell.dataset_args(method)))
    _carf(["ingest", *files, "--out", str(dataset), "--mapping", str(cell.recordings / "mapping.toml")],
          logs / "ingest.log")
    _carf(["label", str(dataset), *label_args], logs / "label.log")
    _carf(["score", str(dataset), *score_args], logs / "score.log")


def prepare_cell(cell: Cell) -> dict[str, Any]:
    """Record, ingest, label and score the cell's dataset; fit and save its shared normalisation; return
    what ``dataset.json`` holds (the caller, the experiment's driver, writes it), with the dataset's
    digest and the label and score stage configurations (``provenance``)."""
    from carf_train.chunks import dataset_norm
    from carf_train.experiment.provenance import provenance

    record_cell(cell)
    build_dataset(cell, sources(cell, cell.task.successes), cell.dataset, cell.data_dir / "logs")
    norm = dataset_norm(cell.dataset)
    norm.save(cell.norm_path)
    prov = provenance(cell.dataset, cell.norm_path)
    return {"fingerprint": cell.fingerprint(), "task": cell.task.name, "setting": cell.setting,
            **describe(cell.dataset), "recording": json.loads((cell.recordings / MARKER).read_text()),
            "dataset_digest": prov["dataset_digest"], "provenance": prov}


def prepare_variant(variant: Variant) -> dict[str, Any]:
    """A [method.<name>]'s dataset of a cell: the cell's recordings, ingested, then labelled and scored with
    the method's options (after the task's); the runs share the cell's normalisation (prepared first)."""
    from carf_train.experiment.provenance import provenance

    cell = variant.cell
    record_cell(cell)
    build_dataset(cell, sources(cell, cell.task.successes), variant.dataset, cell.data_dir / f"logs+{variant.method}",
                  variant.method)
    prov = provenance(variant.dataset, cell.norm_path)
    return {"fingerprint": variant.fingerprint(), "task": cell.task.name, "setting": cell.setting,
            "method": variant.method, **describe(variant.dataset), "dataset_digest": prov["dataset_digest"],
            "provenance": prov}


def prepare_calibration(cal: Calibration) -> Path:
    """The calibration dataset: the first ``successes`` demonstrations and the cell's failures."""
    record_cell(cal.cell)
    ds = cal.data_dir / "dataset"
    build_dataset(cal.cell, sources(cal.cell, cal.successes), ds, cal.data_dir / "logs")
    return ds


def describe(dataset: Path) -> dict[str, Any]:
    """What a dataset holds: episodes by outcome and failure mode, chunks by class, and the score stage's
    record (held-out recall, false alarms, thresholds, and its failure-position shares where present)."""
    import polars as pl

    from carf_data.core import schema as S
    from carf_data.core.store import Dataset

    ds = Dataset.open(dataset)
    eps = ds.read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS, S.FAILURE_MODE, S.FAILURE_STEP, S.NUM_STEPS])
    fail = eps.filter(~pl.col(S.SUCCESS))
    modes = fail.group_by(S.FAILURE_MODE).len().sort(S.FAILURE_MODE)
    scores = ds.read(S.SCORES, [S.SEGMENT_CLASS]).get_column(S.SEGMENT_CLASS).value_counts()
    curated = ds.read(S.CURATED, [S.CLASS]).get_column(S.CLASS).value_counts()
    stage = ds.stage("score") or {}
    manifest = ds.manifest
    metrics = (manifest.get("metrics") or {}).get("score") or {}
    position = stage.get("failure_position", metrics.get("failure_position"))
    return {
        "episodes": {"success": int(eps[S.SUCCESS].sum()), "failed": len(fail),
                     "failure_modes": {str(m): int(n) for m, n in modes.iter_rows()},
                     "failed_with_failure_step": int(fail[S.FAILURE_STEP].is_not_null().sum()),
                     "steps": int(eps[S.NUM_STEPS].sum())},
        "scored_chunks": {str(c): int(n) for c, n in scores.iter_rows()},
        "curated_chunks": {str(c): int(n) for c, n in curated.iter_rows()},
        "score_metrics": metrics,  # held-out recall, false alarms, validation MSE, ...
        "failure_position": position,  # class shares before / spanning / after the failure, where recorded
        "score_stage": {k: v for k, v in stage.items() if k not in ("inputs", "fingerprint")},
    }
