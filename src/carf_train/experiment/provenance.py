"""What a record was made from, and whether it still matches what the experiment would make now.

Each record carries ``provenance``: the git commit of the carf checkout that made it (and whether its
tracked files were modified), the carf / torch / mujoco / numpy / python versions, the digest of the
dataset it trained on (every stage fingerprint and table part list of the dataset's ``carf.json``
manifest, and the bytes of the normalisation the run used), and the label and score stage
configurations. A record is

- **current**: made from the experiment file's configuration as it is (its fingerprint), with the
  training configuration TrainConfig resolves today, on the dataset the cell holds now;
- **stale**: any of those differs (the reasons say which); ``carf experiment run`` redoes a record whose
  fingerprint differs, ``--rerun-stale`` redoes every stale one;
- **without provenance**: written before records carried it; judged on what it does carry.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from dataclasses import dataclass, field
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

from carf_train.experiment.plan import Calibration, Cell, Run, digest

CURRENT, STALE, MISSING = "current", "stale", "missing"


# What `carf experiment` itself writes (records, reports) is not the code that made a result: a tree whose only
# changes are under an experiment's results folder is not dirty.
OUTPUTS = ":(top,glob,exclude)experiments/**/results/**"


@cache
def code_state() -> dict[str, Any]:
    """The git commit of the checkout carf runs from, and whether its tracked files other than experiment outputs
    differ from it, with the first such files (None outside a git checkout, e.g. an installed wheel)."""
    return checkout_state(Path(__file__).resolve().parent)


def checkout_state(here: Path) -> dict[str, Any]:
    """``code_state`` of the git checkout holding ``here``."""

    def git(*args: str) -> str | None:
        try:
            res = subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.rstrip("\n") if res.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no", "--", ":/", OUTPUTS) if commit else None
    changed = [line[3:] for line in (status or "").splitlines() if line.strip()]
    return {"git_commit": commit, "git_dirty": None if status is None else bool(changed),
            **({"git_changed": changed[:20]} if changed else {})}


def versions() -> dict[str, str | None]:
    import platform

    out: dict[str, str | None] = {"python": platform.python_version()}
    for dist in ("carf", "torch", "mujoco", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def dataset_digest(dataset: Path, norm: Path) -> str:
    """The tables and normalisation a run trains on: the manifest's stage fingerprints and table parts,
    and the normalisation file's bytes."""
    m = json.loads((Path(dataset) / "carf.json").read_text())
    return digest({"stages": {k: v.get("fingerprint") for k, v in sorted(m.get("stages", {}).items())},
                   "tables": {k: v.get("parts") for k, v in sorted(m.get("tables", {}).items())},
                   "norm": file_digest(norm)})


def stage_configs(dataset: Path) -> dict[str, Any]:
    """The label and score stages' configurations, as the manifest records them."""
    m = json.loads((Path(dataset) / "carf.json").read_text())
    return {k: (m.get("stages", {}).get(k) or {}).get("config") for k in ("label", "score")}


def provenance(dataset: Path, norm: Path) -> dict[str, Any]:
    return {**code_state(), "versions": versions(), "dataset_digest": dataset_digest(dataset, norm),
            "stage_configs": stage_configs(dataset)}


@dataclass(frozen=True)
class Status:
    state: str  # current | stale | missing
    reasons: tuple[str, ...] = ()
    provenance: bool = True  # the record carries provenance
    record: dict[str, Any] | None = field(default=None, compare=False)

    @property
    def current(self) -> bool:
        return self.state == CURRENT

    @property
    def stale(self) -> bool:
        return self.state == STALE


def _diff(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))


def judge(rec: dict[str, Any] | None, fingerprint: str, train_config: dict[str, Any] | None = None,
          data_digest: str | None = None) -> Status:
    """A record against what the experiment would make now: its fingerprint, the training configuration
    (TrainConfig's fields without ``extra``) and the cell's dataset digest (None: not known here)."""
    if rec is None:
        return Status(MISSING)
    prov = rec.get("provenance")
    reasons = []
    if rec.get("fingerprint") != fingerprint:
        reasons.append("made from another experiment configuration" if prov else
                       "made before records carried provenance (record format 1)")
    if train_config is not None and isinstance(rec.get("train_config"), dict):
        then = {k: v for k, v in rec["train_config"].items() if k != "extra"}
        keys = _diff(then, train_config)
        if keys:
            reasons.append(f"training configuration differs in {', '.join(keys)}")
    if prov and data_digest is not None and prov.get("dataset_digest") != data_digest:
        reasons.append(f"trained on dataset {prov.get('dataset_digest')}, the cell's is now {data_digest}")
    return Status(STALE if reasons else CURRENT, tuple(reasons), bool(prov), rec)


def read(path: Path) -> dict[str, Any] | None:
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def cell_digest(cell: Cell) -> str | None:
    """The digest of the dataset the cell's runs train on now: of the dataset here, where it is, else the
    one its current ``dataset.json`` names (None: not known here)."""
    if cell.dataset.is_dir() and cell.norm_path.is_file():
        try:
            return dataset_digest(cell.dataset, cell.norm_path)
        except (OSError, ValueError):
            pass
    rec = read(cell.dataset_record)
    return rec.get("dataset_digest") if rec and rec.get("fingerprint") == cell.fingerprint() else None


def judge_run(run: Run, digests: dict[str, str | None] | None = None) -> Status:
    """The record of ``run`` against what the experiment makes now (``digests``: a cache by cell key)."""
    digests = {} if digests is None else digests
    key = f"{run.cell.key}+{run.method}" if run.cell.has_variant(run.method) else run.cell.key
    if key not in digests:
        digests[key] = variant_digest(run.cell, run.method) if run.cell.has_variant(run.method) else cell_digest(run.cell)
    return judge(read(run.record), run.fingerprint(), run.cell.train_config(run.method, run.seed), digests[key])


def variant_digest(cell: Cell, method: str) -> str | None:
    """cell_digest for the dataset variant of a [method.<name>] (with the cell's normalisation)."""
    ds = cell.dataset_for(method)
    if ds.is_dir() and cell.norm_path.is_file():
        try:
            return dataset_digest(ds, cell.norm_path)
        except (OSError, ValueError):
            pass
    rec = read(cell.variant_record(method))
    return rec.get("dataset_digest") if rec and rec.get("fingerprint") == cell.variant_fingerprint(method) else None


def judge_calibration(cal: Calibration) -> Status:
    ds, norm = cal.data_dir / "dataset", cal.run_dir / "norm.safetensors"
    now = None
    if ds.is_dir() and norm.is_file():
        try:
            now = dataset_digest(ds, norm)
        except (OSError, ValueError):
            pass
    return judge(read(cal.record), cal.fingerprint(), cal.train_config(), now)
