"""HDF5 ingest on real files written with h5py: the robomimic layout and the raw robosuite demo layout."""

from __future__ import annotations

import io

import h5py
import numpy as np
import pytest

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import parse_mapping
from carf_data.ingest.sources import inspect_path
from carf_data.ingest.stage import ingest


def _demo(i: int, n: int) -> dict[str, np.ndarray]:
    t = np.arange(n)[:, None]
    return {
        "obs/robot0_eef_pos": (0.01 * t + np.array([i, 0.5, 1.0])).astype(np.float64),
        "obs/robot0_joint_pos": np.sin(0.1 * t + np.arange(7) + i),
        "obs/robot0_gripper_qpos": np.hstack([0.04 - 0.001 * t, -(0.04 - 0.001 * t)]),
        "obs/agentview_image": np.full((n, 8, 8, 3), 20 * i, np.uint8),
        "actions": np.hstack([np.cos(0.1 * t + np.arange(6)), np.where(t < n // 2, -1.0, 1.0)]),
        "rewards": np.zeros(n), "dones": (np.arange(n) == n - 1).astype(np.int64),
        "states": np.tile(np.arange(20.0), (n, 1)) + t,
    }


def write_robomimic(path, lengths=(12, 9, 7), success=("demo_0", "demo_10"), failed=("demo_2",)):
    names = ["demo_0", "demo_2", "demo_10"][: len(lengths)]
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for i, (name, n) in enumerate(zip(names, lengths, strict=True)):
            g = f.create_group(f"data/{name}")
            for k, v in _demo(i, n).items():
                g.create_dataset(k, data=v)
            g.attrs["num_samples"] = n
        f.create_dataset("mask/success", data=np.array([s.encode() for s in success]))
        f.create_dataset("mask/failed", data=np.array([s.encode() for s in failed]))
    return dict(zip(names, range(len(names)), strict=True)), dict(zip(names, lengths, strict=True))


ROBOMIMIC = {
    "source": {"task": "lift", "fps": 20},
    "fields": {"state": ["obs/robot0_joint_pos", "obs/robot0_gripper_qpos[0:1]"], "action": "actions",
               "gripper": "obs/robot0_gripper_qpos[0]", "ee_pos": "obs/robot0_eef_pos"},
    "gripper": {"open": 0.04, "closed": 0.0, "action_index": -1, "action_open": -1.0, "action_closed": 1.0},
    "cameras": {"agentview": "obs/agentview_image"},
    "labels": {"success": ["mask"]},
}


def test_robomimic_layout(tmp_path):
    index, lengths = write_robomimic(tmp_path / "rec" / "lift_ph.hdf5")
    r = ingest([tmp_path / "rec"], tmp_path / "ds", parse_mapping(ROBOMIMIC))
    assert r.bad == [] and r.episodes_added == 3
    ds = Dataset.open(tmp_path / "ds")
    ep = ds.read(S.EPISODES)
    assert ep[S.EPISODE_ID].to_list() == ["lift_ph/demo_0", "lift_ph/demo_2", "lift_ph/demo_10"]  # numeric order
    assert ep[S.SUCCESS].to_list() == [True, False, True]
    assert ep[S.NUM_STEPS].to_list() == [12, 9, 7] and ep[S.TASK].unique().to_list() == ["lift"]
    assert ep[S.FPS].to_list() == [20.0, 20.0, 20.0]
    st = ds.read(S.STEPS)
    for name, i in index.items():
        d = _demo(i, lengths[name])
        s = st.filter(st[S.EPISODE_ID] == f"lift_ph/{name}").sort(S.STEP)
        want = np.hstack([d["obs/robot0_joint_pos"], d["obs/robot0_gripper_qpos"][:, 0:1]]).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(s[S.STATE].to_list(), np.float32), want)
        np.testing.assert_array_equal(np.asarray(s[S.ACTION].to_list(), np.float32), d["actions"].astype(np.float32))
        np.testing.assert_allclose(s[S.GRIPPER].to_numpy(), 0.025 * np.arange(lengths[name]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(s[S.EE_POS].to_list()), d["obs/robot0_eef_pos"], atol=1e-6)
        assert s[S.TIMESTAMP_NS].to_list() == [k * 50_000_000 for k in range(lengths[name])]
    fr = ds.read(S.frames_table("agentview"))
    assert fr.height == sum(lengths.values())
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(fr.filter(fr[S.EPISODE_ID] == "lift_ph/demo_2")[S.IMAGE][0])))
    assert img.shape == (8, 8, 3) and abs(int(img.mean()) - 20) <= 2


def test_robosuite_raw_layout_gripper_in_last_action_dim(tmp_path):
    n = 10
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        d = _demo(0, n)
        f.create_dataset("data/demo_1/states", data=d["states"])
        f.create_dataset("data/demo_1/actions", data=d["actions"])
    m = parse_mapping({"source": {"fps": 10}, "fields": {"state": "states", "action": "actions", "gripper": "actions[-1]"},
                       "gripper": {"open": -1.0, "closed": 1.0}})
    ingest([tmp_path / "demo.hdf5"], tmp_path / "ds", m)
    st = Dataset.open(tmp_path / "ds").read(S.STEPS).sort(S.STEP)
    assert st[S.EPISODE_ID].unique().to_list() == ["demo/demo_1"]
    np.testing.assert_array_equal(st[S.GRIPPER].to_numpy(), (np.arange(n) >= n // 2).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(st[S.STATE].to_list()), d["states"].astype(np.float32))
    assert st[S.EE_POS].null_count() == n
    assert Dataset.open(tmp_path / "ds").read(S.EPISODES)[S.SUCCESS].to_list() == [None]  # no label source


def test_missing_key_lists_keys(tmp_path):
    write_robomimic(tmp_path / "x.hdf5", lengths=(5,), success=("demo_0",), failed=())
    m = parse_mapping({**ROBOMIMIC, "fields": {**ROBOMIMIC["fields"], "ee_pos": "obs/eef_pos"}})
    (_p, cause), = ingest([tmp_path / "x.hdf5"], tmp_path / "ds", m).bad
    assert "key 'obs/eef_pos' is not in data/demo_0" in cause and "obs/robot0_eef_pos" in cause


def test_corrupt_hdf5_is_reported(tmp_path):
    (tmp_path / "bad.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)
    (_p, cause), = ingest([tmp_path / "bad.hdf5"], tmp_path / "ds", parse_mapping(ROBOMIMIC)).bad
    assert "bad.hdf5" in cause and "not a readable HDF5 file" in cause


def test_inspect_hdf5(tmp_path):
    write_robomimic(tmp_path / "x.hdf5")
    info = inspect_path(tmp_path / "x.hdf5")
    assert info["notes"]["demos"] == 3
    assert ("obs/robot0_eef_pos", "float64[12, 3]") in info["fields"]
    assert "success (2)" in info["notes"]["masks"]


def test_bad_selector(tmp_path):
    write_robomimic(tmp_path / "x.hdf5", lengths=(5,), success=(), failed=())
    m = parse_mapping({"fields": {"state": "states", "action": "actions.x"}})
    (_p, cause), = ingest([tmp_path / "x.hdf5"], tmp_path / "ds", m).bad
    assert "bad field path 'actions.x': after the key only [i] or [start:stop] may follow" in cause
    # An unbalanced selector is the mapping's mistake whatever the file: refused when the mapping is read.
    with pytest.raises(CarfError, match=r"\[fields\] action: bad field path 'actions\[0:2': unbalanced"):
        parse_mapping({"fields": {"state": "states", "action": "actions[0:2"}})
