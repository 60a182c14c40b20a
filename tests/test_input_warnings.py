"""Input that is probably wrong gets a warning or an error, never silence (each was exit 0 and no word before)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core.errors import CarfError
from carf_data.ingest.mapping import loads_mapping, parse_mapping
from carf_data.ingest.stage import ingest
from carf_data.score.thresholds import check_pair, task_thresholds

MAPPING = parse_mapping({"fields": {"state": "/robot.joints", "action": "/robot.cmd"}})


def write_times(path: Path, times: list[int]) -> Path:
    """A JSON MCAP (mcap's writer) with one /robot message per time, in the order given."""
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="carf-tests")
        cid = w.register_channel("/robot", "json", w.register_schema("robot", "jsonschema", b"{}"))
        for i, t in enumerate(times):
            w.add_message(cid, log_time=t, publish_time=t, sequence=i,
                          data=json.dumps({"joints": [float(i), 0.0], "cmd": [0.0]}).encode())
        w.finish()
    return path


def carf(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def warnings_of(tmp_path: Path, times: list[int]) -> list[str]:
    r = ingest([write_times(tmp_path / "rec" / "ep.mcap", times)], tmp_path / "ds", MAPPING)
    assert r.bad == [] and r.ingested
    assert sum("names no gripper" in w for w in r.warnings) == 1  # MAPPING has none: said once (issue 12)
    return [w for w in r.warnings if "names no gripper" not in w]


def test_a_one_message_episode_is_a_warning(tmp_path):
    (w,) = warnings_of(tmp_path, [1_000])
    assert "episode ep: 1 step only" in w


def test_duplicate_timestamps_are_a_warning(tmp_path):
    (w,) = warnings_of(tmp_path, [1_000, 2_000, 2_000, 3_000, 3_000, 4_000])
    assert "2 of 6 steps have the same time as the step before" in w


def test_time_going_backwards_in_the_file_is_sorted_with_a_warning(tmp_path):
    (w,) = warnings_of(tmp_path, [1_000, 3_000, 2_000, 4_000])
    assert "topic /robot: messages are out of time order in the file (clock topic /robot jumps back 1.0 µs at step 2); " \
           "sorted by time" in w


def test_every_step_at_one_timestamp_is_an_error(tmp_path):
    r = ingest([write_times(tmp_path / "rec" / "ep.mcap", [5_000] * 4)], tmp_path / "ds", MAPPING)
    assert "all 4 steps have the same time" in r.bad[0][1]


def test_a_dangling_symlink_in_a_source_folder_is_a_warning(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "success" / "ep_0.mcap", n=6)
    (tmp_path / "rec" / "success" / "ep_1.mcap").symlink_to(tmp_path / "gone.mcap")
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "warning:" in res.stderr and "ep_1.mcap: a symlink to" in res.stderr and "skipped" in res.stderr


@pytest.mark.parametrize("key", ["success_pattern", "failure_pattern"])
def test_an_invalid_label_regex_is_a_mapping_error(tmp_path, key):
    text = RIG_MAPPING.replace(f'{key} = "', f'{key} = "(')
    with pytest.raises(CarfError, match=f"labels. {key} .* is not a regular expression"):
        loads_mapping(text, "rig.toml")
    write_rig_mcap(tmp_path / "rec" / "success" / "ep_0.mcap", n=6)
    (tmp_path / "rig.toml").write_text(text)
    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", "--workers", "2", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "ds").exists()


@pytest.mark.parametrize("tau1, tau2", [(1.5, -0.1), (0.1, -1.5)])
def test_a_threshold_outside_the_range_of_g_is_refused(tau1, tau2):
    with pytest.raises(CarfError, match=r"outside \[-1, 1\]"):
        check_pair(tau1, tau2)
    with pytest.raises(CarfError, match=r"outside \[-1, 1\]"):
        task_thresholds({"t": 2}, tau1, tau2)
    check_pair(1.0, -1.0)  # the ends are usable


def test_a_field_that_no_file_has_is_one_mapping_error_not_a_line_per_file(tmp_path):
    for i in range(4):
        write_rig_mcap(tmp_path / "rec" / "success" / f"ep_{i}.mcap", ep=i, n=6)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING.replace('"/ee_pose.pose.position.z"', '"/ee_pose.pose.positon.z"'))
    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "rig.toml: the mapping fits none of the 4 files: field 'positon' not found" in " ".join(res.stderr.split())
    assert "bad:" not in res.stderr and not (tmp_path / "ds").exists()


def test_the_same_cause_in_many_files_is_one_line(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "success" / "ok.mcap", n=6)
    for i in range(3):  # three files with a NaN, one without: the files are at fault, not the mapping
        write_rig_mcap(tmp_path / "rec" / "success" / f"ep_{i}.mcap", ep=i, n=6, state_nan_at=2)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)
    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    bad = [ln for ln in res.stderr.splitlines() if ln.startswith("bad:")]
    assert len(bad) == 1 and "the same in 2 more file(s)" in " ".join(res.stderr.split()), res.stderr


def test_a_bad_index_in_a_field_path_is_a_mapping_error():
    with pytest.raises(CarfError, match=r"\[fields\] state: bad index \[x\]"):
        loads_mapping(RIG_MAPPING.replace('state  = "/carf/state.data"', 'state  = "/carf/state.data[x]"'), "rig.toml")
