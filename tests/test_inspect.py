"""`carf inspect FILE...`: rates, durations, value ranges and varying lengths, cheap on big files; and
`--draft-mapping`, whose draft ingests the third-party layout right. Files from real writers (mcap's JSON
writer, mcap_protobuf, h5py)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from layout_fixtures import write_layout_mcap
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.mapping import load_mapping, loads_mapping
from carf_data.ingest.sources import inspect_path, inspect_paths
from carf_data.ingest.sources.mcap_inspect import SAMPLE
from carf_data.ingest.stage import ingest
from carf_data.label.stage import LabelConfig, label_dataset

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _topics(info):
    return {t["topic"]: t for t in info["topics"]}


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_rates_durations_and_ranges_per_topic(tmp_path, encoding):
    info = inspect_path(write_layout_mcap(tmp_path / "a.mcap", state_hz=40.0, action_hz=20.0, gripper_hz=12.5,
                                          encoding=encoding))
    t = _topics(info)
    assert {k: v["messages"] for k, v in t.items()} == {"/arm/state": 120, "/arm/command": 60, "/gripper/width": 38}
    assert t["/arm/state"]["rate_hz"] == pytest.approx(40.0) and t["/gripper/width"]["rate_hz"] == pytest.approx(12.5)
    assert t["/arm/command"]["duration_s"] == pytest.approx(59 / 20)
    stats = {s["path"]: s for s in t["/gripper/width"]["stats"] + t["/arm/state"]["stats"]}
    assert (stats["/gripper/width.width_mm"]["min"], stats["/gripper/width.width_mm"]["max"]) == (40.0, 85.0)
    assert stats["/arm/state.position"]["len"] == [6, 6] and len(stats["/arm/state.position"]["element_max"]) == 6
    assert info["metadata"] == {"outcome": {"result": "success", "operator": "lab"}}


def test_a_field_whose_length_varies_across_files_is_flagged(tmp_path):
    a = write_layout_mcap(tmp_path / "a.mcap", velocity=0)
    b = write_layout_mcap(tmp_path / "b.mcap", velocity=6)
    found = inspect_paths([a, b])
    assert found["varying"] == [{"field": "/arm/state.velocity", "lengths": {"0": [str(a)], "6": [str(b)]}}]
    res = runner.invoke(app, ["inspect", str(a), str(b)])
    assert res.exit_code == 0, res.output
    assert "field /arm/state.velocity varies in length: length 0 in a.mcap; length 6 in b.mcap" in res.stderr
    assert "40 .. 85" in res.stdout and "rate (Hz)" in res.stdout
    assert json.loads(runner.invoke(app, ["inspect", str(a), "--json"]).stdout)["files"][0]["path"] == str(a)


def test_a_big_file_is_sampled_not_decoded_whole(tmp_path):
    # 20 000 messages in ~80 chunks; the value rises with time, so a sample spread over the file reaches
    # near its end while the first 64 messages would not.
    from mcap.writer import Writer

    n = 20_000
    with open(tmp_path / "big.mcap", "wb") as f:
        w = Writer(f, chunk_size=16 * 1024)
        w.start(profile="", library="carf-tests")
        cid = w.register_channel("/joint", "json", w.register_schema("joint", "jsonschema", b"{}"))
        for i in range(n):
            t = 1_000_000_000 + i * 10_000_000
            w.add_message(cid, log_time=t, publish_time=t, data=json.dumps({"q": [i / n, 0.0]}).encode(), sequence=i)
        w.finish()
    t = _topics(inspect_path(tmp_path / "big.mcap"))["/joint"]
    assert t["messages"] == n and t["rate_hz"] == pytest.approx(100.0) and t["duration_s"] == pytest.approx(199.99)
    assert 1 < t["sampled"] <= SAMPLE
    stat = t["stats"][0]
    assert stat["count"] == t["sampled"] and stat["max"] > 0.9 and stat["min"] < 0.1


def test_an_unindexed_file_is_scanned_once(tmp_path):
    from mcap.writer import IndexType, Writer

    with open(tmp_path / "flat.mcap", "wb") as f:
        w = Writer(f, use_chunking=False, index_types=IndexType.NONE)
        w.start(profile="", library="carf-tests")
        cid = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b"{}"))
        for i in range(50):
            w.add_message(cid, log_time=i * 50_000_000, publish_time=i * 50_000_000,
                          data=json.dumps({"v": float(i)}).encode(), sequence=i)
        w.finish()
    t = _topics(inspect_path(tmp_path / "flat.mcap"))["/x"]
    assert t["messages"] == 50 and t["rate_hz"] == pytest.approx(20.0)
    assert (t["stats"][0]["min"], t["stats"][0]["max"]) == (0.0, 49.0)


def test_hdf5_keys_get_ranges_and_lengths(tmp_path):
    with h5py.File(tmp_path / "d.hdf5", "w") as f:
        for i in range(3):
            f.create_dataset(f"data/demo_{i}/states", data=np.full((8 + i, 5), float(i)))
            f.create_dataset(f"data/demo_{i}/actions", data=np.ones((8 + i, 7)))
            f.create_dataset(f"data/demo_{i}/obs/vel", data=np.ones((8 + i, 3 if i else 2)))
    found = inspect_paths([tmp_path / "d.hdf5"])
    info = found["files"][0]
    stats = {s["path"]: s for s in info["stats"]}
    assert (stats["states"]["min"], stats["states"]["max"]) == (0.0, 2.0)
    assert info["notes"]["steps per demo"] == "8 .. 10"
    assert found["varying"][0]["field"] == "obs/vel" and set(found["varying"][0]["lengths"]) == {"2", "3"}


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_the_draft_mapping_ingests_the_layout_right(tmp_path, encoding):
    # Three unaligned rates, a gripper in mm where larger = open, chatter at the grasp, the outcome in a
    # record named `outcome` under `result`, a velocity empty in one file.
    rec = tmp_path / "rec"
    for i in range(4):
        write_layout_mcap(rec / f"ep_{i}.mcap", state_hz=40.0, action_hz=20.0, gripper_hz=12.5, ep=i,
                          bounce_s=0.16 if i % 2 else 0.0, velocity=0 if i == 0 else 6, encoding=encoding,
                          outcome="success" if i < 3 else "failure")
    draft = tmp_path / "rig.toml"
    res = runner.invoke(app, ["inspect", *sorted(str(p) for p in rec.glob("*.mcap")), "--draft-mapping", str(draft)])
    assert res.exit_code == 0, res.output
    text = draft.read_text()
    assert 'topic = "/arm/command"' in text  # the action-like topic clocks the steps
    assert "# left out: /arm/state.velocity has a length that varies" in text
    m = load_mapping(draft)
    assert (m.gripper.open, m.gripper.closed) == (85.0, 40.0)  # larger = open, from the command's correlation
    assert (m.labels.metadata_name, m.labels.metadata_key) == ("outcome", "result")
    assert m.fields.action[-1] == "/arm/command.gripper" and m.gripper.action_index == -1
    report = ingest([rec], tmp_path / "ds", m)
    assert report.bad == [] and report.unlabeled == [] and report.warnings == []
    ds = Dataset.open(tmp_path / "ds")
    label_dataset(ds, LabelConfig(variants=0))
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.SUCCESS].to_list() == [True, True, True, False]
    assert ep[S.NUM_SUBTASKS].to_list() == [3, 3, 3, 3]


def test_the_draft_for_raw_simulator_demos_says_all_succeeded(tmp_path):
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        for i in range(2):
            a = np.zeros((30, 7))
            a[10:20, -1] = 1.0
            a[:10, -1] = a[20:, -1] = -1.0
            f.create_dataset(f"data/demo_{i}/states", data=np.random.default_rng(i).normal(size=(30, 9)))
            f.create_dataset(f"data/demo_{i}/actions", data=a)
    found = inspect_paths([tmp_path / "demo.hdf5"])
    m = loads_mapping(draft_mapping(found["files"], found["varying"]))
    assert m.labels.all == "success" and m.fields.gripper == "actions[-1]"
    assert (m.gripper.open, m.gripper.closed) == (-1.0, 1.0)
    ingest([tmp_path / "demo.hdf5"], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    label_dataset(ds, LabelConfig(variants=0))
    assert ds.read(S.EPISODES)[S.NUM_SUBTASKS].to_list() == [3, 3]


def test_the_draft_never_overwrites(tmp_path):
    a = write_layout_mcap(tmp_path / "a.mcap", duration_s=1.0)
    (tmp_path / "rig.toml").write_text("mine")
    res = runner.invoke(app, ["inspect", str(a), "--draft-mapping", str(tmp_path / "rig.toml")])
    assert res.exit_code == 2 and "already exists" in res.stderr and "Traceback" not in res.output
    assert (tmp_path / "rig.toml").read_text() == "mine"
    res = runner.invoke(app, ["inspect", str(a), "--draft-mapping", "-"])
    assert res.exit_code == 0 and res.stdout.startswith("# Draft mapping")


def test_the_worked_example_in_docs_is_what_the_command_writes():
    # docs/mapping.md pastes the draft for two sample files: it must stay exactly what carf writes.
    doc = (ROOT / "docs" / "mapping.md").read_text()
    cmd = re.search(r"carf inspect (samples/\S+) (samples/\S+) --draft-mapping (\S+)", doc)
    assert cmd, "the worked example's command is missing from docs/mapping.md"
    block = re.search(r"<!-- draft -->\n```toml\n(.*?)```", doc, re.S)
    found = inspect_paths([ROOT / cmd.group(1), ROOT / cmd.group(2)])
    written = draft_mapping(found["files"], found["varying"])
    assert block and block.group(1) == written.replace(str(ROOT) + "/", "")


@pytest.mark.slow
def test_the_sample_draft_labels_like_the_hand_written_mapping(tmp_path):
    files = [ROOT / "samples/success/pick_lift_0000.mcap", ROOT / "samples/failure/pick_lift_0003_no_grasp.mcap"]
    found = inspect_paths(files)
    draft = loads_mapping(draft_mapping(found["files"], found["varying"]))
    k = {}
    for name, m in (("draft", draft), ("hand", load_mapping(ROOT / "samples" / "mapping.toml"))):
        assert ingest([ROOT / "samples"], tmp_path / name, m).bad == []
        ds = Dataset.open(tmp_path / name)
        label_dataset(ds, LabelConfig(variants=0))
        k[name] = ds.read(S.EPISODES).sort(S.EPISODE_ID).select(S.EPISODE_ID, S.SUCCESS, S.NUM_STEPS, S.NUM_SUBTASKS)
    assert k["draft"].equals(k["hand"])


def _carried_state(ep: int, n: int, carried: bool) -> np.ndarray:
    """[ee x, y, z (always moving), object x, y, z (still until the gripper has closed, then with the hand when
    ``carried``), a sensor that drifts all the time]."""
    from ingest_fixtures import ee_of

    ee = ee_of(ep, n)
    t = np.arange(n)
    held = t >= n // 2 + 6  # gripper_of: the opening is below half-way 6 steps after the command closes it
    obj = np.where(held[:, None] & carried, ee + [0.0, 0.0, -0.02], ee[n // 2 + 6] + [0.0, 0.0, -0.02])
    drift = 0.01 * np.sin(t / 3 + ep)[:, None]
    return np.concatenate([ee, obj, drift], 1)


@pytest.mark.parametrize("carried", [True, False])
def test_the_draft_names_the_state_elements_that_move_only_while_the_gripper_is_closed(tmp_path, carried):
    from ingest_fixtures import write_rig_mcap

    from carf_data.core.state_layout import object_starts

    rec = tmp_path / "rec"
    for i in range(3):
        write_rig_mcap(rec / "success" / f"ep_{i}.mcap", ep=i, n=80, state=_carried_state(i, 80, carried),
                       metadata={"success": "true"})
    found = inspect_paths(sorted(rec.rglob("*.mcap")))
    text = draft_mapping(found["files"], found["varying"])
    if not carried:  # nothing moves only while held: no objects line, and the state is left whole
        assert "# objects: no state elements move only while the gripper is closed" in text
        assert 'state = "/carf/state.data"' in text and "\nobjects =" not in text
        return
    assert 'state = ["/carf/state.data[0:3]", "/carf/state.data[3:6]", "/carf/state.data[6:7]"]' in text
    assert 'objects = "/carf/state.data[3:6]"  # CHECK' in text
    assert re.search(r"/carf/state.data\[3:6\] moves (9\d|100)% of its sampled motion while the gripper is closed", text)
    m = loads_mapping(text)
    ingest([rec], tmp_path / "ds", m)
    ds = Dataset.open(tmp_path / "ds")
    assert object_starts(ds.manifest) == (3,)  # `carf label` takes the object from here
