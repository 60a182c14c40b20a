"""A new user's own recordings (issue 24): the draft mapping on a Franka teleop MCAP whose controller
topic carries the outcome buttons, on a simulator's robomimic-style HDF5 with an ``env`` attribute, and
the same HDF5 with a failure marked in a CSV sidecar. Files written with mcap's writer and h5py."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from own_data_fixtures import (
    ACTION_FIELD,
    EE_FIELD,
    LIFT_ENV,
    OUTCOME_FIELDS,
    ZERO_FIELDS,
    write_franka_mcap,
    write_lift_hdf5,
    write_sidecar,
)

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.sources import inspect_paths
from carf_data.ingest.stage import ingest


def _draft(files: list[Path]) -> str:
    found = inspect_paths(files)
    return draft_mapping(found["files"], found["varying"])


@pytest.fixture(scope="module")
def franka(tmp_path_factory):
    root = tmp_path_factory.mktemp("franka") / "teleop"
    return [write_franka_mcap(root / f"episode_{i}.mcap", ep=i) for i in range(4)]


def _section(text: str, name: str) -> list[str]:
    block = text.split(f"[{name}]\n", 1)[1]
    return block.split("\n[", 1)[0].splitlines()


def test_the_franka_draft_never_maps_an_outcome_into_state_or_action(franka, tmp_path):
    text = _draft(franka)
    m = loads_mapping(text)
    mapped = list(m.fields.state) + list(m.fields.action) + [m.fields.gripper or ""]
    assert not [p for p in mapped if re.search(r"success|failure|vr_controller", p)], mapped
    assert m.fields.action == (ACTION_FIELD,)  # the obvious float[7], not the controller's booleans
    assert m.source.task  # a task line, so `carf export` does not fail at the end
    labels = "\n".join(_section(text, "labels"))
    for f in OUTCOME_FIELDS:  # offered under [labels] instead
        assert f in labels
    # All-zero velocity and effort stay out of the state, with the reason.
    for f in ZERO_FIELDS:
        assert f not in m.fields.state
        assert re.search(rf"# left out: {re.escape(f)} is 0 in every sampled message", text)
    assert m.fields.ee_pos == (f"{EE_FIELD}[0:3]",)
    ee_line = next(x for x in _section(text, "fields") if x.startswith("ee_pos"))
    assert "CHECK" in ee_line  # the order and unit of a cartesian array are a guess
    # Every field chosen names its evidence: a comment on its line or the lines just above it.
    lines = _section(text, "fields")
    for i, line in enumerate(lines):
        if line and not line.startswith("#"):
            assert "#" in line or lines[i - 1].startswith("#"), line
    report = ingest(franka, tmp_path / "ds", m)
    assert report.bad == []
    steps = Dataset.open(tmp_path / "ds").read(S.STEPS)
    assert len(steps[S.ACTION][0]) == 7 and len(steps[S.EE_POS][0]) == 3


def test_a_constant_action_is_a_check_line(tmp_path):
    """A command topic recorded as all zeros is still the action, but not silently."""
    import json

    from mcap.writer import Writer
    from own_data_fixtures import T0

    path = tmp_path / "zero.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="t")
        sid = w.register_schema("s", "jsonschema", b"{}")
        st, ac = w.register_channel("/joint_state", "json", sid), w.register_channel("/action", "json", sid)
        for i in range(20):
            t = T0 + i * 50_000_000
            w.add_message(st, log_time=t, publish_time=t, data=json.dumps({"position": [0.1 * i, 1.0]}).encode())
            w.add_message(ac, log_time=t, publish_time=t, data=json.dumps({"data": [0.0] * 7}).encode())
        w.finish()
    text = _draft([path])
    assert loads_mapping(text).fields.action == ("/action.data",)
    line = next(x for x in text.splitlines() if x.startswith("action ="))
    assert "CHECK" in line
    assert re.search(r"/action.data: .*CHECK: constant in every sampled message", text)
    # Ingest takes it, and says so (issue 24, item 8).
    report = ingest([path], tmp_path / "ds", loads_mapping(text.replace('success = ["path"]', 'all = "success"')))
    assert report.bad == []
    assert [w for w in report.warnings if "action is constant over all 20 steps ([0, 0, 0, 0, ...])" in w]


def test_the_lift_hdf5_draft_names_the_task_and_leaves_outcomes_out(tmp_path):
    path = write_lift_hdf5(tmp_path / "rec" / "lift.hdf5")
    text = _draft([path])
    m = loads_mapping(text)
    assert m.source.task == LIFT_ENV
    assert not [k for k in m.fields.state if re.search(r"reward|done", k)]
    assert m.fields.ee_pos == ("obs/robot0_eef_pos",)
    assert "rewards" in "\n".join(_section(text, "labels"))
    ingest([path.parent], tmp_path / "ds", m)
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.TASK].unique().to_list() == [LIFT_ENV]


def test_the_env_attribute_is_the_task_without_a_task_line(tmp_path):
    """A hand-written mapping with no [source] task: the HDF5's `env` attribute names the task."""
    path = write_lift_hdf5(tmp_path / "rec" / "lift.hdf5", n_demos=3)
    write_sidecar(tmp_path / "rec" / "labels.csv", {"lift/demo_1": True, "lift/demo_2": False, "lift/demo_3": True})
    text = re.sub(r"(?m)^task = .*\n", "", _draft([path]))
    m = loads_mapping(text.split("[labels]")[0] + '[labels]\nsuccess = ["csv"]\ncsv = "labels.csv"\n')
    assert m.source.task is None
    report = ingest([tmp_path / "rec"], tmp_path / "ds", m)
    assert report.bad == [] and report.unlabeled == []
    eps = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert eps[S.TASK].to_list() == [LIFT_ENV] * 3
    assert eps[S.SUCCESS].to_list() == [True, False, True]


def test_info_lists_the_episode_ids_and_annotate_suggests_them(tmp_path):
    """`carf info DS --episodes` (and under --json) lists the ids `carf annotate` takes; an unknown id, or the
    viewer's recording name, gets the id it stands for (issue 24, item 5)."""
    import json

    from typer.testing import CliRunner

    from carf_cli.app import app
    from carf_data.annotate import annotations

    path = write_lift_hdf5(tmp_path / "rec" / "lift.hdf5", n_demos=3, n=40)
    write_sidecar(tmp_path / "rec" / "labels.csv", {"lift/demo_1": True, "lift/demo_2": False, "lift/demo_3": True})
    text = re.sub(r"(?m)^task = .*\n", "", _draft([path]))
    m = loads_mapping(text.split("[labels]")[0] + '[labels]\nsuccess = ["csv"]\ncsv = "labels.csv"\n')
    ingest([tmp_path / "rec"], tmp_path / "ds", m)
    annotations.add(Dataset.open(tmp_path / "ds"), "lift/demo_2", 10, 20, S.FAILURE_CRITICAL)
    runner = CliRunner()
    res = runner.invoke(app, ["info", str(tmp_path / "ds"), "--episodes"], env={"COLUMNS": "80"})
    assert res.exit_code == 0, res.output
    for eid in ("lift/demo_1", "lift/demo_2", "lift/demo_3"):
        assert eid in res.stdout
    res = runner.invoke(app, ["info", str(tmp_path / "ds"), "--episodes", "--json"])
    rows = {r["episode_id"]: r for r in json.loads(res.stdout)["episode_list"]}
    assert rows["lift/demo_2"]["success"] is False and rows["lift/demo_1"]["success"] is True
    assert rows["lift/demo_2"]["annotations"] == 1 and rows["lift/demo_2"]["annotated_steps"] == 10
    assert rows["lift/demo_1"]["num_steps"] == 40 and rows["lift/demo_3"]["task"] == LIFT_ENV
    res = runner.invoke(app, ["annotate", "--help"], env={"COLUMNS": "200"})
    assert "carf info DS --episodes" in res.stdout
    res = runner.invoke(app, ["annotate", str(tmp_path / "ds"), "0001_lift_demo_2", "10:20", "progressive"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "'lift/demo_2'" in res.stderr and "carf info DS --episodes" in res.stderr
    res = runner.invoke(app, ["annotate", str(tmp_path / "ds"), "lift/demo2", "10:20", "progressive"])
    assert res.exit_code == 2 and "did you mean 'lift/demo_2'" in res.stderr
    res = runner.invoke(app, ["annotate", str(tmp_path / "ds"), "--json"])
    assert [r["episode_id"] for r in json.loads(res.stdout)["listed"]] == ["lift/demo_2"]


def _carf80(*args) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "80"}
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=120)


def test_inspect_on_80_columns_keeps_every_name_whole_and_groups_similar_files(franka):
    """Issue 24, items 6 and 8: topic names and field paths are what a user copies into the mapping; four
    files with the same topics are one summary; a constant field and a topic stamped 0 are flagged."""
    from carf_data.ingest.sources import inspect_paths

    res = _carf80("inspect", *franka)
    assert res.returncode == 0, res.stderr
    assert "…" not in res.stdout
    assert all(len(line) <= 80 for line in res.stdout.splitlines())
    found = inspect_paths(franka)
    for t in found["files"][0]["topics"]:
        assert re.search(rf"│ {re.escape(t['topic'])} ", res.stdout), t["topic"]
        for p, _ in t["fields"]:
            assert re.search(rf"│ {re.escape(p)} ", res.stdout), p
    assert res.stdout.count("with the same topics") == 1 and "4 files with the same topics" in res.stdout
    err = " ".join(res.stderr.split())
    for f in ZERO_FIELDS:
        assert f"warning: {f} is 0 in every sampled message" in err
    assert re.search(r"warning: /tf: 4 messages whose log times span 1.7e\+09 s .* give 1.8e-09 Hz", err)
    assert "/vr_controller.failure is" not in err  # a boolean that never changes is not a sensor problem
    assert any(f.startswith("/tf:") for f in found["flags"])


@pytest.mark.slow
def test_audit_on_80_columns_shows_every_header(tmp_path):
    from score_factory import make_labelled

    make_labelled(tmp_path / "ds", variants=2, n_success=4, n_failed=2, num_steps=40, changes=(20,))
    from typer.testing import CliRunner

    from carf_cli.app import app

    assert CliRunner().invoke(app, ["score", str(tmp_path / "ds"), "--epochs", "1", "--hidden", "8"]).exit_code == 0
    res = _carf80("audit", tmp_path / "ds")
    assert res.returncode == 0, res.stderr
    assert "…" not in res.stdout and all(len(line) <= 80 for line in res.stdout.splitlines())
    head = res.stdout.split("┡")[0]
    for word in ("tau1", "tau2", "prog.", "crit.", "indet.", "recall", "false", "alarm"):
        assert word in head
