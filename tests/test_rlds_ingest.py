"""RLDS / TFDS builder folders: tests/fixtures/rlds/carf_rlds/1.0.0 was written by tensorflow-datasets 4.9.10's own
writer (``python tests/rlds_tfds_writer.py`` in .ci/rlds's environment; two shards, six episodes, JPEG and PNG
cameras); the variants below re-frame its records with carf's TFRecord framing. The judge that writes a fresh one
with tfds is tests/test_rlds_tfds_judge.py (.ci/rlds)."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap_fuzz import mutant_outcomes
from rlds_tfds_writer import NAME, decode, episodes, jpeg_close

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.config import IngestConfig
from carf_data.ingest.draft import draft_mapping
from carf_data.ingest.mapping import loads_mapping
from carf_data.ingest.sources import Unit, detect, inspect_paths
from carf_data.ingest.sources import rlds_records as R
from carf_data.ingest.stage import ingest

pytest.importorskip("crc32c", reason="the formats extra (pip install -e '.[formats]')")

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "rlds" / NAME / "1.0.0"
MAPPING = """
[source]
format = "rlds"
fps = 15

[fields]
state = "steps/observation/state"
action = "steps/action"
gripper = "steps/observation/state[7]"

[gripper]
open = 0.02
closed = 0.85

[cameras]
front = "steps/observation/image"
wrist = "steps/observation/wrist_image"

[labels]
{labels}
"""


def mapping(labels: str = 'success = ["path"]'):
    return loads_mapping(MAPPING.format(labels=labels))


def copy(tmp_path: Path, name: str = "data") -> Path:
    dest = tmp_path / name / NAME / "1.0.0"
    shutil.copytree(FIXTURE, dest)
    return dest


def expected_id(ep: dict) -> str:
    return f"{NAME}/episode_{hashlib.sha256(('file_path:' + ep['file_path']).encode()).hexdigest()[:12]}"


def read(ds: Path):
    d = Dataset.open(ds)
    return d.read(S.EPISODES), d.read(S.STEPS), d


def test_the_tfds_fixture_ingests_with_the_values_it_was_written_with(tmp_path):
    src = copy(tmp_path)
    assert detect(src) == "rlds" and detect(next(src.glob("*.tfrecord-*"))) == "rlds"
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping())
    assert r.bad == [] and len(r.ingested) == 2 and r.episodes_added == 6 and r.unlabeled == []
    eps, steps, d = read(tmp_path / "ds")
    front, wrist = d.read(S.frames_table("front")), d.read(S.frames_table("wrist"))
    for ep in episodes():
        eid = expected_id(ep)
        row = eps.filter(eps[S.EPISODE_ID] == eid)
        assert row.height == 1, eid
        assert row[S.SUCCESS][0] == ep["success"] and row[S.TASK][0] == ep["task"] and row[S.FPS][0] == 15
        st = steps.filter(steps[S.EPISODE_ID] == eid).sort(S.STEP)
        n = len(ep["state"])
        assert st.height == n
        # TFDS stores float64 tensors as float32 values; steps keep float32.
        assert np.array_equal(np.stack(st[S.STATE].to_list()), ep["state"].astype(np.float32))
        assert np.array_equal(np.stack(st[S.ACTION].to_list()), ep["action"])
        assert np.allclose(st[S.TIMESTAMP_NS].to_numpy(), np.arange(n) * 1e9 / 15, atol=1)
        assert np.allclose(st[S.GRIPPER].to_numpy(), np.clip((ep["state"][:, 7] - 0.02) / 0.83, 0, 1), atol=1e-6)
        f = front.filter(front[S.EPISODE_ID] == eid).sort(S.STEP)
        w = wrist.filter(wrist[S.EPISODE_ID] == eid).sort(S.STEP)
        assert f[S.MEDIA_TYPE].unique().to_list() == ["image/jpeg"] and w[S.MEDIA_TYPE].unique().to_list() == ["image/png"]
        assert all(jpeg_close(decode(b), px) for b, px in zip(f[S.IMAGE].to_list(), ep["front"], strict=True))
        assert all(np.array_equal(decode(b), px) for b, px in zip(w[S.IMAGE].to_list(), ep["wrist"], strict=True))


@pytest.mark.parametrize("labels", ['success = ["path"]',
                                    'success = ["metadata"]\nmetadata_key = "is_episode_successful"',
                                    'success = ["metadata"]\nmetadata_key = "episode_metadata/is_episode_successful"',
                                    'success = ["reward"]'])
def test_each_success_rule_labels_every_episode(tmp_path, labels):
    copy(tmp_path)
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping(labels))
    assert r.bad == [] and r.unlabeled == []
    eps, _, _ = read(tmp_path / "ds")
    got = dict(zip(eps[S.EPISODE_ID].to_list(), eps[S.SUCCESS].to_list(), strict=True))
    assert got == {expected_id(ep): ep["success"] for ep in episodes()}


def test_a_missing_flag_leaves_episodes_unlabeled_and_says_what_there_is(tmp_path):
    copy(tmp_path)
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping('success = ["metadata"]\nmetadata_key = "success"'))
    assert len(r.unlabeled) == 6 and "episode_metadata/is_episode_successful" in (r.unlabeled_hint or "")


def reshard(records: list[bytes], dest: Path, per_shard: list[int]) -> None:
    """The records written into new shards (carf's framing), with dataset_info.json's shardLengths to match."""
    for p in dest.glob("*.tfrecord-*"):
        p.unlink()
    at = 0
    for i, k in enumerate(per_shard):
        (dest / f"{NAME}-train.tfrecord-{i:05d}-of-{len(per_shard):05d}").write_bytes(
            b"".join(R.frame(x) for x in records[at:at + k]))
        at += k
    info = json.loads((dest / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"] = [str(k) for k in per_shard]
    (dest / "dataset_info.json").write_text(json.dumps(info))


def all_records(folder: Path) -> list[bytes]:
    return [data for p in sorted(folder.glob("*.tfrecord-*")) for _at, data in R.records(p)]


def test_episode_ids_do_not_depend_on_the_shard_or_the_order(tmp_path):
    a = copy(tmp_path, "a")
    ingest([tmp_path / "a"], tmp_path / "ds_a", mapping())
    b = copy(tmp_path, "b")
    recs = all_records(a)
    reshard(recs[::-1], b, [1, 2, 3])  # other shards, reversed order
    r = ingest([tmp_path / "b"], tmp_path / "ds_b", mapping())
    assert r.bad == [] and len(r.ingested) == 3
    (ea, sa, _), (eb, sb, _) = read(tmp_path / "ds_a"), read(tmp_path / "ds_b")
    cols = [S.EPISODE_ID, S.SUCCESS, S.TASK, S.NUM_STEPS]
    assert ea.select(cols).sort(S.EPISODE_ID).equals(eb.select(cols).sort(S.EPISODE_ID))
    key = [S.EPISODE_ID, S.STEP]
    assert sa.select(key + [S.STATE, S.ACTION]).sort(key).equals(sb.select(key + [S.STATE, S.ACTION]).sort(key))


def test_an_episode_without_file_path_gets_the_hash_of_its_record(tmp_path):
    src = copy(tmp_path)
    recs = all_records(src)
    stripped = []
    for data in recs:
        feats = R.parse_example(data, path="", record=0)
        stripped.append(R.encode_example({k: v for k, v in feats.items() if k != "episode_metadata/file_path"}))
    reshard(stripped, src, [6])
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping('success = ["metadata"]\nmetadata_key = '
                                                            '"is_episode_successful"'))
    assert r.bad == [] and r.unlabeled == []
    ids = sorted(read(tmp_path / "ds")[0][S.EPISODE_ID].to_list())
    # the hash of the record's features in key order, whatever order its writer put them in
    assert ids == sorted(f"{NAME}/episode_{hashlib.sha256(('record:' + hashlib.sha256(x).hexdigest()).encode()).hexdigest()[:12]}"
                         for x in stripped)
    shuffled = []
    for x in stripped:  # the same features written in reverse key order: other bytes, the same episode
        feats = R.parse_example(x, path="", record=0)
        shuffled.append(b"".join(R.encode_example({k: feats[k]}) for k in sorted(feats, reverse=True)))
    assert shuffled != stripped
    reshard(shuffled, src, [6])
    ingest([tmp_path / "data"], tmp_path / "ds2", mapping('success = ["metadata"]\nmetadata_key = '
                                                         '"is_episode_successful"'))
    assert sorted(read(tmp_path / "ds2")[0][S.EPISODE_ID].to_list()) == ids


@pytest.mark.parametrize("damage, needle", [
    ("flip", "does not match"),
    ("truncate_record", "past the end of the file"),
    ("drop_record", "the shard holds 2 episode(s), dataset_info.json says 3"),
    ("garbage", "CRC of its length"),
])
def test_a_bad_shard_is_named_and_the_others_land(tmp_path, damage, needle):
    src = copy(tmp_path)
    bad = sorted(src.glob("*.tfrecord-*"))[1]
    data = bad.read_bytes()
    if damage == "flip":
        b = bytearray(data)
        b[len(b) // 2] ^= 0x10
        bad.write_bytes(bytes(b))
    elif damage == "truncate_record":
        bad.write_bytes(data[:-100])
    elif damage == "drop_record":
        bad.write_bytes(b"".join(R.frame(x) for x in list(r for _a, r in R.records(bad))[:2]))
    else:
        bad.write_bytes(b"not a tfrecord at all, just text")
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping(), IngestConfig(skip_bad=True))
    assert [p for p, _ in r.bad] == [str(bad)] and needle in r.bad[0][1], r.bad
    assert r.episodes_added == 3  # the other shard lands, whole


def test_mapping_mistakes_name_the_fix(tmp_path):
    copy(tmp_path)
    src = tmp_path / "data"
    cases = [
        (MAPPING.replace("fps = 15\n", ""), "set [source] fps"),
        (MAPPING.replace('state = "steps/observation/state"', 'state = "steps/observation/joints"'),
         "steps/observation/joints"),
        (MAPPING.replace('wrist = "steps/observation/wrist_image"', 'wrist = "steps/language_instruction"'),
         "not an image per step"),
        (MAPPING.replace('action = "steps/action"', 'action = "steps/observation/image"'), "not a numeric tensor"),
        (MAPPING.replace('gripper = "steps/observation/state[7]"', 'gripper = "steps/observation/state[9]"'),
         "index [9] out of range"),
    ]
    for text, needle in cases:
        r = ingest([src], tmp_path / "ds", loads_mapping(text.format(labels="")), IngestConfig(skip_bad=True))
        assert len(r.bad) == 2 and needle in r.bad[0][1], (needle, r.bad)
    assert "rlds" in str(pytest.raises(CarfError, loads_mapping, '[source]\nformat = "rld"\n[fields]\nstate="x"').value)


def test_a_features_json_that_is_not_json_is_named(tmp_path):
    src = copy(tmp_path)
    (src / "features.json").write_text("{not json")
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping(), IngestConfig(skip_bad=True))
    assert len(r.bad) == 2 and "features.json is not valid JSON" in r.bad[0][1]


def test_fuzzed_shards_are_refused_or_read_never_crash(tmp_path):
    src = copy(tmp_path)
    shard = sorted(src.glob("*.tfrecord-*"))[0]
    outcomes = mutant_outcomes(shard, shard.read_bytes(), Unit(shard, tmp_path / "data", "rlds"), mapping(), 60,
                               label="rlds shard")
    # Every byte of a shard is under a CRC-32C, and the record count under shardLengths: nothing reads differently.
    assert outcomes["refused"] > 0 and outcomes["unprotected"] == 0, outcomes


def test_inspect_lists_the_features_and_the_draft_ingests_unedited(tmp_path):
    src = copy(tmp_path)
    found = inspect_paths([src])
    info = found["files"][0]
    assert info["format"] == "rlds" and dict(info["fields"])["steps/observation/state"] == "float64[8] per step"
    assert "3 success/, 3 failure/" in info["notes"]["outcome"] and info["notes"]["episodes"] == "train 6"
    draft = draft_mapping(found["files"], found["varying"])
    m = loads_mapping(draft)
    assert m.source.format == "rlds" and m.fields.state == ("steps/observation/state",)
    assert m.fields.gripper == "steps/action[-1]" and set(m.cameras.values()) == {"steps/observation/image",
                                                                                   "steps/observation/wrist_image"}
    r = ingest([tmp_path / "data"], tmp_path / "ds", m)
    assert r.bad == [] and r.unlabeled == [] and r.episodes_added == 6
    eps = read(tmp_path / "ds")[0]
    assert dict(zip(eps[S.EPISODE_ID].to_list(), eps[S.SUCCESS].to_list(), strict=True)) == {
        expected_id(ep): ep["success"] for ep in episodes()}


def test_the_docs_rlds_draft_is_what_the_command_writes(tmp_path):
    from doc_examples import doc_block

    found = inspect_paths([FIXTURE])
    written = draft_mapping(found["files"], found["varying"])
    assert written.split("\n\n", 1)[1] == doc_block("rlds-draft")


def test_the_cli_inspects_and_names_a_bad_shard_in_one_line(tmp_path):
    src = copy(tmp_path)
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "inspect", str(src)], capture_output=True, text=True,
                         timeout=180)
    assert res.returncode == 0 and "steps/observation/wrist_image" in res.stdout, res.stderr
    bad = sorted(src.glob("*.tfrecord-*"))[0]
    bad.write_bytes(bad.read_bytes()[:50])
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "inspect", str(bad)], capture_output=True, text=True,
                         timeout=180)
    assert res.returncode == 2 and "Traceback" not in res.stderr and bad.name in res.stderr, res.stderr


@pytest.mark.parametrize("name, text, needle", [
    ("features.json", "[]", "the root is not a feature"),
    ("features.json", '{"featuresDict": []}', "featuresDict is a list, not an object"),
    ("features.json", '{"featuresDict": {"features": {"steps": {"sequence": {"feature": {"tensor": '
                      '{"shape": {"dimensions": ["x"]}}}}}}}}', "has shape"),
    ("dataset_info.json", "[1, 2]", "dataset_info.json is not a JSON object"),
    ("dataset_info.json", '{"name": "carf_rlds", "splits": ["train"]}', "a split that is not"),
    ("dataset_info.json", "\xff\xfe", "dataset_info.json is not valid JSON"),
])
def test_a_broken_builder_file_is_one_line_naming_it(tmp_path, name, text, needle):
    src = copy(tmp_path)
    (src / name).write_text(text, encoding="latin-1")
    (tmp_path / "rig.toml").write_text(MAPPING.format(labels=""))
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "ingest", "data", "--out", "ds", "--mapping",
                          "rig.toml"], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert res.returncode == 1 and "Traceback" not in res.stderr and needle in " ".join(res.stderr.split()), res.stderr
    assert name in res.stderr and not (tmp_path / "ds" / "carf.json").exists()  # nothing half-written


def test_a_missing_crc32c_names_the_extra(tmp_path, monkeypatch):
    copy(tmp_path)
    monkeypatch.setitem(sys.modules, "crc32c", None)  # as if the package were not installed
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping(), IngestConfig(skip_bad=True))
    assert len(r.bad) == 2 and "needs the `crc32c` package" in r.bad[0][1] and "carf[formats]" in r.bad[0][1]


def test_inspect_of_the_folder_above_names_the_builder_folder(tmp_path):
    src = copy(tmp_path)
    with pytest.raises(CarfError, match="the TFDS builder folder: `carf inspect .*carf_rlds/1.0.0`"):
        inspect_paths([tmp_path / "data"])
    assert inspect_paths([src])["files"][0]["format"] == "rlds"


def test_a_nan_in_a_step_names_the_shard_the_episode_and_the_step(tmp_path):
    src = copy(tmp_path)
    recs = all_records(src)
    feats = R.parse_example(recs[0], path="", record=0)
    values = list(feats["steps/observation/state"][1])
    values[8 + 3] = float("nan")  # step 1, dimension 3
    feats["steps/observation/state"] = ("float", values)
    nan_id = f"{NAME}/episode_{hashlib.sha256(b'file_path:' + feats['episode_metadata/file_path'][1][0]).hexdigest()[:12]}"
    recs[0] = R.encode_example(feats)
    reshard(recs, src, [3, 3])
    r = ingest([tmp_path / "data"], tmp_path / "ds", mapping(), IngestConfig(skip_bad=True))
    assert len(r.bad) == 1 and r.bad[0][0].endswith("tfrecord-00000-of-00002") and r.episodes_added == 3
    assert f"episode {nan_id}: state has nan at step 1 (dimension 3)" in r.bad[0][1], r.bad


def test_the_docs_rlds_inspect_is_what_the_command_prints(tmp_path):
    from doc_examples import doc_block, inspect_output

    shutil.copytree(FIXTURE, tmp_path / "carf_rlds" / "1.0.0")
    assert doc_block("rlds-inspect") == inspect_output(tmp_path, "carf_rlds/1.0.0")
