"""kill -9 during `carf ingest` (a real subprocess) leaves the previous version readable, nothing half-written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import load_mapping
from carf_data.ingest.stage import ingest


def kill_mid_ingest(cwd, out: str, parts_before: int) -> None:
    """Run `carf ingest rec --out OUT` and SIGKILL it once 5 new steps parts are on disk."""
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "ingest", "rec", "--out", out, "--mapping",
                             "rig.toml"], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    steps_dir = cwd / out / S.STEPS
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list(steps_dir.glob("*.parquet"))) >= parts_before + 5:  # new parts landed, the manifest not yet
            break
        time.sleep(0.005)
    assert proc.poll() is None, "ingest finished before it could be killed: make the recordings larger"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def test_kill_9_during_the_first_ingest_leaves_no_dataset(tmp_path):
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    for i in range(40):
        write_rig_mcap(tmp_path / "rec" / f"ep_{i:04d}.mcap", ep=i, n=60, camera_every=60)
    kill_mid_ingest(tmp_path, "ds", parts_before=0)
    assert not (tmp_path / "ds" / "carf.json").exists()
    with pytest.raises(CarfError, match="not a carf dataset"):
        Dataset.open(tmp_path / "ds")


def test_kill_9_mid_ingest_keeps_previous_version(tmp_path):
    rec = tmp_path / "rec"
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    for i in range(3):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=20)
    ingest([rec], tmp_path / "ds", load_mapping(tmp_path / "rig.toml"))
    before = Dataset.open(tmp_path / "ds").read(S.STEPS).sort(S.EPISODE_ID, S.STEP)
    manifest = (tmp_path / "ds" / "carf.json").read_bytes()

    for i in range(3, 60):
        write_rig_mcap(rec / "failure" / f"ep_{i:04d}.mcap", ep=i, n=60, camera_every=60)
    steps_dir = tmp_path / "ds" / S.STEPS
    kill_mid_ingest(tmp_path, "ds", parts_before=3)

    # The previous version, exactly: same manifest bytes, same rows; every listed part is whole.
    assert (tmp_path / "ds" / "carf.json").read_bytes() == manifest
    ds = Dataset.open(tmp_path / "ds")
    assert ds.read(S.STEPS).sort(S.EPISODE_ID, S.STEP).equals(before)
    for table in ds.tables():
        for p in ds.part_paths(table):
            pq.read_table(p)
    assert len(list(steps_dir.glob("*.parquet"))) > len(ds.parts(S.STEPS))  # orphans exist but are invisible

    # The next run finishes the job and sweeps the orphans.
    r = ingest([rec], tmp_path / "ds", load_mapping(tmp_path / "rig.toml"))
    assert r.bad == [] and r.unchanged == 3 and len(r.ingested) == 57
    ds = Dataset.open(tmp_path / "ds")
    assert ds.read(S.EPISODES).height == 60
    assert sorted(p.stem for p in steps_dir.glob("*.parquet")) == sorted(ds.parts(S.STEPS))
    assert not [p for p in steps_dir.iterdir() if ".tmp-" in p.name]
