"""Nothing is written or deleted outside the dataset folder, whatever names the mapping or carf.json hold."""

from __future__ import annotations

import json
import re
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


# ---- every writer inside the dataset is confined (issue 21) ------------------------------------------------------
# (sub-folder of the dataset, the command that writes it). A symlink from that sub-folder to a folder outside the
# dataset is refused with one line before anything is written there. A new writer belongs in this list; the scan
# below fails when one builds a dataset path without Dataset.table_dir / Dataset.subpath.
def _writers(ep: str) -> list[tuple[str, list[str]]]:
    return [
        ("scorer", ["score", "DS", "--retrain", "--epochs", "1"]),
        ("scores", ["score", "DS", "--retrain", "--epochs", "1"]),
        ("curated", ["score", "DS", "--retrain", "--epochs", "1"]),
        ("labels", ["label", "DS", "--force"]),
        ("synthetic", ["label", "DS", "--force"]),
        ("annotations", ["annotate", "DS", ep, "0:5", S.FAILURE_CRITICAL]),
        ("audit", ["audit", "DS"]),
        ("views", ["view", "DS"]),
        ("runs", ["train", "DS", "--epochs", "1", "--hidden", "32", "--blocks", "1", "--batch-size", "32"]),
    ]


@pytest.fixture(scope="module")
def scored_ds(tmp_path_factory):
    from export_factory import make_scored

    return make_scored(tmp_path_factory.mktemp("confined") / "ds", camera=None, n_success=3, n_failed=2,
                       num_steps=40, changes=(20,))


WRITERS = [w for w, _ in _writers("")]


@pytest.mark.parametrize("sub", WRITERS)
def test_every_writer_refuses_a_subfolder_symlinked_out_of_the_dataset(scored_ds, tmp_path, sub, monkeypatch):
    import shutil

    import polars as pl

    monkeypatch.delenv("DISPLAY", raising=False)  # `carf view DS` then writes DS/views/<name>/
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    ds = tmp_path / "ds"
    shutil.copytree(scored_ds.path, ds, symlinks=True)
    ep = Dataset.open(ds).read(S.EPISODES).filter(~pl.col(S.SUCCESS))[S.EPISODE_ID][0]
    args = dict(_writers(ep))[sub]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    if (ds / sub).exists():
        shutil.copytree(ds / sub, elsewhere, dirs_exist_ok=True)  # the same files, outside: a write would land here
        shutil.rmtree(ds / sub)
    (elsewhere / "config.json").write_text('{"theirs": true}')
    pq.write_table(pa.table({"x": [1, 2, 3]}), elsewhere / "precious.parquet")
    def everything() -> dict[str, bytes | None]:
        return {p.relative_to(elsewhere).as_posix(): None if p.is_dir() else p.read_bytes()
                for p in sorted(elsewhere.rglob("*"))}

    before = everything()
    (ds / sub).symlink_to(elsewhere, target_is_directory=True)

    from typer.testing import CliRunner

    from carf_cli.app import app

    res = CliRunner().invoke(app, [str(ds) if a == "DS" else a for a in args])
    said = str(res.exception) if isinstance(res.exception, CarfError) else res.output  # main() prints it so
    assert res.exit_code != 0 and (res.exception is None or isinstance(res.exception, (SystemExit, CarfError))), said
    assert "Traceback" not in said and "resolves outside the dataset" in said, said
    assert everything() == before  # nothing written, replaced or deleted there


# Writing inside the dataset goes through these; anything else that joins a path onto a dataset's folder bypasses
# the confinement check. (Lines marked "# compared only" build a path they never write; a line that only reads a
# path, read_text() / exists() ..., is left alone: reading through a symlink changes nothing.)
_BYPASS = re.compile(r"\b(?:ds|dataset|self\.ds|self)\.path\s*(?:/|\.joinpath)|Path\((?:ds|dataset)\)\s*/"
                     r"|os\.path\.join\((?:ds|dataset)")
_ALLOWED = {"src/carf_data/core/store.py", "src/carf_data/core/confine.py"}
_READ = re.compile(r"\.(read_text|read_bytes|is_file|is_dir|exists)\(\)")  # a line that only reads or looks


def test_no_writer_builds_a_dataset_path_around_the_confinement():
    root = Path(__file__).resolve().parents[1]
    found = []
    for path in sorted([*(root / "src").rglob("*.py"), *(root / "cli").rglob("*.py")]):
        rel = path.relative_to(root).as_posix()
        if rel in _ALLOWED:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if _BYPASS.search(line) and "compared only" not in line and not _READ.search(line):
                found.append(f"{rel}:{n}: {line.strip()}")
    assert not found, "use Dataset.subpath(...) or Dataset.table_dir(...) (core/confine.py):\n" + "\n".join(found)
    assert _BYPASS.search("out = ds.path / 'scorer'") and _BYPASS.search("Path(dataset) / 'runs'")  # it can fail
    assert not _READ.search("(ds.path / 'scorer' / 'config.json').write_text(x)")
