"""ROS bags through rosbags: rosbag2 SQLite (.db3) and ROS 1 (.bag), written here by rosbags' own writers
(``rosbags.rosbag2.Writer``, ``rosbags.rosbag1.Writer``), read with the MCAP mapping syntax.

A .db3 recorded before ROS 2 Iron has no ``message_definitions`` table (schema version 3): made here from a
rosbags-written bag by dropping that table with sqlite3, which is what such a bag is (the rest of the schema is
the same)."""

from __future__ import annotations

import io
import os
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from doc_examples import doc_block, inspect_output
from mcap_fuzz import mutant_outcomes
from PIL import Image

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.mapping import loads_mapping, parse_mapping
from carf_data.ingest.sources import Unit, detect, inspect_paths
from carf_data.ingest.stage import ingest

pytest.importorskip("rosbags", reason="the formats extra (pip install -e '.[formats]')")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

T0 = 1_700_000_000_000_000_000
N = 24  # steps at 20 Hz
MAPPING = """
[source]
format = "rosbag"
{extra}
[clock]
topic = "/cmd"

[fields]
state = "/joint_states.position[0:6]"
action = "/cmd.data"
gripper = "/joint_states.position[6]"

[gripper]
open = 0.04
closed = 0.0

[cameras]
front = "/camera/image/compressed"
"""


def truth(ep: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N)[:, None]
    pos = np.sin(0.2 * t + np.arange(7) + ep)
    pos[:, 6] = np.where(np.arange(N) < N // 2, 0.04, 0.01)
    cmd = np.cos(0.1 * t + np.arange(4) - ep)
    cmd[:, 3] = np.where(np.arange(N) < N // 2 - 2, -1.0, 1.0)
    return pos, cmd


def _jpeg(i: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), 10 * i, np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()


def _messages(store, ep: int):
    """(topic, msgtype, time, message) of one episode: joint states and commands at 20 Hz, images at 10 Hz."""
    js, cmd_t = store.types["sensor_msgs/msg/JointState"], store.types["std_msgs/msg/Float64MultiArray"]
    hdr, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    layout = store.types["std_msgs/msg/MultiArrayLayout"]
    img = store.types["sensor_msgs/msg/CompressedImage"]
    pos, cmd = truth(ep)
    ros1 = "seq" in hdr.__dataclass_fields__

    def header(t: int):
        kw = {"seq": 0} if ros1 else {}
        return hdr(**kw, stamp=stamp(sec=t // 10**9, nanosec=t % 10**9), frame_id="base")

    out = []
    for i in range(N):
        t = T0 + i * 50_000_000
        out.append(("/joint_states", "sensor_msgs/msg/JointState", t + 2_000_000, js(
            header=header(t), name=[f"j{k}" for k in range(7)], position=pos[i], velocity=np.zeros(7),
            effort=np.zeros(7))))
        out.append(("/cmd", "std_msgs/msg/Float64MultiArray", t + 3_000_000,
                    cmd_t(layout=layout(dim=[], data_offset=0), data=cmd[i])))
        if i % 2 == 0:
            out.append(("/camera/image/compressed", "sensor_msgs/msg/CompressedImage", t + 4_000_000,
                        img(header=header(t), format="jpeg", data=np.frombuffer(_jpeg(i), np.uint8))))
    return out


def write_db3(folder: Path, ep: int) -> Path:
    """A rosbag2 bag folder (metadata.yaml + one .db3) written by rosbags' rosbag2 Writer; returns the .db3."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    folder.parent.mkdir(parents=True, exist_ok=True)
    with Writer2(folder, version=9) as w:
        conns = {}
        for topic, msgtype, t, msg in _messages(store, ep):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], t, store.serialize_cdr(msg, msgtype))
    (db3,) = folder.glob("*.db3")
    return db3


def write_bag(path: Path, ep: int) -> Path:
    """A ROS 1 bag written by rosbags' rosbag1 Writer."""
    store = get_typestore(Stores.ROS1_NOETIC)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer1(path) as w:
        conns = {}
        for topic, msgtype, t, msg in _messages(store, ep):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], t, store.serialize_ros1(msg, msgtype))
    return path


def strip_definitions(db3: Path) -> None:
    """Make a rosbag2 .db3 like one recorded before ROS 2 Iron: no message_definitions table, schema version 3."""
    con = sqlite3.connect(db3)
    con.execute("DROP TABLE message_definitions")
    con.execute("UPDATE schema SET schema_version = 3")
    con.commit()
    con.close()


def check_episode(ds: Dataset, eid: str, ep: int) -> None:
    steps = ds.read(S.STEPS)
    s = steps.filter(steps[S.EPISODE_ID] == eid).sort(S.STEP)
    pos, cmd = truth(ep)
    assert s.height == N
    np.testing.assert_allclose(np.asarray(s[S.STATE].to_list()), pos[:, :6], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s[S.ACTION].to_list()), cmd, atol=1e-6)
    np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), np.clip((pos[:, 6] - 0.04) / -0.04, 0, 1), atol=1e-6)
    np.testing.assert_array_equal(np.diff(s[S.TIMESTAMP_NS].to_numpy()), 50_000_000)
    fr = ds.read(S.frames_table("front"))
    fr = fr.filter(fr[S.EPISODE_ID] == eid).sort(S.STEP)
    assert fr[S.STEP].to_list() == list(range(0, N, 2))
    assert fr[S.IMAGE].to_list()[1] == _jpeg(2)


@pytest.fixture
def db3_tree(tmp_path) -> Path:
    rec = tmp_path / "rec"
    write_db3(rec / "success" / "ep_0000", 0)
    write_db3(rec / "failure" / "ep_0001", 1)
    return rec


def test_db3_bags_ingest_with_the_mcap_mapping_syntax(tmp_path, db3_tree):
    r = ingest([db3_tree], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and r.episodes_added == 2
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.EPISODE_ID].to_list() == ["failure/ep_0001", "success/ep_0000"]  # the bag folder, not the .db3
    assert ep[S.SUCCESS].to_list() == [False, True]  # the path rule
    check_episode(ds, "success/ep_0000", 0)
    check_episode(ds, "failure/ep_0001", 1)
    # Item 7 of issue 25: a file that cannot be checked says so, once per file.
    unchecked = [w for w in r.warnings if "cannot be checked for corruption" in w]
    assert len(unchecked) == 2 and all("rosbag2 SQLite .db3 carries no checksum" in w for w in unchecked)


def test_ros1_bag_ingests_like_the_db3(tmp_path):
    bag = write_bag(tmp_path / "rec" / "success" / "ep_0000.bag", 0)
    assert detect(bag) == "rosbag"
    r = ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.bad == [] and r.episodes_added == 1
    check_episode(Dataset.open(tmp_path / "ds"), "success/ep_0000", 0)
    assert any("ROS 1 .bag carries no checksum" in w for w in r.warnings)


def test_a_db3_without_definitions_needs_the_typestore(tmp_path, db3_tree):
    for db3 in db3_tree.rglob("*.db3"):
        strip_definitions(db3)
    r = ingest([db3_tree], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert r.episodes_added == 0 and len(r.bad) == 2
    assert "carries no message definitions" in r.bad[0][1] and 'typestore = "ros2_humble"' in r.bad[0][1]
    r = ingest([db3_tree], tmp_path / "ds", loads_mapping(MAPPING.format(extra='typestore = "ros2_humble"')))
    assert r.bad == [] and r.episodes_added == 2
    check_episode(Dataset.open(tmp_path / "ds"), "success/ep_0000", 0)


def test_a_typestore_that_is_not_one_is_refused_when_the_mapping_is_read():
    with pytest.raises(CarfError, match="typestore 'ros2_humbel' is not a rosbags typestore.*did you mean `ros2_humble`"):
        loads_mapping(MAPPING.format(extra='typestore = "ros2_humbel"'))


def test_a_missing_topic_lists_the_bags_topics(tmp_path, db3_tree):
    m = parse_mapping({"source": {"format": "rosbag"}, "fields": {"state": "/arm/state.position"}})
    with pytest.raises(CarfError, match=r"mapping fits none of the 2 files.*topics: /camera/image/compressed "
                                        r"\(sensor_msgs/msg/CompressedImage\), /cmd"):
        ingest([db3_tree], tmp_path / "ds", m)


def test_publish_time_is_refused(tmp_path, db3_tree):
    m = loads_mapping(MAPPING.format(extra="").replace('topic = "/cmd"', 'topic = "/cmd"\ntime = "publish_time"'))
    r = ingest([db3_tree], tmp_path / "ds", m)
    assert len(r.bad) == 2 and "a bag records one time per message" in r.bad[0][1]


def test_inspect_and_the_draft_mapping(tmp_path, db3_tree):
    files = sorted(db3_tree.rglob("*.db3"))
    found = inspect_paths(files)
    info = found["files"][0]
    assert info["format"] == "rosbag"
    topics = {t["topic"]: t for t in info["topics"]}
    assert topics["/cmd"]["messages"] == N and topics["/cmd"]["rate_hz"] == pytest.approx(20.0)
    assert topics["/camera/image/compressed"]["rate_hz"] == pytest.approx(10.0) and topics["/camera/image/compressed"]["image"]
    stats = {s["path"]: s for s in topics["/joint_states"]["stats"]}
    assert stats["/joint_states.position"]["len"] == [7, 7]
    text = draft_mapping(found["files"], found["varying"])
    assert 'format = "rosbag"' in text and 'topic = "/cmd"' in text and "typestore" not in text
    m = loads_mapping(text)  # the unedited draft ingests both bags
    r = ingest([db3_tree], tmp_path / "ds", m)
    assert r.bad == [] and r.episodes_added == 2


def test_the_draft_of_a_db3_without_definitions_names_a_typestore(db3_tree):
    db3 = next(db3_tree.rglob("*.db3"))
    strip_definitions(db3)
    found = inspect_paths([db3])
    assert "no message definitions" in found["files"][0]["notes"]["typestore"]
    text = draft_mapping(found["files"], found["varying"])
    assert 'typestore = "ros2_humble"  # CHECK' in text
    assert loads_mapping(text).source.typestore == "ros2_humble"


def test_the_cli_inspects_a_bag(tmp_path):
    bag = write_bag(tmp_path / "ep.bag", 0)
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "inspect", str(bag)], capture_output=True, text=True,
                         timeout=180, env={**os.environ, "COLUMNS": "200"})
    assert res.returncode == 0, res.stderr
    assert "/joint_states" in res.stdout and "sensor_msgs/msg/JointState" in res.stdout


@pytest.mark.parametrize("kind", ["db3", "bag"])
def test_a_truncated_bag_is_named_and_the_others_land(tmp_path, kind):
    rec = tmp_path / "rec"
    if kind == "db3":
        _good, bad = write_db3(rec / "success" / "a", 0), write_db3(rec / "success" / "b", 1)
    else:
        _good, bad = write_bag(rec / "success" / "a.bag", 0), write_bag(rec / "success" / "b.bag", 1)
    bad.write_bytes(bad.read_bytes()[: len(bad.read_bytes()) // 2])
    r = ingest([rec], tmp_path / "ds", loads_mapping(MAPPING.format(extra="")))
    assert [p for p, _ in r.bad] == [str(bad)] and r.episodes_added == 1
    assert "Traceback" not in r.bad[0][1]


def test_a_missing_rosbags_names_the_extra(tmp_path, db3_tree, monkeypatch):
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # as if the package were not installed
    r = ingest([db3_tree], tmp_path / "ds", parse_mapping({"source": {"format": "rosbag"},
                                                            "fields": {"state": "/cmd.data"}}))
    assert len(r.bad) == 2 and "needs the `rosbags` package" in r.bad[0][1] and "carf[formats]" in r.bad[0][1]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("kind, mutants", [("db3", 60), ("bag", 80)])
def test_fuzzed_bags_read_or_are_refused_never_crash(tmp_path, kind, mutants):
    """Byte-level mutants (tests/mcap_fuzz.py's operations, fixed seed), read below ingest's catch-all: each is
    refused with carf's own error or reads to some tables; none escapes as another exception. Neither format has a
    checksum, so a mutant that reads to other tables is the unprotected case the warning names, not a defect."""
    src = write_db3(tmp_path / "orig" / "ep", 0) if kind == "db3" else write_bag(tmp_path / "orig" / "ep.bag", 0)
    m = loads_mapping(MAPPING.format(extra=""))
    work = tmp_path / "mut"
    work.mkdir()
    target = work / src.name  # the file alone (a .db3 without its folder), for the original and every mutant
    outcomes = mutant_outcomes(target, src.read_bytes(), Unit(target, work, "rosbag"), m, mutants, label=kind)
    assert outcomes["refused"] > 0 and sum(outcomes.values()) == mutants, outcomes


def test_inspect_goes_on_past_a_topic_that_does_not_decode(tmp_path):
    store = get_typestore(Stores.ROS2_HUMBLE)
    with Writer2(tmp_path / "bag", version=9) as w:
        good = w.add_connection("/cmd", "std_msgs/msg/Float64MultiArray", typestore=store)
        bad = w.add_connection("/rosout", "rcl_interfaces/msg/Log", typestore=store)
        for i in range(3):
            _t, msgtype, t, msg = [m for m in _messages(store, 0) if m[0] == "/cmd"][i]
            w.write(good, t, store.serialize_cdr(msg, msgtype))
            w.write(bad, t, b"\x00\x01\x00\x00garbage")  # what rosbags cannot decode as a Log
    (db3,) = (tmp_path / "bag").glob("*.db3")
    topics = {t["topic"]: t for t in inspect_paths([db3])["files"][0]["topics"]}
    assert topics["/rosout"]["note"].startswith("its messages do not decode") and topics["/rosout"]["messages"] == 3
    assert topics["/cmd"]["stats"] and topics["/cmd"]["rate_hz"] == pytest.approx(20.0)


def test_the_docs_db3_example_is_what_the_commands_write(tmp_path):
    """docs/mapping.md's `.db3` example: the inspect output and the draft are what the commands give on the
    test's bag (definitions stripped), and the unedited draft ingests it with the gripper its signal found."""
    db3 = write_db3(tmp_path / "rec_humble" / "ep_0000", 0)
    strip_definitions(db3)
    assert doc_block("db3-inspect") == inspect_output(tmp_path, "rec_humble/ep_0000/ep_0000.db3")
    found = inspect_paths([db3])
    written = draft_mapping(found["files"], found["varying"])
    assert written.split("\n\n", 1)[1] == doc_block("db3-draft")
    r = ingest([tmp_path / "rec_humble"], tmp_path / "ds", loads_mapping(written))
    assert r.bad == [] and r.episodes_added == 1
    s = Dataset.open(tmp_path / "ds").read(S.STEPS).sort(S.STEP)
    pos, _cmd = truth(0)
    np.testing.assert_allclose(np.asarray(s[S.STATE].to_list()), pos, atol=1e-6)  # the vector stays whole
    np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), np.clip((pos[:, 6] - 0.04) / (0.01 - 0.04), 0, 1), atol=1e-6)


def test_the_docs_bag_example_is_what_the_commands_write(tmp_path):
    """The ROS 1 `.bag` example: its inspect output, and its draft is the `.db3` one without the typestore line."""
    write_bag(tmp_path / "rec1" / "success" / "ep_0000.bag", 0)
    write_bag(tmp_path / "rec1" / "failure" / "ep_0001.bag", 1)
    assert doc_block("bag-inspect") == inspect_output(tmp_path, "rec1/success/ep_0000.bag")
    found = inspect_paths(sorted((tmp_path / "rec1").rglob("*.bag")))
    written = draft_mapping(found["files"], found["varying"])
    want = re.sub(r"typestore = .*\n", "", doc_block("db3-draft")).replace('task = "rec_humble"', 'task = "rec1"')
    assert written.split("\n\n", 1)[1] == want
    r = ingest([tmp_path / "rec1"], tmp_path / "ds", loads_mapping(written))
    assert r.bad == [] and r.episodes_added == 2
    eps = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert eps[S.SUCCESS].to_list() == [False, True]  # failure/ep_0001, success/ep_0000
