"""Nothing is written or deleted outside the dataset folder, whatever names the mapping or carf.json hold."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest


def victim(folder: Path) -> dict[str, bytes]:
    """A folder of someone else's Parquet files; returns its content to compare with afterwards."""
    folder.mkdir(parents=True)
    pq.write_table(pa.table({"x": [1, 2, 3]}), folder / "precious.parquet")
    return snapshot(folder)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def carf(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_a_camera_name_that_climbs_out_is_refused_and_touches_nothing(tmp_path):
    before = victim(tmp_path / "victim")
    write_rig_mcap(tmp_path / "rec" / "success" / "ep_0000.mcap", n=6)
    text = RIG_MAPPING.replace('front = "/camera', '"../../victim" = "/camera')
    (tmp_path / "rig.toml").write_text(text)

    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "[cameras] camera name '../../victim'" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert snapshot(tmp_path / "victim") == before
    with pytest.raises(CarfError, match="not a safe name"):
        loads_mapping(text, "rig.toml")

    # The store refuses too, should a mapping reach it without the parser's check.
    m = replace(loads_mapping(RIG_MAPPING, "rig.toml"), cameras={"../../victim": "/camera/front/image/compressed"})
    r = ingest([tmp_path / "rec"], tmp_path / "ds2", m)
    assert not r.ingested and "not a safe name" in r.bad[0][1]
    assert snapshot(tmp_path / "victim") == before


@pytest.mark.parametrize("where", ["tables", "sources"])
def test_a_crafted_table_name_in_carf_json_is_refused_and_touches_nothing(tmp_path, where):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", n=6)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    ingest([rec], tmp_path / "ds", loads_mapping(RIG_MAPPING, "rig.toml"))
    before = victim(tmp_path / "victim2")

    manifest_path = tmp_path / "ds" / S.MANIFEST
    m = json.loads(manifest_path.read_text())
    if where == "tables":
        m["tables"]["frames/../../victim2"] = {"parts": []}
    else:
        (src,) = m["sources"]
        m["sources"][src]["parts"]["frames/../../victim2"] = "precious"
    manifest_path.write_text(json.dumps(m))
    write_rig_mcap(rec / "success" / "ep_0001.mcap", ep=1, n=6)  # a change, so the next ingest would publish

    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "frames/../../victim2" in res.stderr and "carf.json" in res.stderr
    assert snapshot(tmp_path / "victim2") == before
    for cmd in (("info", "ds"), ("label", "ds")):
        res = carf(*cmd, cwd=tmp_path)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert snapshot(tmp_path / "victim2") == before


def test_a_part_name_that_climbs_out_is_refused(tmp_path):
    before = victim(tmp_path / "victim3")
    ds = Dataset.create(tmp_path / "ds")
    with pytest.raises(CarfError, match="not a safe name"):
        ds.write_part(S.EPISODES, S.SCHEMAS[S.EPISODES].empty_table(), part="../../victim3/precious")
    with pytest.raises(CarfError, match="not a safe name"):
        ds.sweep("../victim3", keep=[])
    assert snapshot(tmp_path / "victim3") == before


def test_a_table_folder_symlinked_out_of_the_dataset_is_refused(tmp_path):
    before = victim(tmp_path / "victim4")
    ds = Dataset.create(tmp_path / "ds")
    (ds.path / "frames").mkdir()
    (ds.path / "frames" / "front").symlink_to(tmp_path / "victim4")
    with pytest.raises(CarfError, match="resolves outside the dataset"):
        ds.sweep(S.frames_table("front"), keep=[])
    assert snapshot(tmp_path / "victim4") == before
