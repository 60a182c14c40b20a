"""Labels of recordings in a third-party layout (three unaligned topic rates, a gripper in mm, larger =
open, that chatters at the grasp), written with mcap's JSON and protobuf writers, through ingest and label."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from layout_fixtures import CLOSE_S, MAPPING_FIELDS, MAPPING_NO_GRIPPER, T0, write_layout_mcap

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import ingest
from carf_data.label.stage import LabelConfig, label_dataset


def _labelled(tmp_path, mapping: str, files: dict[str, dict]) -> Dataset:
    rec = tmp_path / "rec"
    for name, kw in files.items():
        write_layout_mcap(rec / "success" / name, **kw)
    report = ingest([rec], tmp_path / "ds", loads_mapping(mapping))
    assert report.bad == []
    ds = Dataset.open(tmp_path / "ds")
    label_dataset(ds, LabelConfig(variants=0))
    return ds


def _k(ds: Dataset) -> dict[str, int]:
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    return dict(zip(ep[S.EPISODE_ID].to_list(), ep[S.NUM_SUBTASKS].to_list(), strict=True))


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_leaving_out_the_clock_does_not_let_chatter_through(tmp_path, encoding):
    # No [clock]: the first state topic (40 Hz, twice the command rate) clocks the steps. The grasp
    # chatters: closed 0.2 s, open 0.2 s, then settled. At 40 Hz that is 8 + 8 steps, which a dwell
    # counted in steps (5) kept as two real changes; a dwell of 0.25 s removes them at any step rate.
    files = {f"ep_{i}.mcap": dict(state_hz=40.0, action_hz=20.0, gripper_hz=20.0, bounce_s=0.2 if i % 2 else 0.0,
                                  ep=i, encoding=encoding) for i in range(4)}
    ds = _labelled(tmp_path, MAPPING_FIELDS, files)
    assert ds.read(S.EPISODES)[S.FPS].to_list() == pytest.approx([40.0] * 4, rel=1e-3)
    assert _k(ds) == {f"success/ep_{i}": 3 for i in range(4)}
    # The chattering episodes' first boundary is where the gripper settles closed (after the bounce).
    sub = ds.read(S.SUBTASKS).filter(pl.col(S.EPISODE_ID) == "success/ep_1").sort(S.SUBTASK)
    steps = ds.read(S.STEPS).filter(pl.col(S.EPISODE_ID) == "success/ep_1").sort(S.STEP)
    t_boundary = (steps[S.TIMESTAMP_NS][sub[S.START_STEP][1]] - T0) / 1e9
    assert t_boundary == pytest.approx(CLOSE_S + 0.4, abs=0.03)


def test_a_glitch_of_two_slow_sensor_messages_is_chatter_at_a_fast_control_rate(tmp_path):
    # The gripper reports at 12.5 Hz; control (the clock) runs at 31.25 Hz. A glitch open of two sensor
    # messages (0.16 s) spans exactly 5 control steps: kept by a 5-step dwell, chatter for 0.25 s (8 steps).
    mapping = '[clock]\ntopic = "/arm/command"\n' + MAPPING_FIELDS
    files = {"ep_0.mcap": dict(state_hz=40.0, action_hz=31.25, gripper_hz=12.5, bounce_s=0.16, bounce_after_s=0.4)}
    ds = _labelled(tmp_path, mapping, files)
    steps = ds.read(S.STEPS).sort(S.STEP)
    g = steps[S.GRIPPER].to_numpy()
    t = (steps[S.TIMESTAMP_NS].to_numpy() - T0) / 1e9
    glitch = (g < 0.5) & (t > CLOSE_S + 0.3) & (t < CLOSE_S + 0.7)
    assert glitch.sum() == 5  # the situation: the glitch spans exactly 5 steps
    assert _k(ds) == {"success/ep_0": 3}
    summary = ds.stage("label")["summary"]
    assert summary["dwell_steps"] == [8, 8]  # ceil(0.25 s * 31.25 Hz)
    sub = ds.read(S.SUBTASKS).sort(S.SUBTASK)
    # The grasp itself (within one sensor period), not the end of the glitch 0.56 s later.
    assert t[sub[S.START_STEP][1]] == pytest.approx(CLOSE_S, abs=0.08)
    assert np.all(g[sub[S.START_STEP][1]:sub[S.END_STEP][1]][:3] > 0.5)


def test_ingest_warns_in_one_line_when_the_clock_outruns_the_commands(tmp_path):
    from typer.testing import CliRunner

    from carf_cli.app import app

    rec = tmp_path / "rec"
    for i in range(3):
        write_layout_mcap(rec / "success" / f"ep_{i}.mcap", state_hz=40.0, action_hz=20.0, ep=i)
    (tmp_path / "m.toml").write_text(MAPPING_FIELDS)
    report = ingest([rec], tmp_path / "ds", loads_mapping(MAPPING_FIELDS))
    assert len(report.warnings) == 3 and all("runs at 40.0 Hz, faster than the action topic" in w
                                             for w in report.warnings)
    assert report.warnings[0].startswith(str(rec / "success" / "ep_0.mcap"))
    assert "/arm/state runs at 40.0 Hz" in report.warnings[0] and "/arm/command (20.0 Hz)" in report.warnings[0]
    res = CliRunner().invoke(app, ["ingest", str(rec), "--out", str(tmp_path / "ds2"), "--mapping",
                                   str(tmp_path / "m.toml")])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if "warning:" in ln]
    assert len(lines) == 1 and "(the same in 2 more file(s))" in lines[0] and '[clock] topic = "/arm/command"' in lines[0]
    # Clocked by the commands themselves: no warning.
    report = ingest([rec], tmp_path / "ds3", loads_mapping('[clock]\ntopic = "/arm/command"\n' + MAPPING_FIELDS))
    assert report.warnings == []


def test_a_robot_without_a_gripper_is_labelled_k1_with_one_warning_each(tmp_path):
    import warnings

    from typer.testing import CliRunner

    from carf_cli.app import app
    from carf_data.label.stage import NoGripperChangeWarning, NoGripperWarning

    rec = tmp_path / "rec"
    for i in range(3):
        write_layout_mcap(rec / "success" / f"wipe_{i}.mcap", action_hz=40.0, gripper=False, ep=i)
    (tmp_path / "m.toml").write_text(MAPPING_NO_GRIPPER)
    runner = CliRunner()
    res = runner.invoke(app, ["ingest", str(rec), "--out", str(tmp_path / "ds"), "--mapping", str(tmp_path / "m.toml")])
    assert res.exit_code == 0, res.output
    said = [ln for ln in res.stderr.splitlines() if "warning:" in ln]
    assert len(said) == 1 and "names no gripper" in said[0] and "K = 1" in said[0]  # once, not once per file

    ds = Dataset.open(tmp_path / "ds")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = label_dataset(ds)  # default variants: none can be made without a gripper, and that is no error
    kinds = [w.category for w in caught]
    assert kinds == [NoGripperWarning] and NoGripperChangeWarning not in kinds
    assert summary.no_gripper == 3 and summary.variants == 0 and summary.k_histogram == {1: 3}
    assert _k(ds) == {f"success/wipe_{i}": 1 for i in range(3)}
    progress = ds.read(S.LABELS).filter(pl.col(S.EPISODE_ID) == "success/wipe_0").sort(S.STEP)[S.PROGRESS].to_numpy()
    assert progress[0] == 0.0 and progress[-1] == 1.0  # one ramp at the end
    res = runner.invoke(app, ["label", str(tmp_path / "ds"), "--force"])
    assert res.exit_code == 0, res.output
    said = [ln for ln in res.stderr.splitlines() if "warning:" in ln]
    assert len(said) == 1 and "no gripper signal" in said[0] and "no synthetic failures" in said[0]


def test_the_no_change_warning_says_which_changes_were_chatter(tmp_path):
    # Two episodes: one never closes, one closes only for 0.15 s (shorter than the 0.25 s dwell).
    from typer.testing import CliRunner

    from carf_cli.app import app

    rec = tmp_path / "rec"
    write_layout_mcap(rec / "success" / "a.mcap", action_hz=20.0, bounce_s=0.0, ep=0)
    (tmp_path / "m.toml").write_text('[clock]\ntopic = "/arm/command"\n' + MAPPING_FIELDS)
    ingest([rec], tmp_path / "ds", loads_mapping((tmp_path / "m.toml").read_text()))
    res = CliRunner().invoke(app, ["label", str(tmp_path / "ds"), "--min-dwell", "1.5", "--variants", "0"])
    assert res.exit_code == 0, res.output
    # The 1 s grasp is shorter than a 1.5 s dwell: K = 1, and the warning says it was debounced.
    line = next(ln for ln in res.stderr.splitlines() if "no gripper change" in ln)
    assert "1 of them had gripper changes, all shorter than --min-dwell 1.5 s" in line
    res = CliRunner().invoke(app, ["label", str(tmp_path / "ds"), "--variants", "0"])
    assert "no gripper change" not in res.stderr and _k(Dataset.open(tmp_path / "ds")) == {"success/a": 3}
