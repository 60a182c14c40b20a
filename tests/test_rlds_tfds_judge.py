"""tensorflow-datasets judges carf's RLDS reader (run in an environment with tensorflow and tfds: `.ci/rlds`).

1. tfds' own writer (``download_and_prepare`` of a ``GeneratorBasedBuilder`` with the RLDS features of Open
   X-Embodiment / DROID, tests/rlds_tfds_writer.py) writes success and failure episodes with two cameras,
   language and per-step rewards; carf ingests the builder folder and every value is the one written.
2. tfds reads its own folder back (``tfds.builder_from_directory(...).as_dataset``): each episode it decodes is
   the episode carf ingested under that episode's id, step by step and frame by frame.
3. tfds writes the same episodes into three shards instead of two: carf gives the same ids and the same tables
   (tfds shuffles episodes into shards; the order means nothing).
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
tfds = pytest.importorskip("tensorflow_datasets")

import numpy as np  # noqa: E402
from rlds_tfds_writer import decode, episodes, jpeg_close, write  # noqa: E402
from test_rlds_ingest import MAPPING, expected_id  # noqa: E402

from carf_data.core import schema as S  # noqa: E402
from carf_data.core.store import Dataset  # noqa: E402
from carf_data.ingest.mapping import loads_mapping  # noqa: E402
from carf_data.ingest.stage import ingest  # noqa: E402

pytestmark = pytest.mark.rlds


def _ingest(data_dir, out, labels='success = ["path"]'):
    r = ingest([data_dir], out, loads_mapping(MAPPING.format(labels=labels)))
    assert r.bad == [] and r.unlabeled == [], (r.bad, r.unlabeled)
    d = Dataset.open(out)
    return r, d.read(S.EPISODES), d.read(S.STEPS), d.read(S.frames_table("front")), d.read(S.frames_table("wrist"))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("tfds")
    folder = write(root)
    return root, folder


def test_carf_reads_what_tfds_wrote(written, tmp_path):
    root, folder = written
    assert len(list(folder.glob("*.tfrecord-*"))) == 2
    for labels in ('success = ["path"]', 'success = ["metadata"]\nmetadata_key = "is_episode_successful"',
                   'success = ["reward"]'):
        r, eps, steps, front, wrist = _ingest(root, tmp_path / f"ds{hash(labels)}", labels)
        assert r.episodes_added == len(episodes())
        for ep in episodes():
            eid = expected_id(ep)
            row = eps.filter(eps[S.EPISODE_ID] == eid)
            assert row.height == 1 and row[S.SUCCESS][0] == ep["success"] and row[S.TASK][0] == ep["task"]
            st = steps.filter(steps[S.EPISODE_ID] == eid).sort(S.STEP)
            assert np.array_equal(np.stack(st[S.STATE].to_list()), ep["state"].astype(np.float32))
            assert np.array_equal(np.stack(st[S.ACTION].to_list()), ep["action"])
            f = front.filter(front[S.EPISODE_ID] == eid).sort(S.STEP)[S.IMAGE].to_list()
            w = wrist.filter(wrist[S.EPISODE_ID] == eid).sort(S.STEP)[S.IMAGE].to_list()
            assert all(jpeg_close(decode(b), px) for b, px in zip(f, ep["front"], strict=True))
            assert all(np.array_equal(decode(b), px) for b, px in zip(w, ep["wrist"], strict=True))


def test_what_tfds_reads_back_is_what_carf_ingested(written, tmp_path):
    root, folder = written
    _r, eps, steps, front, wrist = _ingest(root, tmp_path / "ds")
    ds = tfds.builder_from_directory(str(folder)).as_dataset(split="train")
    seen = 0
    for episode in tfds.as_numpy(ds):
        fp = episode["episode_metadata"]["file_path"].decode()
        eid = expected_id({"file_path": fp})
        row = eps.filter(eps[S.EPISODE_ID] == eid)
        assert row.height == 1, fp
        assert row[S.SUCCESS][0] == bool(episode["episode_metadata"]["is_episode_successful"])
        st = steps.filter(steps[S.EPISODE_ID] == eid).sort(S.STEP)
        tf_steps = list(episode["steps"])
        assert st.height == len(tf_steps) == row[S.NUM_STEPS][0]
        state = np.stack([s["observation"]["state"] for s in tf_steps])
        action = np.stack([s["action"] for s in tf_steps])
        assert np.array_equal(np.stack(st[S.STATE].to_list()), state.astype(np.float32))
        assert np.array_equal(np.stack(st[S.ACTION].to_list()), action)
        assert row[S.TASK][0] == tf_steps[0]["language_instruction"].decode()
        f = front.filter(front[S.EPISODE_ID] == eid).sort(S.STEP)[S.IMAGE].to_list()
        w = wrist.filter(wrist[S.EPISODE_ID] == eid).sort(S.STEP)[S.IMAGE].to_list()
        assert all(jpeg_close(decode(b), s["observation"]["image"]) for b, s in zip(f, tf_steps, strict=True))
        assert all(np.array_equal(decode(b), s["observation"]["wrist_image"]) for b, s in zip(w, tf_steps, strict=True))
        seen += 1
    assert seen == len(episodes()) == eps.height


def test_other_shards_give_the_same_ids_and_tables(written, tmp_path):
    root, _folder = written
    folder3 = write(tmp_path / "three", shards=3)
    assert len(list(folder3.glob("*.tfrecord-*"))) == 3
    a = _ingest(root, tmp_path / "ds2")
    b = _ingest(tmp_path / "three", tmp_path / "ds3")
    assert len(b[0].ingested) == 3
    cols = [S.EPISODE_ID, S.SUCCESS, S.TASK, S.NUM_STEPS]
    assert a[1].select(cols).sort(S.EPISODE_ID).equals(b[1].select(cols).sort(S.EPISODE_ID))
    key = [S.EPISODE_ID, S.STEP]
    assert a[2].select(key + [S.STATE, S.ACTION, S.GRIPPER]).sort(key).equals(
        b[2].select(key + [S.STATE, S.ACTION, S.GRIPPER]).sort(key))
