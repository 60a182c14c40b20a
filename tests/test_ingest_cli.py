"""The `carf ingest`, `carf info`, `carf inspect` commands (Typer's runner, in-process)."""

from __future__ import annotations

import json

from ingest_fixtures import RIG_MAPPING, write_rig_mcap
from test_lerobot_ingest import write_lerobot
from typer.testing import CliRunner

from carf_cli.app import app

runner = CliRunner()


def test_ingest_then_info_and_inspect(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", n=12, metadata={"task": "lift", "success": "true"})
    write_rig_mcap(rec / "runs" / "ep_0001.mcap", n=9)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    res = runner.invoke(app, ["ingest", str(rec), "--out", str(tmp_path / "ds"), "--mapping", str(tmp_path / "rig.toml"),
                              "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout[res.stdout.index("{"):])
    assert report["episodes_added"] == 2 and report["unlabeled"] == ["runs/ep_0001"]

    res = runner.invoke(app, ["info", str(tmp_path / "ds"), "--json"])
    info = json.loads(res.stdout)
    assert (info["episodes"], info["successful"], info["failed"], info["unlabeled"]) == (2, 1, 0, 1)
    assert (info["steps"], info["state_dim"], info["action_dim"]) == (21, 10, 7)
    assert info["cameras"] == {"front": 4 + 3} and info["stages"] == {"ingest": "current"}
    assert info["tasks"] == {"lift": 1, "(none)": 1}
    assert runner.invoke(app, ["info", str(tmp_path / "ds")]).exit_code == 0

    res = runner.invoke(app, ["inspect", str(rec / "success" / "ep_0000.mcap"), "--json"])
    topics = {t["topic"]: t for t in json.loads(res.stdout)["files"][0]["topics"]}
    assert topics["/carf/state"]["schema"] == "std_msgs/msg/Float32MultiArray" and topics["/carf/state"]["messages"] == 12
    assert ["/carf/state.data", "float[10]"] in topics["/carf/state"]["fields"]
    assert ["/gripper/joint_states.position", "float[1]"] in topics["/gripper/joint_states"]["fields"]
    assert json.loads(res.stdout)["files"][0]["metadata"] == {"carf": {"task": "lift", "success": "true"}}
    plain = runner.invoke(app, ["inspect", str(rec / "success" / "ep_0000.mcap")])
    assert plain.exit_code == 0 and "/ee_pose.pose.position.x" in plain.stdout


def test_lerobot_needs_no_mapping_but_mcap_does(tmp_path):
    write_lerobot(tmp_path / "koch")
    res = runner.invoke(app, ["ingest", str(tmp_path / "koch"), "--out", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    write_rig_mcap(tmp_path / "rec" / "a.mcap", n=4)
    res = runner.invoke(app, ["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "ds2")])
    assert res.exit_code != 0 and "a mapping file is needed" in str(res.exception)
