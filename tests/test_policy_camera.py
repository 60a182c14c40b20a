"""The policy's camera data (carf_train.camera, issue 29): frames decoded once, each step row's frame,
and one clear error for a missing camera or frames too sparse for the control rate."""

from __future__ import annotations

import polars as pl
import pytest
import torch
from dataset_factory import make_dataset

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_train.camera import load_camera


def test_frames_decoded_once_and_each_row_sees_its_latest_frame(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=12, camera="front", camera_every=3)
    steps = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP]).sort(S.EPISODE_ID, S.STEP, descending=[False, True])
    frames, row = load_camera(tmp_path / "ds", "front", steps, size=8)
    assert frames.dtype == torch.uint8 and frames.shape == (3 * 4, 3, 8, 8)
    stored = ds.read(S.frames_table("front"))
    fstep = stored[S.STEP].to_numpy()
    feid = stored[S.EPISODE_ID].to_list()
    for (eid, step), r in zip(steps.iter_rows(), row.tolist(), strict=True):
        assert feid[r] == eid and fstep[r] == step - step % 3  # the latest frame at or before the step
    # the red channel of tiny_jpeg(step) carries the frame's step: decoded, not left encoded
    assert abs(int(frames[row[steps[S.STEP].to_list().index(9)], 0].float().mean()) - 9) <= 2


def test_a_missing_camera_names_the_cameras_there_are(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=1, n_failed=0, num_steps=6, camera="front")
    steps = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP])
    with pytest.raises(CarfError, match=r"no camera 'wrist' in this dataset \(cameras: front\)"):
        load_camera(tmp_path / "ds", "wrist", steps, size=8)


def test_frames_too_sparse_for_the_control_rate_are_one_clear_error(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_success=2, n_failed=0, num_steps=30, camera="front", camera_every=10)
    steps = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP])
    with pytest.raises(CarfError, match=r"step 9 is 9 steps from the frame it would see \(at most 5\)") as e:
        load_camera(tmp_path / "ds", "front", steps, size=8)
    assert "success/ep_000" in str(e.value) and "too sparse" in str(e.value)
    frames, row = load_camera(tmp_path / "ds", "front", steps, size=8, max_gap=9)
    assert frames.shape[0] == 6
    fr = ds.read(S.frames_table("front"))
    ds.write(S.frames_table("front"), fr.filter(pl.col(S.EPISODE_ID) != "success/ep_001").to_arrow())
    with pytest.raises(CarfError, match="episode has no camera frame") as e:
        load_camera(tmp_path / "ds", "front", steps, size=8, max_gap=9)
    assert "success/ep_001" in str(e.value)
