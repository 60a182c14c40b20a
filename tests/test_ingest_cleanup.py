"""A failed ingest leaves nothing behind, and one file that makes a reader library raise is reported like any
bad file while the others land."""

from __future__ import annotations

from pathlib import Path

import pytest
from ingest_fixtures import RIG_MAPPING, write_rig_mcap

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.stage import IngestConfig, ingest


def rig():
    return loads_mapping(RIG_MAPPING, "rig.toml")


def files_on_disk(ds: Path) -> dict[str, set[str]]:
    """Every file under each table folder, by table name."""
    out: dict[str, set[str]] = {}
    for folder in [ds / S.EPISODES, ds / S.STEPS, *sorted((ds / S.FRAMES).glob("*"))]:
        if folder.is_dir():
            out[folder.relative_to(ds).as_posix()] = {p.name for p in folder.iterdir()}
    return out


def assert_only_listed_parts(ds_path: Path) -> None:
    ds = Dataset.open(ds_path)
    listed = {t: {f"{p}.parquet" for p in ds.parts(t)} for t in ds.tables()}
    for table, names in files_on_disk(ds_path).items():
        assert names == listed.get(table, set()), table


def write_unknown_channel_mcap(path: Path, n: int = 8) -> Path:
    """The rig's topics (JSON-encoded, with mcap's writer), plus one message on a channel the file never declares:
    the reader raises KeyError on it."""
    import base64
    import json

    from ingest_fixtures import jpeg
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="carf-tests")
        ch = {}
        for topic, schema in [("/carf/state", "state"), ("/carf/action", "action"), ("/gripper/joint_states", "js"),
                              ("/ee_pose", "pose"), ("/camera/front/image/compressed", "sensor_msgs/CompressedImage")]:
            ch[topic] = w.register_channel(topic, "json", w.register_schema(schema, "jsonschema", b"{}"))
        for i in range(n):
            t = 1_000_000_000 + i * 33_000_000
            msgs = {"/carf/state": {"data": [0.1 * i] * 10}, "/carf/action": {"data": [0.0] * 7},
                    "/gripper/joint_states": {"position": [0.04]},
                    "/ee_pose": {"pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.1 * i}}},
                    "/camera/front/image/compressed": {"format": "jpeg", "data": base64.b64encode(jpeg(i)).decode()}}
            for topic, msg in msgs.items():
                w.add_message(ch[topic], log_time=t, publish_time=t, data=json.dumps(msg).encode())
        w.add_message(99, log_time=t, publish_time=t, data=b"{}")
        w.finish()
    return path


@pytest.mark.parametrize("workers", [1, 2])
def test_a_file_the_reader_chokes_on_is_reported_and_the_others_land(tmp_path, workers):
    rec = tmp_path / "rec"
    for i in range(3):
        write_rig_mcap(rec / "success" / f"ep_{i}.mcap", ep=i, n=8)
    write_unknown_channel_mcap(rec / "success" / "odd.mcap")
    r = ingest([rec], tmp_path / "ds", rig(), IngestConfig(workers=workers))
    assert [Path(p).name for p, _ in r.bad] == ["odd.mcap"]
    assert "odd.mcap" in r.bad[0][1] and "KeyError" in r.bad[0][1]
    assert len(r.ingested) == 3
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES).height == 3


def test_a_dimension_mismatch_leaves_no_unlisted_parts(tmp_path):
    rec = tmp_path / "rec"
    write_rig_mcap(rec / "success" / "ep_0.mcap", n=8)
    ingest([rec], tmp_path / "ds", rig())
    manifest = (tmp_path / "ds" / S.MANIFEST).read_bytes()
    write_rig_mcap(rec / "success" / "ep_1.mcap", ep=1, n=8, state_dim=12)  # another rig
    r = ingest([rec], tmp_path / "ds", rig())
    assert not r.changed and "dimensions" in r.bad[0][1]
    assert (tmp_path / "ds" / S.MANIFEST).read_bytes() == manifest
    assert_only_listed_parts(tmp_path / "ds")


def test_an_episode_id_clash_leaves_no_unlisted_parts(tmp_path):
    for root in ("a", "b"):
        write_rig_mcap(tmp_path / root / "success" / "ep_0.mcap", ep=0 if root == "a" else 1, n=8)
    ingest([tmp_path / "a"], tmp_path / "ds", rig())
    r = ingest([tmp_path / "b"], tmp_path / "ds", rig())
    assert not r.changed and "already taken" in r.bad[0][1]
    assert_only_listed_parts(tmp_path / "ds")


def test_a_failed_first_ingest_leaves_no_dataset_behind(tmp_path):
    rec = tmp_path / "rec"
    data = write_rig_mcap(rec / "success" / "ep_0.mcap", n=8).read_bytes()
    (rec / "success" / "ep_0.mcap").write_bytes(data[: len(data) // 2])
    write_rig_mcap(rec / "success" / "ep_1.mcap", ep=1, n=8, state_dim=3)
    (rec / "success" / "ep_1.mcap").write_bytes(b"\x89MCAP0\r\n" + b"junk" * 10)
    r = ingest([rec], tmp_path / "new" / "ds", rig())
    assert len(r.bad) == 2 and not r.changed
    assert not (tmp_path / "new").exists()

    (tmp_path / "mine").mkdir()  # a folder the user made is left, empty as it was
    ingest([rec], tmp_path / "mine", rig())
    assert (tmp_path / "mine").is_dir() and not list((tmp_path / "mine").iterdir())
