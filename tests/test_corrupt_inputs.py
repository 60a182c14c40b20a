"""Corrupt inputs and damaged datasets give one line and a non-zero exit, never a traceback (each was a
traceback with exit 1 before)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap
from test_lerobot_ingest import write_lerobot

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest


def carf(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=180)


def one_line_error(res: subprocess.CompletedProcess, *needles: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.stderr
    for n in needles:
        assert n in " ".join(res.stderr.split()), res.stderr


@pytest.mark.parametrize("info, needle, code", [([], "is not a JSON object", 2), ({"fps": "thirty"}, "fps 'thirty'", 1)])
def test_a_broken_lerobot_info_json(tmp_path, info, needle, code):
    write_lerobot(tmp_path / "lr")
    meta = tmp_path / "lr" / "meta" / "info.json"
    if isinstance(info, dict):
        info = {**json.loads(meta.read_text()), **info}
    meta.write_text(json.dumps(info))
    res = carf("ingest", "lr", "--out", "ds", cwd=tmp_path)
    if code == 2:  # found while looking for recordings: the run stops with one line
        one_line_error(res, needle)
    else:  # found reading each data file: reported as bad, exit 1 without --skip-bad
        assert res.returncode == 1 and "Traceback" not in res.stderr and needle in res.stderr, res.stderr


def test_a_truncated_lerobot_tasks_parquet(tmp_path):
    write_lerobot(tmp_path / "lr")
    tasks = tmp_path / "lr" / "meta" / "tasks.parquet"
    tasks.write_bytes(tasks.read_bytes()[:40])
    res = carf("ingest", "lr", "--out", "ds", cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert "meta/tasks.parquet is not a readable Parquet file" in res.stderr


@pytest.mark.parametrize("cmd", [("info", "ds"), ("label", "ds")])
def test_a_carf_json_that_is_a_list(tmp_path, cmd):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / S.MANIFEST).write_text("[]")
    one_line_error(carf(*cmd, cwd=tmp_path), "carf.json is not a JSON object")


@pytest.fixture
def ingested(tmp_path) -> Path:
    rec = tmp_path / "rec"
    for i in range(2):
        write_rig_mcap(rec / "success" / f"ep_{i}.mcap", ep=i, n=40)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    ingest([rec], tmp_path / "ds", loads_mapping(RIG_MAPPING, "rig.toml"))
    return tmp_path


@pytest.mark.parametrize("damage", ["deleted", "truncated"])
@pytest.mark.parametrize("cmd", [("info", "ds"), ("label", "ds", "--force")])
def test_a_listed_part_deleted_or_truncated(ingested, damage, cmd):
    part = Dataset.open(ingested / "ds").part_paths(S.STEPS)[0]
    if damage == "deleted":
        part.unlink()
    else:
        part.write_bytes(part.read_bytes()[:100])
    one_line_error(carf(*cmd, cwd=ingested), f"table `steps`: part {part.name}",
                   "missing" if damage == "deleted" else "truncated")

    # Re-ingesting the same sources repairs it: the source whose part is damaged is read again.
    r = ingest([ingested / "rec"], ingested / "ds", loads_mapping(RIG_MAPPING, "rig.toml"))
    assert len(r.ingested) == 1 and r.unchanged == 1
    assert carf("info", "ds", cwd=ingested).returncode == 0
