"""LeRobot v3 ingest on a real dataset folder written with pyarrow (meta/info.json, data/chunk-*/file-*.parquet)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import lerobot_default, parse_mapping
from carf_data.ingest.sources import inspect_path
from carf_data.ingest.stage import ingest

LENGTHS = {0: 8, 1: 5, 2: 6}
FILES = {"chunk-000/file-000.parquet": (0, 1), "chunk-000/file-001.parquet": (2,)}


def values(e: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n)[:, None]
    return (np.sin(0.3 * t + np.arange(6) + e).astype(np.float32),
            np.cos(0.2 * t + np.arange(4) - e).astype(np.float32))


def write_lerobot(root, version="v3.0", success=(True, False, None)):
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": version, "fps": 30, "total_episodes": 3, "total_frames": sum(LENGTHS.values()),
        "features": {"observation.state": {"dtype": "float32", "shape": [6]}, "action": {"dtype": "float32", "shape": [4]},
                     "next.success": {"dtype": "bool", "shape": [1]}},
    }))
    pq.write_table(pa.table({"task_index": [0, 1], "task": ["pick cube", "open drawer"]}), root / "meta" / "tasks.parquet")
    index = 0
    for rel, eps in FILES.items():
        cols = {k: [] for k in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
                                "task_index", "next.success")}
        for e in eps:
            n = LENGTHS[e]
            st, ac = values(e, n)
            cols["observation.state"] += list(st)
            cols["action"] += list(ac)
            cols["timestamp"] += list(np.arange(n, dtype=np.float32) / 30)
            cols["frame_index"] += list(range(n))
            cols["episode_index"] += [e] * n
            cols["index"] += list(range(index, index + n))
            cols["task_index"] += [e % 2] * n
            cols["next.success"] += [bool(success[e]) and i == n - 1 for i in range(n)]
            index += n
        # Rows in reverse order: ingest must sort by (episode_index, frame_index).
        t = pa.table({
            "observation.state": pa.array([list(x) for x in cols["observation.state"]], pa.list_(pa.float32(), 6)),
            "action": pa.array([list(x) for x in cols["action"]], pa.list_(pa.float32(), 4)),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")},
            "next.success": pa.array(cols["next.success"]),
        })
        t = t.take(pa.array(np.arange(t.num_rows)[::-1]))
        (root / "data" / rel).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, root / "data" / rel)


def test_lerobot_v3_folder(tmp_path):
    write_lerobot(tmp_path / "koch_pick")
    r = ingest([tmp_path / "koch_pick"], tmp_path / "ds", lerobot_default())
    assert r.bad == [] and len(r.ingested) == 2 and r.episodes_added == 3
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    assert ep[S.EPISODE_ID].to_list() == [f"koch_pick/episode_{e:06d}" for e in range(3)]
    # next.success: the episode succeeded if any frame says so (episode 2 never does: failed).
    assert ep[S.SUCCESS].to_list() == [True, False, False]
    assert ep[S.TASK].to_list() == ["pick cube", "open drawer", "pick cube"]
    assert ep[S.NUM_STEPS].to_list() == [8, 5, 6] and ep[S.FPS].to_list() == pytest.approx([30.0] * 3)
    st = ds.read(S.STEPS)
    for e, n in LENGTHS.items():
        s = st.filter(st[S.EPISODE_ID] == f"koch_pick/episode_{e:06d}").sort(S.STEP)
        want_s, want_a = values(e, n)
        np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32), want_s)
        np.testing.assert_array_equal(np.asarray(s[S.ACTION].to_list(), np.float32), want_a)
        np.testing.assert_allclose(np.asarray(s[S.TIMESTAMP_NS]) / 1e9, np.arange(n) / 30, atol=1e-6)
    assert st[S.GRIPPER].null_count() == st.height


def test_lerobot_selectors_and_gripper(tmp_path):
    write_lerobot(tmp_path / "koch")
    m = parse_mapping({"source": {"format": "lerobot"},
                       "fields": {"state": "observation.state[0:3]", "action": "action", "gripper": "action[-1]",
                                  "ee_pos": "observation.state[3:6]"},
                       "gripper": {"open": -1.0, "closed": 1.0}})
    ingest([tmp_path], tmp_path / "ds", m)  # the parent folder: datasets are found below it
    s = Dataset.open(tmp_path / "ds").read(S.STEPS)
    s = s.filter(s[S.EPISODE_ID] == "koch/episode_000001").sort(S.STEP)
    st, ac = values(1, 5)
    np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32), st[:, :3])
    np.testing.assert_allclose(np.asarray(s[S.EE_POS].to_list()), st[:, 3:6], atol=1e-6)
    np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), np.clip((ac[:, -1] + 1) / 2, 0, 1), atol=1e-6)


def test_lerobot_v1_is_refused_with_a_hint(tmp_path):
    # v2.1 is read (tests/test_lerobot_v21_ingest.py); the layout before it is not.
    write_lerobot(tmp_path / "old", version="v1.6")
    with pytest.raises(CarfError, match="LeRobot dataset version v1.6 is not supported.*conversion scripts"):
        ingest([tmp_path / "old"], tmp_path / "ds", lerobot_default())


def test_lerobot_missing_column_lists_columns(tmp_path):
    write_lerobot(tmp_path / "koch")
    m = parse_mapping({"source": {"format": "lerobot"}, "fields": {"state": "observation.joints", "action": "action"}})
    bad = ingest([tmp_path / "koch"], tmp_path / "ds", m).bad
    assert len(bad) == 2 and "column 'observation.joints' is not in the data; columns: observation.state" in bad[0][1]


def test_lerobot_column_whose_length_changes_is_bad(tmp_path):
    write_lerobot(tmp_path / "koch")
    # Rows of 2, 4 and 3 values: 9 in all, divisible by the 3 rows, so only a per-row check catches it.
    root = tmp_path / "koch" / "data" / "chunk-000"
    pq.write_table(pa.table({"observation.state": pa.array([[0.0, 1.0], [2.0, 3.0, 4.0, 5.0], [6.0, 7.0, 8.0]]),
                             "action": pa.array([[0.0]] * 3), "frame_index": [0, 1, 2], "episode_index": [0, 0, 0]}),
                   root / "file-001.parquet")
    bad = ingest([tmp_path / "koch"], tmp_path / "ds", lerobot_default()).bad
    (path, cause), = bad
    assert path.endswith("file-001.parquet")
    assert "column 'observation.state' changes length between frames: 2 at row 0, 4 at row 1" in cause


def test_lerobot_gripper_must_be_one_value(tmp_path):
    write_lerobot(tmp_path / "koch")
    m = parse_mapping({"source": {"format": "lerobot"}, "fields": {"state": "observation.state", "action": "action",
                                                                    "gripper": "action[0:2]"}})
    bad = ingest([tmp_path / "koch"], tmp_path / "ds", m).bad
    assert len(bad) == 2 and "gripper 'action[0:2]' is a vector of 2, not one value" in bad[0][1]


def test_inspect_lerobot(tmp_path):
    write_lerobot(tmp_path / "koch")
    info = inspect_path(tmp_path / "koch")
    assert info["format"] == "lerobot" and ("observation.state", "float32[6]") in info["fields"]
    assert info["notes"]["data files"] == 2


def test_lerobot_camera_must_be_an_embedded_image_feature(tmp_path):
    write_lerobot(tmp_path / "koch")
    m = parse_mapping({"source": {"format": "lerobot"}, "fields": {"state": "observation.state", "action": "action"},
                       "cameras": {"front": "action"}})
    bad = ingest([tmp_path / "koch"], tmp_path / "ds", m).bad
    assert len(bad) == 2 and "camera column 'action' is not a LeRobot image feature" in bad[0][1]
    m = parse_mapping({"source": {"format": "lerobot"}, "fields": {"state": "observation.state", "action": "action"},
                       "cameras": {"front": "observation.images.front"}})
    bad = ingest([tmp_path / "koch"], tmp_path / "ds2", m).bad
    assert len(bad) == 2 and "camera column 'observation.images.front' is not in the data" in bad[0][1]
