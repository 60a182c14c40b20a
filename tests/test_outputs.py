"""carf deletes or overwrites only what it wrote (issue 21): every folder a command writes outside the dataset is
new, empty, or carf's own (its `.carf-output.json` marker names the command and lists the files); anything else is
refused with one line and exit 2 before any work, and replacing an earlier output removes only the listed files."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from export_factory import make_scored
from ingest_fixtures import RIG_MAPPING, write_rig_mcap
from train_factory import PointMass, make_train_dataset
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core.errors import CarfError
from carf_train.config import EvalConfig, make_config
from carf_train.evaluate import evaluate
from carf_train.train import train

MARKER = ".carf-output.json"  # core/outputs.py; spelled out so that this file also runs against carf before it


def files_in(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != MARKER)


def users_folder(folder: Path) -> dict[str, bytes]:
    """The issue's folder: a thesis and a sub-folder of data, none of it carf's. Returns its content."""
    folder.mkdir(parents=True)
    (folder / "thesis.txt").write_text("x")
    (folder / "sub").mkdir()
    (folder / "sub" / "data.csv").write_text("y")
    return snapshot(folder)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def carf(*args) -> subprocess.CompletedProcess:
    """The command in this process (as `carf ...` runs it: a CarfError is one line, exit 2)."""
    res = CliRunner().invoke(app, [str(a) for a in args])
    if isinstance(res.exception, CarfError):  # raised past a command without user_errors(): main() prints it so
        return subprocess.CompletedProcess(args, 2, "", f"error: {res.exception}\n")
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    return subprocess.CompletedProcess(args, res.exit_code, res.output, res.output)


def refused(res: subprocess.CompletedProcess, says: str) -> None:
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = [line for line in res.stderr.strip().splitlines() if not re.search(r"\d:\d\d:\d\d", line)]  # not a bar
    assert "Traceback" not in res.stderr and len(lines) == 1, res.stderr
    assert says in res.stderr, res.stderr


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    return make_scored(tmp_path_factory.mktemp("outputs") / "ds", camera=None, n_success=3, n_failed=2,
                       num_steps=40, changes=(20,))


@pytest.mark.parametrize("command", ["view", "score"])
def test_rrd_into_a_folder_of_the_users_is_refused_and_deletes_nothing(scored, tmp_path, command):
    before = users_folder(tmp_path / "d")
    refused(carf(command, scored.path, "--rrd", tmp_path / "d"), "carf did not write it")
    assert snapshot(tmp_path / "d") == before
    assert [p.name for p in tmp_path.iterdir()] == ["d"]  # no temporary folder left beside it either


def test_a_view_replaces_its_own_earlier_view_and_only_that(scored, tmp_path):
    out = tmp_path / "v"
    assert carf("view", scored.path, "--rrd", out).returncode == 0
    marker = json.loads((out / MARKER).read_text())
    assert marker["command"] == "view" and "dataset.rrd" in marker["files"]
    assert sorted(marker["files"]) == sorted(files_in(out))
    res = carf("view", scored.path, "--rrd", out, "--tau1", "0.2", "--tau2", "-0.2")  # its own: replaced
    assert res.returncode == 0, res.stderr
    (out / "notes.md").write_text("mine")  # a file of the user's put into carf's folder: now it is not carf's alone
    refused(carf("view", scored.path, "--rrd", out), "1 file(s) carf did not write (e.g. notes.md)")
    assert (out / "notes.md").read_text() == "mine" and (out / "dataset.rrd").is_file()


def test_export_overwrite_never_replaces_a_lerobot_dataset_carf_did_not_make(scored, tmp_path):
    theirs = tmp_path / "lerobot_ds"
    (theirs / "meta").mkdir(parents=True)
    (theirs / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0"}))
    (theirs / "README.md").write_text("my dataset")
    (theirs / "data").mkdir()
    pq.write_table(pa.table({"x": [1]}), theirs / "data" / "file-000.parquet")
    before = snapshot(theirs)
    refused(carf("export", scored.path, "--out", theirs, "--overwrite"), "carf did not write it")
    assert snapshot(theirs) == before


def test_export_overwrite_removes_only_the_files_carf_listed(scored, tmp_path):
    out = tmp_path / "ex"
    assert carf("export", scored.path, "--out", out).returncode == 0
    listed = json.loads((out / MARKER).read_text())
    assert listed["command"] == "export" and sorted(listed["files"]) == files_in(out)
    refused(carf("export", scored.path, "--out", out), "already exists and holds an earlier `carf export`")
    assert carf("export", scored.path, "--out", out, "--overwrite").returncode == 0
    (out / "README.md").write_text("notes about this export")
    refused(carf("export", scored.path, "--out", out, "--overwrite"), "carf did not write (e.g. README.md)")
    assert (out / "README.md").read_text() == "notes about this export" and (out / "meta" / "info.json").is_file()
    # An earlier output of another command is not an export's to replace.
    assert carf("view", scored.path, "--rrd", tmp_path / "v").returncode == 0
    refused(carf("export", scored.path, "--out", tmp_path / "v", "--overwrite"), "the output of `carf view`")


def test_an_export_inside_the_dataset_or_a_dataset_inside_an_export_is_refused(scored, tmp_path):
    refused(carf("export", scored.path, "--out", scored.path / "exp"), "is inside the carf dataset")
    assert not (scored.path / "exp").exists() and not list(scored.path.glob(".exp*"))
    out = tmp_path / "ex"
    assert carf("export", scored.path, "--out", out).returncode == 0
    write_rig_mcap(tmp_path / "rec" / "success" / "ep_0000.mcap", n=6)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    refused(carf("ingest", tmp_path / "rec", "--out", out / "ds", "--mapping", tmp_path / "rig.toml"),
            "is inside the output of `carf export`")
    assert not (out / "ds").exists()


FAST = {"method": "carf", "epochs": 1, "hidden": 32, "blocks": 1, "batch_size": 32}


def test_train_out_refuses_a_folder_of_the_users_before_training(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    before = users_folder(tmp_path / "mine")
    with pytest.raises(CarfError, match="carf did not write it"):
        train(ds.path, tmp_path / "mine", make_config(**FAST))
    assert snapshot(tmp_path / "mine") == before


def test_a_run_folder_is_retrained_and_evaluated_in_place_and_eval_never_overwrites_a_users_file(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2)
    run = tmp_path / "run"
    train(ds.path, run, make_config(**FAST))
    evaluate(run, "pm", EvalConfig(episodes=2), task_factory=PointMass)  # RUN/eval/pm_seed0.json, listed
    assert "eval/pm_seed0.json" in json.loads((run / MARKER).read_text())["files"]
    evaluate(run, "pm", EvalConfig(episodes=2), task_factory=PointMass)  # its own result: replaced
    train(ds.path, run, make_config(**FAST))  # the earlier run's files, its evaluation included, are carf's
    assert not (run / "eval" / "pm_seed0.json").exists()  # the earlier weights' result went with them
    (tmp_path / "results.json").write_text("my numbers")
    with pytest.raises(CarfError, match="carf did not write it"):
        evaluate(run, "pm", EvalConfig(episodes=2), task_factory=PointMass, out=tmp_path / "results.json")
    assert (tmp_path / "results.json").read_text() == "my numbers"
    evaluate(run, "pm", EvalConfig(episodes=2), task_factory=PointMass, out=tmp_path / "e.json")
    evaluate(run, "pm", EvalConfig(episodes=2), task_factory=PointMass, out=tmp_path / "e.json")  # an eval result


def test_sim_record_refuses_a_folder_of_the_users(tmp_path):
    before = users_folder(tmp_path / "rec")
    refused(carf("sim", "record", "--task", "pick_lift", "--out", tmp_path / "rec", "--success", "1", "--no-images"),
            "carf did not write it")
    assert snapshot(tmp_path / "rec") == before


def test_demo_fresh_deletes_only_what_an_earlier_demo_wrote(tmp_path):
    before = users_folder(tmp_path / "mine")
    refused(carf("demo", "--out", tmp_path / "mine", "--fresh"), "carf did not write it")
    assert snapshot(tmp_path / "mine") == before


def test_replacing_removes_the_listed_files_and_the_folders_they_leave_empty_only(tmp_path):
    from carf_data.core import outputs

    out = tmp_path / "o"
    (out / "a").mkdir(parents=True)
    (out / "a" / "x.bin").write_text("carf's")
    (out / "b").mkdir()
    (out / "b" / "y.txt").write_text("the user's")
    outputs.write_marker(out, "export", ["a/x.bin", "b/y.txt", "../outside.txt"])
    (tmp_path / "outside.txt").write_text("never")
    left = outputs.remove_listed(out, ["a/x.bin", "../outside.txt"])
    assert left == ["b/y.txt"] and not (out / "a").exists() and (tmp_path / "outside.txt").read_text() == "never"
    assert (out / "b" / "y.txt").read_text() == "the user's"


@pytest.mark.parametrize("weight", ["nan", "inf", "-1"])
def test_a_progressive_weight_out_of_range_writes_no_export(scored, tmp_path, weight):
    from carf_data.export.lerobot import ExportConfig, export_lerobot

    refused(carf("export", scored.path, "--out", tmp_path / "ex", "--progressive-weight", weight),
            "--progressive-weight")
    assert not (tmp_path / "ex").exists()
    with pytest.raises(CarfError, match="--progressive-weight must be a finite number >= 0"):  # the library too
        export_lerobot(scored, tmp_path / "ex", ExportConfig(progressive_weight=float(weight)))
    assert not (tmp_path / "ex").exists()


def test_audit_out_refuses_a_folder_of_the_users_and_rewrites_its_own(scored, tmp_path):
    before = users_folder(tmp_path / "mine")
    refused(carf("audit", scored.path, "--out", tmp_path / "mine"), "carf did not write it")
    assert snapshot(tmp_path / "mine") == before
    assert carf("audit", scored.path, "--out", tmp_path / "rep").returncode == 0
    listed = json.loads((tmp_path / "rep" / MARKER).read_text())
    assert listed["command"] == "audit" and "report.md" in listed["files"] and files_in(tmp_path / "rep") == sorted(
        listed["files"])
    assert carf("audit", scored.path, "--out", tmp_path / "rep").returncode == 0  # its own report: rewritten
