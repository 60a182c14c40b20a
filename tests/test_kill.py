"""SIGKILL at several points of `carf ingest` (1 and 2 workers), `carf label` and `carf score` (real
subprocesses): afterwards the dataset reads, the re-run finishes, and its tables equal a clean run's.

A kill is triggered by what the stage has put on disk (a part or a scorer file landed, the manifest not yet
replaced), not by a delay. With 2 workers the whole process group is killed: workers dying with a killed
parent is the worker pool's own promise (see docs/reliability.md), not what this test is about."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest
from carf_data.label.stage import label_dataset
from carf_data.score.scorer import ScorerConfig
from carf_data.score.stage import ScoreConfig, score_dataset

FAST = ["--epochs", "2", "--hidden", "32"]
FAST_CONFIG = ScoreConfig(scorer=ScorerConfig(epochs=2, hidden=32))
TABLES = (S.EPISODES, S.STEPS, S.LABELS, S.SYNTHETIC, S.SCORES, S.SEGMENTS, S.CURATED)


def write_recordings(rec: Path, n_files: int = 24, n: int = 60) -> None:
    for i in range(n_files):
        folder = "success" if i % 3 else "failure"
        write_rig_mcap(rec / folder / f"ep_{i:04d}.mcap", ep=i, n=n, camera_every=30)


def kill_when(cmd: list[str], cwd: Path, landed, group: bool = False) -> None:
    """Run ``carf CMD`` and SIGKILL it as soon as ``landed()`` is true (the stage is mid-write)."""
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", *cmd], cwd=cwd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=group)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not landed():
        time.sleep(0.002)
    assert proc.poll() is None, f"{cmd[0]} finished before it could be killed: make the dataset larger"
    if group:
        os.killpg(proc.pid, signal.SIGKILL)
    else:
        proc.kill()
    proc.wait()


def files(folder: Path) -> int:
    return len(list(folder.glob("*"))) if folder.is_dir() else 0


def readable(path: Path) -> None:
    """Every table the manifest lists reads, part by part."""
    ds = Dataset.open(path)
    for table in ds.tables():
        for p in ds.part_paths(table):
            pq.read_table(p)
        ds.read(table)


def tables(path: Path, names=TABLES) -> dict:
    ds = Dataset.open(path)
    out = {}
    for t in names:
        if ds.has(t):
            df = ds.read(t)
            keys = [c for c in (S.EPISODE_ID, "variant_id", S.STEP, S.START_STEP) if c in df.columns]
            out[t] = df.sort(keys)
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for t in a:
        assert a[t].equals(b[t]), t


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The recordings, and a dataset made from them by an uninterrupted ingest, label and score."""
    root = tmp_path_factory.mktemp("kill")
    write_recordings(root / "rec")
    (root / "rig.toml").write_text(RIG_MAPPING)
    ingest([root / "rec"], root / "clean", loads_mapping(RIG_MAPPING, str(root / "rig.toml")))
    label_dataset(Dataset.open(root / "clean"))
    score_dataset(Dataset.open(root / "clean"), FAST_CONFIG)
    return root


@pytest.mark.parametrize("workers, after_parts", [(1, 1), (1, 12), (2, 6)])
def test_kill_during_ingest(clean, tmp_path, workers, after_parts):
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    rec = clean / "rec"
    kill_when(["ingest", str(rec), "--out", "ds", "--mapping", "rig.toml", "--workers", str(workers)], tmp_path,
              lambda: files(tmp_path / "ds" / S.STEPS) >= after_parts, group=workers > 1)
    if (tmp_path / "ds" / S.MANIFEST).exists():
        readable(tmp_path / "ds")
    r = ingest([rec], tmp_path / "ds", loads_mapping(RIG_MAPPING, str(tmp_path / "rig.toml")))
    assert r.bad == []
    readable(tmp_path / "ds")
    got, want = tables(tmp_path / "ds", (S.EPISODES, S.STEPS)), tables(clean / "clean", (S.EPISODES, S.STEPS))
    want[S.EPISODES] = want[S.EPISODES].with_columns(got[S.EPISODES][S.NUM_SUBTASKS])  # label filled it in since
    assert_same(got, want)


def _copy_ingested(clean: Path, dst: Path) -> Path:
    """A fresh ingest of the same recordings (a copy of the clean dataset would carry its label and score)."""
    ingest([clean / "rec"], dst, loads_mapping(RIG_MAPPING, str(clean / "rig.toml")))
    return dst


def test_kill_during_label(clean, tmp_path):
    ds = _copy_ingested(clean, tmp_path / "ds")
    manifest = (ds / S.MANIFEST).read_bytes()
    kill_when(["label", "ds"], tmp_path, lambda: files(ds / S.LABELS) >= 1)
    assert (ds / S.MANIFEST).read_bytes() == manifest  # killed mid-write: the previous version, exactly
    readable(ds)
    label_dataset(Dataset.open(ds))
    readable(ds)
    assert_same(tables(ds, (S.EPISODES, S.STEPS, S.LABELS, S.SYNTHETIC)),
                tables(clean / "clean", (S.EPISODES, S.STEPS, S.LABELS, S.SYNTHETIC)))


@pytest.mark.parametrize("landed", ["scorer", "scores"])
def test_kill_during_score(clean, tmp_path, landed):
    ds = _copy_ingested(clean, tmp_path / "ds")
    label_dataset(Dataset.open(ds))
    manifest = (ds / S.MANIFEST).read_bytes()
    kill_when(["score", "ds", *FAST], tmp_path, lambda: files(ds / landed) >= 1)
    assert (ds / S.MANIFEST).read_bytes() == manifest
    readable(ds)
    score_dataset(Dataset.open(ds), FAST_CONFIG)
    readable(ds)
    assert_same(tables(ds), tables(clean / "clean"))
    shutil.rmtree(ds)
