"""`carf ingest --workers N`: the reader processes die with their parent (issue 13: a kill -9 of the parent
left them running and writing orphan parts)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S


def _alive(procs: list[psutil.Process]) -> list[psutil.Process]:
    out = []
    for p in procs:
        try:
            if p.status() != psutil.STATUS_ZOMBIE:  # a zombie has exited; only its reaper is missing
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def test_workers_die_with_a_killed_parent(tmp_path):
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    for i in range(60):
        write_rig_mcap(tmp_path / "rec" / f"ep_{i:04d}.mcap", ep=i, n=60, camera_every=60)
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "ingest", "rec", "--out", "ds", "--mapping",
                             "rig.toml", "--workers", "3"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    parent = psutil.Process(proc.pid)
    steps = tmp_path / "ds" / S.STEPS
    deadline = time.monotonic() + 120
    children: list[psutil.Process] = []
    while time.monotonic() < deadline and proc.poll() is None:
        children = parent.children(recursive=True)
        if len(children) >= 2 and len(list(steps.glob("*.parquet"))) >= 3:  # helpers up and writing
            break
        time.sleep(0.005)
    assert proc.poll() is None, "ingest finished before it could be killed: make the recordings larger"
    assert len(children) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    _gone, alive = psutil.wait_procs(children, timeout=20)
    alive = _alive(alive)
    for p in alive:  # do not leave them behind when the test fails
        p.kill()
    assert not alive, f"{len(alive)} of {len(children)} worker process(es) outlived their parent"
    # Nothing after the kill: no part lands once every worker is gone, and the dataset was never published.
    n = len(list(steps.glob("*.parquet")))
    time.sleep(0.5)
    assert len(list(steps.glob("*.parquet"))) == n
    assert not (tmp_path / "ds" / "carf.json").exists()
