"""`carf train` under `torchrun --nproc-per-node 2`: two real processes, DDP over gloo on CPU."""

import csv
import json
import os
import shutil
import subprocess

import pytest
import torch
from safetensors.torch import load_file
from train_factory import make_train_dataset

torch.set_num_threads(1)


@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun not on PATH")
def test_train_runs_data_parallel_under_torchrun(tmp_path):
    ds = make_train_dataset(tmp_path / "pm", n_success=4, n_failed=2)
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = ["torchrun", "--standalone", "--nproc-per-node", "2", "--no-python", "carf", "train", str(ds.path),
           "--method", "carf", "--out", str(run), "--epochs", "2", "--hidden", "32", "--blocks", "1",
           "--batch-size", "16"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("trained carf") == 1  # rank 0 alone reports
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["extra"]["world_size"] == 2
    assert cfg["extra"]["replica_spread"] == 0.0  # gradients were averaged: both replicas hold the same weights
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == 2 and all(float(r["loss"]) > 0 for r in rows)
    raw = load_file(str(run / "model_last.safetensors"))
    assert all(torch.isfinite(v).all() for v in raw.values())


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun not on PATH")
def test_a_camera_policy_trains_data_parallel_under_torchrun(tmp_path):
    from train_factory import make_camera_dataset

    ds = make_camera_dataset(tmp_path / "cam", n_success=3, n_failed=1, image_size=16)
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = ["torchrun", "--standalone", "--nproc-per-node", "2", "--no-python", "carf", "train", str(ds.path),
           "--method", "carf", "--camera", "front", "--out", str(run), "--steps", "3", "--hidden", "32",
           "--blocks", "1", "--batch-size", "8"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["extra"]["world_size"] == 2 and cfg["cameras"] == ["front"]
    assert cfg["extra"]["replica_spread"] == 0.0  # the encoders' gradients were averaged too
    raw = load_file(str(run / "model_last.safetensors"))
    assert any(k.startswith("vision.encoders.front.") for k in raw)
