"""The scorer's camera (carf score --camera): frames decoded from real JPEGs, the frame each step sees,
and a scorer with an image encoder trained, saved and reloaded from safetensors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import polars as pl
import pytest
import torch
from dataset_factory import make_dataset, tiny_jpeg
from score_factory import make_labelled
from typer.testing import CliRunner

from carf_cli.app import app
from carf_data.core import frames as camera
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.score import scorer
from carf_data.score.config import IMAGE_SIZE

torch.set_num_threads(1)
runner = CliRunner()


def test_decode_gives_small_rgb_arrays_of_the_encoded_colour():
    out = camera.decode([tiny_jpeg(200, size=96), tiny_jpeg(10, size=64)], size=8)
    assert out.shape == (2, 3, 8, 8) and out.dtype == np.uint8
    assert abs(int(out[0, 0].mean()) - 200) < 8 and abs(int(out[1, 0].mean()) - 10) < 8  # red channel
    assert out[:, 1:].max() < 12  # green and blue stay dark


def test_each_step_sees_the_latest_frame_at_or_before_it_else_the_first():
    steps = pl.DataFrame({S.EPISODE_ID: ["a"] * 6 + ["b"] * 3, S.STEP: [5, 0, 1, 2, 3, 4, 0, 1, 2]})
    frames = pl.DataFrame({S.EPISODE_ID: ["b", "a", "a", "b"], S.STEP: [0, 1, 4, 2]})
    # a: frames at 1 (row 1) and 4 (row 2); b: at 0 (row 0) and 2 (row 3).
    assert camera.step_frames(steps, frames).tolist() == [2, 1, 1, 1, 1, 2, 0, 0, 3]
    with pytest.raises(CarfError, match="no camera frame"):
        camera.step_frames(steps, frames.filter(pl.col(S.EPISODE_ID) == "a"))


def test_score_with_a_camera_trains_saves_and_reloads_the_encoder(tmp_path):
    path = tmp_path / "ds"
    make_labelled(path, n_success=4, n_failed=2, num_steps=60, changes=(30,), camera="front")
    res = runner.invoke(app, ["score", str(path), "--camera", "front", "--epochs", "1", "--hidden", "32"])
    assert res.exit_code == 0, res.output
    cfg = json.loads((path / "scorer" / "config.json").read_text())
    assert cfg["image_size"] == IMAGE_SIZE and cfg["camera"] == "front"
    model, _ = scorer.load(path / "scorer")
    assert model.encoder is not None
    ds = Dataset.open(path)
    assert ds.stage("score")["config"]["camera"] == "front"
    # The frames reach the prediction: other frames, other progress.
    from carf_data.score import bank as score_bank

    bank, _ = score_bank.build(ds, ds.read(S.EPISODES), True, 16, camera_name="front")
    data = bank.data(np.arange(len(bank.seq)) < 50)
    dark = dataclasses.replace(data, images=np.zeros_like(data.images))
    assert not np.allclose(scorer.predict(model, data), scorer.predict(model, dark))
    # Reused while nothing changed; a camera that is not there is one line.
    ds.drop(S.SCORES)
    res = runner.invoke(app, ["score", str(path), "--camera", "front", "--epochs", "1", "--hidden", "32"])
    assert res.exit_code == 0 and "reused the trained scorer" in res.output, res.output
    res = runner.invoke(app, ["score", str(path), "--camera", "top", "--epochs", "1", "--hidden", "32"])
    assert res.exit_code == 2 and "no camera 'top'" in res.stderr and "front" in res.stderr


def test_an_episode_without_frames_is_a_one_line_error(tmp_path):
    path = tmp_path / "ds"
    make_dataset(path, n_success=3, n_failed=1, num_steps=40, changes=(20,), camera="front")
    ds = Dataset.open(path)
    fr = ds.read(S.frames_table("front"))
    ds.write(S.frames_table("front"), fr.filter(pl.col(S.EPISODE_ID) != "success/ep_001").to_arrow())
    runner.invoke(app, ["label", str(path), "--variants", "1"])
    res = runner.invoke(app, ["score", str(path), "--camera", "front", "--epochs", "1", "--hidden", "16"])
    assert res.exit_code == 2 and "success/ep_001" in res.stderr and "no camera frame" in res.stderr
    assert "Traceback" not in res.output
