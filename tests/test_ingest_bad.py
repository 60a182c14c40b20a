"""Bad input: each mistake a user can make gives a CarfError naming the file, the episode and the fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import load_mapping, loads_mapping
from carf_data.ingest.sources import inspect_path
from carf_data.ingest.stage import ingest


def rig(**replace: str):
    text = RIG_MAPPING
    for a, b in replace.items():
        text = text.replace(a, b)
    return loads_mapping(text, "rig.toml")


def only_bad(report) -> str:
    (_path, cause), = report.bad
    return cause


def carf(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "carf_cli.app", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_corrupt_and_truncated_files_among_good_ones(tmp_path):
    rec = tmp_path / "rec"
    for i in range(2):
        write_rig_mcap(rec / "success" / f"good_{i}.mcap", ep=i, n=10)
    data = write_rig_mcap(rec / "success" / "cut.mcap", n=10).read_bytes()
    (rec / "success" / "cut.mcap").write_bytes(data[: len(data) // 2])  # truncated mid-recording
    (rec / "success" / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00garbage" * 40)
    (tmp_path / "rig.toml").write_text(RIG_MAPPING)

    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    assert "cut.mcap" in res.stderr and "junk.mcap" in res.stderr and "Traceback" not in res.stderr
    assert "truncated or corrupt" in res.stderr or "no summary" in res.stderr
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES)
    assert sorted(ep[S.EPISODE_ID].to_list()) == ["success/good_0", "success/good_1"]  # the good ones landed

    skip = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", "--skip-bad", cwd=tmp_path)
    assert skip.returncode == 0 and "cut.mcap" in skip.stderr  # still reported, but not fatal


def test_missing_topic_lists_the_topics_the_file_has(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=6, skip_topics=("/ee_pose",))
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", rig()))
    assert "episode ep" in cause and "mapped topic /ee_pose" in cause
    assert "/carf/state (std_msgs/msg/Float32MultiArray)" in cause and "/gripper/joint_states" in cause


def test_missing_field_lists_the_fields_there_are(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=6)
    m = rig(**{'"/ee_pose.pose.position.z"': '"/ee_pose.pose.positon.z"'})
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", m))
    assert "field 'positon' not found in /ee_pose.pose" in cause and "fields there: position, orientation" in cause


def test_index_out_of_range(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=6)
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", rig(**{"position[0]": "position[3]"})))
    assert "index [3] out of range for /gripper/joint_states.position (length 1)" in cause


def test_gripper_that_is_a_vector(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=6)
    m = rig(**{'gripper = "/gripper/joint_states.position[0]"': 'gripper = "/carf/state.data[0:2]"'})
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", m))
    assert "episode ep: gripper '/carf/state.data[0:2]' is a vector of 2, not one value (index one element" in cause


def test_nan_in_a_vector(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=8, state_nan_at=5)
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", rig()))
    assert "state has nan at step 5 (dimension 1)" in cause and "episode ep" in cause


def test_vector_length_changes_within_episode(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=8, state_len_change_at=4)
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", rig()))
    assert "'/carf/state.data' changes length within the episode: 10 at message 0, 9 at message 4" in cause


def test_empty_episode(tmp_path):
    from test_mcap_ingest import _drop_after

    _drop_after(write_rig_mcap(tmp_path / "full" / "ep.mcap", n=6), tmp_path / "rec" / "ep.mcap", "/carf/state", 0)
    cause = only_bad(ingest([tmp_path / "rec"], tmp_path / "ds", rig()))
    assert "empty episode: clock topic /carf/state has no messages" in cause


def test_unknown_format(tmp_path):
    (tmp_path / "notes.rec").write_bytes(b"ROSBAG")  # .bag is read since issue 25
    m = rig(**{'format = "mcap"': ""})
    with pytest.raises(CarfError, match=r"notes.rec: unknown format \(carf reads .mcap, .hdf5/.h5, .bag/.db3, "
                                        r".zarr/.zarr.zip and LeRobot"):
        ingest([tmp_path / "notes.rec"], tmp_path / "ds", m)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CarfError, match="no recordings found"):
        ingest([tmp_path / "empty"], tmp_path / "ds", m)


@pytest.mark.parametrize("text, message", [
    ('[feilds]\nstate = "/a.b"\n', r"unknown key `feilds` in the mapping; valid keys: source, clock, fields.*did you mean `fields`"),
    ('[fields]\nstate = "/a.b"\naction = "/a.c"\ngriper = "/g.x"\n',
     r"unknown key `griper` in \[fields\]; valid keys: state, action, gripper, ee_pos.*did you mean `gripper`"),
    ('[fields]\nstate = "/a.b"\naction = "/a.c"\n[clock]\nmax_stalenes_ms = 5\n', r"unknown key `max_stalenes_ms` in \[clock\]"),
    ('[fields]\nstate = "/a.b"\naction = "/a.c"\n[labels]\nsuccess = ["metdata"]\n', r"unknown key `metdata` in \[labels\] success"),
    ('[fields]\naction = "/a.b"\n', r"\[fields\] state is missing"),
    ('[fields]\nstate = "/a.b"\naction = "/a.c"\n[gripper]\nopen = "wide"\n', r"\[gripper\] open must be a number"),
    ('[fields]\nstate = "a"\n[labels]\nsuccess = 5\n', r"\[labels\] success must be a label source or a list of them, got 5"),
    ('[source]\nfps = 0\n[fields]\nstate = "a"\n', r"\[source\] fps must be positive, got 0"),
    ('[fields\nstate = 1', r"not valid TOML"),
])
def test_mapping_typos(tmp_path, text, message):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    with pytest.raises(CarfError, match=message) as e:
        load_mapping(p)
    assert str(p) in str(e.value)


def test_cli_prints_one_line_for_a_mapping_typo(tmp_path):
    (tmp_path / "rig.toml").write_text(RIG_MAPPING.replace("[cameras]", "[camera]"))
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=4)
    res = carf("ingest", "rec", "--out", "ds", "--mapping", "rig.toml", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "unknown key `camera` in the mapping" in res.stderr and "did you mean `cameras`?" in res.stderr
    assert not (tmp_path / "ds").exists()


def test_output_that_is_a_file(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=4)
    (tmp_path / "ds").write_text("not a folder")
    with pytest.raises(CarfError, match=r"ds: the output is a file, not a dataset folder \(pass --out a folder"):
        ingest([tmp_path / "rec"], tmp_path / "ds", rig())


def test_inspect_of_a_folder_of_recordings_says_to_pick_one(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=4)
    with pytest.raises(CarfError, match=r"rec: a folder that is not a LeRobot dataset or a Zarr store \(give one recording "
                                        r"in it"):
        inspect_path(tmp_path / "rec")
