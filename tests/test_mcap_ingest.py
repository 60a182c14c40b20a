"""`carf ingest` on real MCAP files (mcap_ros2 / mcap / mcap_protobuf writers), values read back and compared."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from ingest_fixtures import (
    RIG_MAPPING,
    T0,
    action_of,
    ee_of,
    gripper_of,
    jpeg,
    state_of,
    write_json_mcap,
    write_protobuf_mcap,
    write_rig_mcap,
)

from carf_data.core import schema as S
from carf_data.core.store import Dataset, file_sha256
from carf_data.ingest.mapping import load_mapping, loads_mapping, parse_mapping
from carf_data.ingest.stage import ingest

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "mcap"


def rig(tmp_path: Path) -> Path:
    p = tmp_path / "rig.toml"
    p.write_text(RIG_MAPPING)
    return p


def _list(col) -> np.ndarray:
    return np.asarray(col.to_list(), np.float32)


def test_rig_recordings_round_trip(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", ep=0, n=24,
                   metadata={"task": "lift", "success": "true", "failure_mode": "", "failure_step": ""})
    write_rig_mcap(rec / "failure" / "ep_0001.mcap", ep=1, n=21,
                   metadata={"task": "lift", "success": "false", "failure_mode": "slip", "failure_step": "12"})
    report = ingest([rec], tmp_path / "ds", load_mapping(rig(tmp_path)))
    assert report.bad == [] and len(report.ingested) == 2 and report.unlabeled == []
    ds = Dataset.open(tmp_path / "ds")

    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.EPISODE_ID].to_list() == ["failure/ep_0001", "success/ep_0000"]
    assert ep[S.SUCCESS].to_list() == [False, True]
    assert ep[S.TASK].to_list() == ["lift", "lift"]
    assert ep[S.FAILURE_MODE].to_list() == ["slip", None]
    assert ep[S.FAILURE_STEP].to_list() == [12, None]
    assert ep[S.NUM_STEPS].to_list() == [21, 24]
    assert ep[S.CAMERAS].to_list() == [["front"], ["front"]]
    assert ep[S.NUM_SUBTASKS].null_count() == 2
    assert ep[S.FPS].to_list() == pytest.approx([30.0, 30.0], rel=1e-3)
    assert ep[S.SOURCE_SHA256][1] == file_sha256(rec / "success" / "ep_0000.mcap")

    st = ds.read(S.STEPS).filter(ds.read(S.STEPS)[S.EPISODE_ID] == "success/ep_0000").sort(S.STEP)
    assert st[S.STEP].to_list() == list(range(24))
    np.testing.assert_array_equal(_list(st[S.STATE]), state_of(0, 24, 10))
    np.testing.assert_array_equal(_list(st[S.ACTION]), action_of(0, 24, 7))
    # Gripper and pose come 1 ms after each state: as-of, step i sees message i-1 (step 0 the first one,
    # which lands within the staleness limit). Gripper 0.04 m open .. 0 m closed -> 0 open .. 1 closed.
    asof = np.r_[0, np.arange(23)]
    np.testing.assert_allclose(st[S.GRIPPER].to_numpy(), np.clip((gripper_of(24)[asof] - 0.04) / -0.04, 0, 1),
                               atol=1e-6)
    np.testing.assert_allclose(_list(st[S.EE_POS]), ee_of(0, 24)[asof], atol=1e-6)
    assert st[S.TIMESTAMP_NS][3] == T0 + 3 * int(1e9 / 30)

    fr = ds.read(S.frames_table("front"))
    fr = fr.filter(fr[S.EPISODE_ID] == "success/ep_0000").sort(S.STEP)
    assert fr[S.STEP].to_list() == list(range(0, 24, 3))  # frame at t+2 ms belongs to the step at t
    assert fr[S.MEDIA_TYPE].unique().to_list() == ["image/jpeg"]
    assert fr[S.IMAGE].to_list() == [jpeg(i) for i in range(0, 24, 3)]  # kept encoded, byte for byte

    cfg = ds.stage("ingest")["config"]
    assert cfg["gripper"] == {"open": 0.04, "closed": 0.0, "action_index": -1, "action_open": -1.0,
                              "action_closed": 1.0}
    src = ds.manifest["sources"][str((rec / "success" / "ep_0000.mcap").resolve())]
    assert src["episodes"] == ["success/ep_0000"] and src["sha256"] == file_sha256(rec / "success" / "ep_0000.mcap")


def test_reingest_changes_nothing_and_adds_only_new_files(tmp_path):
    rec = tmp_path / "rec"
    for i in range(2):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=10)
    m = load_mapping(rig(tmp_path))
    ingest([rec], tmp_path / "ds", m)
    manifest = (tmp_path / "ds" / "carf.json").read_bytes()
    parts = sorted(p.name for p in (tmp_path / "ds").rglob("*.parquet"))

    again = ingest([rec], tmp_path / "ds", m)
    assert again.ingested == [] and again.unchanged == 2 and not again.changed
    assert (tmp_path / "ds" / "carf.json").read_bytes() == manifest
    assert sorted(p.name for p in (tmp_path / "ds").rglob("*.parquet")) == parts

    write_rig_mcap(rec / "failure" / "ep_0002.mcap", ep=2, n=10)
    third = ingest([rec], tmp_path / "ds", m)
    assert [Path(p).name for p in third.ingested] == ["ep_0002.mcap"] and third.unchanged == 2
    ds = Dataset.open(tmp_path / "ds")
    assert sorted(ds.read(S.EPISODES)[S.EPISODE_ID].to_list()) == ["failure/ep_0002", "success/ep_0000",
                                                                   "success/ep_0001"]
    assert set(parts) <= {p.name for p in (tmp_path / "ds").rglob("*.parquet")}  # old parts untouched
    assert ds.read(S.EPISODES).filter(ds.read(S.EPISODES)[S.EPISODE_ID] == "failure/ep_0002")[S.SUCCESS].to_list() \
        == [False]  # from the path pattern (no metadata record)


def test_changed_file_is_reingested_in_place(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", ep=0, n=10)
    m = load_mapping(rig(tmp_path))
    ingest([rec], tmp_path / "ds", m)
    write_rig_mcap(rec / "success" / "ep_0000.mcap", ep=5, n=14)  # re-recorded
    r = ingest([rec], tmp_path / "ds", m)
    assert len(r.ingested) == 1
    st = Dataset.open(tmp_path / "ds").read(S.STEPS)
    assert st.height == 14 and st[S.EPISODE_ID].unique().to_list() == ["success/ep_0000"]
    np.testing.assert_array_equal(_list(st.sort(S.STEP)[S.STATE]), state_of(5, 14, 10))
    assert len(list((tmp_path / "ds" / S.STEPS).glob("*.parquet"))) == 1  # the replaced part was swept


def test_raw_image_is_encoded_to_jpeg(tmp_path):
    from PIL import Image

    write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=9, raw_camera=True, image_size=8)
    text = RIG_MAPPING.replace('front = "/camera/front/image/compressed"', 'front = "/camera/front/image"')
    ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(text))
    fr = Dataset.open(tmp_path / "ds").read(S.frames_table("front")).sort(S.STEP)
    assert fr[S.STEP].to_list() == [0, 3, 6]
    img = np.asarray(Image.open(io.BytesIO(fr[S.IMAGE][1])))
    assert img.shape == (8, 8, 3)
    assert abs(int(img[..., 0].mean()) - 10) <= 3 and abs(int(img[..., 1].mean()) - 7) <= 3  # rgb8 kept as RGB


def test_unlabeled_episode_is_null_and_reported(tmp_path):
    write_rig_mcap(tmp_path / "rec" / "runs" / "ep_0000.mcap", n=8)
    r = ingest([tmp_path / "rec"], tmp_path / "ds", load_mapping(rig(tmp_path)))
    assert r.unlabeled == ["runs/ep_0000"]
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.SUCCESS].to_list() == [None]


def test_csv_sidecar_labels(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "runs" / "a.mcap", n=8)
    write_rig_mcap(rec / "runs" / "b.mcap", n=8)
    (rec / "labels.csv").write_text("file,success\nruns/a.mcap,true\nruns/b.mcap,false\n")
    text = RIG_MAPPING.replace('success = ["metadata", "path"]', 'success = ["metadata", "csv", "path"]')
    ingest([rec], tmp_path / "ds", loads_mapping(text))
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.SUCCESS].to_list() == [True, False]

    # An edited CSV relabels the files it names, though the recordings themselves did not change.
    (rec / "labels.csv").write_text("file,success\nruns/a.mcap,false\nruns/b.mcap,false\n")
    r = ingest([rec], tmp_path / "ds", loads_mapping(text))
    assert r.changed and len(r.ingested) == 2
    ep = Dataset.open(tmp_path / "ds").read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.SUCCESS].to_list() == [False, False]
    assert not ingest([rec], tmp_path / "ds", loads_mapping(text)).changed


def test_json_channels(tmp_path):
    write_json_mcap(tmp_path / "rec" / "success" / "j.mcap", n=12, dim=4)
    m = parse_mapping({"fields": {"state": "/robot.joints", "action": ["/robot.cmd.values[0:3]", "/robot.grip"],
                                  "gripper": "/robot.grip"}, "source": {"task": "wipe"}})
    ingest([tmp_path / "rec"], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    st = ds.read(S.STEPS).sort(S.STEP)
    np.testing.assert_array_equal(_list(st[S.STATE]), state_of(0, 12, 4))
    want = np.concatenate([action_of(0, 12, 4)[:, 0:3], (np.arange(12) / 12)[:, None]], 1).astype(np.float32)
    np.testing.assert_allclose(_list(st[S.ACTION]), want, atol=1e-6)
    np.testing.assert_allclose(st[S.GRIPPER].to_numpy(), np.arange(12) / 12, atol=1e-6)  # default 0..1 convention
    assert st[S.EE_POS].null_count() == 12
    ep = ds.read(S.EPISODES)
    assert ep[S.TASK].to_list() == ["wipe"] and ep[S.SUCCESS].to_list() == [True]
    assert ep[S.FPS][0] == pytest.approx(20.0)


def test_protobuf_channels_and_foxglove_compressed_image(tmp_path):
    write_protobuf_mcap(tmp_path / "rec" / "p.mcap", n=12, dim=4)
    m = parse_mapping({"fields": {"state": "/robot.joints", "action": "/robot.cmd",
                                  "ee_pos": ["/robot.ee.x", "/robot.ee.y", "/robot.ee.z"]},
                       "cameras": {"top": "/cam"}})
    ingest([tmp_path / "rec"], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    st = ds.read(S.STEPS).sort(S.STEP)
    np.testing.assert_array_equal(_list(st[S.STATE]), state_of(0, 12, 4))
    np.testing.assert_array_equal(_list(st[S.ACTION]), action_of(0, 12, 4))
    np.testing.assert_allclose(_list(st[S.EE_POS]), ee_of(0, 12), atol=1e-6)
    assert st[S.GRIPPER].null_count() == 12
    fr = ds.read(S.frames_table("top")).sort(S.STEP)
    assert fr[S.STEP].to_list() == list(range(0, 12, 2)) and fr[S.IMAGE].to_list() == [jpeg(i) for i in range(0, 12, 2)]


def test_staleness_beyond_limit_is_an_error(tmp_path):
    # ee_pose stops after step 5: at 30 Hz, step 12 is 233 ms past the last pose (> 200 ms).
    p = write_rig_mcap(tmp_path / "rec" / "ep.mcap", n=20)
    short = tmp_path / "rec2" / "ep.mcap"
    _drop_after(p, short, "/ee_pose", keep=6)
    r = ingest([short.parent], tmp_path / "ds", load_mapping(rig(tmp_path)))
    (path, cause), = r.bad
    assert path == str(short.resolve()) and "episode ep" in cause
    assert "topic /ee_pose has no message within 200 ms of step 12 (the latest message is 2" in cause


def _drop_after(src: Path, dst: Path, topic: str, keep: int, publish_shift_ns: int = 0) -> None:
    """Copy an MCAP keeping only the first ``keep`` messages of ``topic`` (real reader -> real writer),
    optionally with every publish_time moved by ``publish_shift_ns``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        s = r.get_summary()
        w = Writer(g)
        w.start(profile="ros2", library="carf-tests")
        sids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in s.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id]) for cid, c in s.channels.items()}
        seen = 0
        for _sc, ch, msg in r.iter_messages(log_time_order=True):
            if ch.topic == topic:
                seen += 1
                if seen > keep:
                    continue
            w.add_message(cids[ch.id], msg.log_time, msg.data, msg.publish_time + publish_shift_ns)
        w.finish()


@pytest.mark.skipif(not (FIXTURES / "cdr_test_0.mcap").is_file(), reason="shared fixtures absent")
def test_fixture_cdr_test_0_gives_four_steps_of_3d_state(tmp_path):
    m = parse_mapping({"fields": {"state": "/array_topic.float64_values", "action": "/array_topic.float32_values"}})
    r = ingest([FIXTURES / "cdr_test_0.mcap"], tmp_path / "ds", m)
    assert r.bad == []
    st = Dataset.open(tmp_path / "ds").read(S.STEPS)
    assert st.height == 4 and st[S.STATE].list.len().to_list() == [3, 3, 3, 3]
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.EPISODE_ID].to_list() == ["cdr_test_0"]
    # state alone is enough (the clock is its topic); steps.action is then an empty vector.
    only_state = parse_mapping({"fields": {"state": "/array_topic.float64_values"}})
    r = ingest([FIXTURES / "cdr_test_0.mcap"], tmp_path / "ds2", only_state)
    st = Dataset.open(tmp_path / "ds2").read(S.STEPS)
    assert r.bad == [] and st.height == 4 and st[S.STATE].list.len().to_list() == [3] * 4
    assert st[S.ACTION].list.len().to_list() == [0] * 4
    np.testing.assert_array_equal(_list(st[S.STATE]), np.zeros((4, 3)))  # the fixture's float64_values


@pytest.mark.skipif(not (FIXTURES / "talker.mcap").is_file(), reason="shared fixtures absent")
def test_fixture_talker_with_robot_mapping_lists_its_topics(tmp_path):
    r = ingest([FIXTURES / "talker.mcap"], tmp_path / "ds", load_mapping(rig(tmp_path)))
    (path, cause), = r.bad
    assert path.endswith("talker.mcap")
    assert "mapped topic /carf/state" in cause and "is not in the file" in cause
    for t in ("/rosout (rcl_interfaces/msg/Log)", "/parameter_events", "/topic (std_msgs/msg/String)"):
        assert t in cause


def test_mapping_change_rereads_and_downstream_goes_stale_only_on_change(tmp_path):
    rec = tmp_path / "rec"
    for i in range(2):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=8)
    m = load_mapping(rig(tmp_path))
    ingest([rec], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    ds.record_stage("label", {}, "fp")  # a downstream stage that is current
    assert not ingest([rec], tmp_path / "ds", m).changed
    assert Dataset.open(tmp_path / "ds").stage("label")["status"] == "current"

    text = RIG_MAPPING.replace('ee_pos = ["/ee_pose.pose.position.x", "/ee_pose.pose.position.y", "/ee_pose.pose.position.z"]', "")
    r = ingest([rec], tmp_path / "ds", loads_mapping(text))
    assert len(r.ingested) == 2 and r.unchanged == 0
    ds = Dataset.open(tmp_path / "ds")
    assert ds.read(S.STEPS)[S.EE_POS].null_count() == 16
    assert ds.stage("label")["status"] == "stale"
    assert ds.stage("ingest")["config"]["mapping"]["fields"]["ee_pos"] is None


def test_mapping_that_changes_dimensions_rereads_every_file(tmp_path):
    rec = tmp_path / "rec"
    for i in range(3):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=8)
    ingest([rec], tmp_path / "ds", load_mapping(rig(tmp_path)))
    # The new mapping's state is 4-D: the re-read files are not held to the old mapping's 10 dimensions.
    text = RIG_MAPPING.replace('state  = "/carf/state.data"', 'state  = "/carf/state.data[0:4]"')
    r = ingest([rec], tmp_path / "ds", loads_mapping(text))
    assert r.bad == [] and len(r.ingested) == 3
    st = Dataset.open(tmp_path / "ds").read(S.STEPS).sort(S.EPISODE_ID, S.STEP)
    assert st[S.STATE].list.len().unique().to_list() == [4]
    np.testing.assert_array_equal(_list(st[S.STATE])[:8], state_of(0, 8, 10)[:, :4])


def test_file_with_other_dimensions_than_the_dataset_is_bad(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0000.mcap", ep=0, n=8)
    m = load_mapping(rig(tmp_path))
    ingest([rec], tmp_path / "ds", m)
    write_rig_mcap(rec / "success" / "ep_0001.mcap", ep=1, n=8, state_dim=9)
    r = ingest([rec], tmp_path / "ds", m)
    (path, cause), = r.bad
    assert path.endswith("ep_0001.mcap") and "state/action have 9/7 dimensions but the dataset has 10/7" in cause
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.EPISODE_ID].to_list() == ["success/ep_0000"]


def test_out_of_order_file_and_json_foxglove_images(tmp_path):
    # Messages written newest first in one chunk: steps still come out in time order.
    write_json_mcap(tmp_path / "rec" / "j.mcap", n=10, dim=3, reverse=True, camera=True)
    m = parse_mapping({"fields": {"state": "/robot.joints", "action": "/robot.cmd.values"}, "cameras": {"cam": "/cam"}})
    ingest([tmp_path / "rec"], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    st = ds.read(S.STEPS).sort(S.STEP)
    assert st[S.TIMESTAMP_NS].to_list() == [T0 + i * 50_000_000 for i in range(10)]
    np.testing.assert_array_equal(_list(st[S.STATE]), state_of(0, 10, 3))
    fr = ds.read(S.frames_table("cam")).sort(S.TIMESTAMP_NS)
    assert fr[S.STEP].to_list() == [0, 2, 4, 6, 8]
    assert fr[S.IMAGE].to_list() == [jpeg(i) for i in range(0, 10, 2)]  # base64 in JSON -> the JPEG bytes


def test_publish_time_clock(tmp_path):
    src = write_rig_mcap(tmp_path / "src" / "ep.mcap", n=6)
    _drop_after(src, tmp_path / "rec" / "ep.mcap", "/none", 0, publish_shift_ns=-7_000_000)
    text = RIG_MAPPING.replace("max_staleness_ms = 200", 'max_staleness_ms = 200\ntime = "publish_time"')
    ingest([tmp_path / "rec"], tmp_path / "ds", loads_mapping(text))
    ds = Dataset.open(tmp_path / "ds")
    assert ds.read(S.STEPS).sort(S.STEP)[S.TIMESTAMP_NS].to_list() == [T0 - 7_000_000 + i * int(1e9 / 30)
                                                                       for i in range(6)]
    assert ds.stage("ingest")["config"]["mapping"]["clock"]["time"] == "publish_time"


def test_prune_drops_recordings_no_longer_there(tmp_path):
    from carf_data.ingest.stage import IngestConfig

    rec = tmp_path / "rec"
    for i in range(3):
        write_rig_mcap(rec / "success" / f"ep_{i:04d}.mcap", ep=i, n=6)
    m = load_mapping(rig(tmp_path))
    ingest([rec], tmp_path / "ds", m)
    (rec / "success" / "ep_0001.mcap").unlink()
    assert not ingest([rec], tmp_path / "ds", m).changed  # without --prune, episodes stay
    r = ingest([rec], tmp_path / "ds", m, IngestConfig(prune=True))
    assert r.changed and [p.rsplit("/", 1)[-1] for p in r.removed] == ["ep_0001.mcap"]
    ds = Dataset.open(tmp_path / "ds")
    assert sorted(ds.read(S.EPISODES)[S.EPISODE_ID].to_list()) == ["success/ep_0000", "success/ep_0002"]
    assert ds.read(S.STEPS)[S.EPISODE_ID].unique().sort().to_list() == ["success/ep_0000", "success/ep_0002"]
    assert len(list((tmp_path / "ds" / S.STEPS).glob("*.parquet"))) == 2
