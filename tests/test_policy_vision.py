"""The visuomotor policy (issue 29): `carf train --camera` and `carf eval` on a camera run.

Image batches (shapes, each observed step's frame, the proprioceptive state normalised), the encoder's
gradient through the flow loss, augmentation off at evaluation, the success sub-batch the same for every
method, eval's frames encoded as the training frames were, a state run's config unchanged, a tiny train +
eval end to end on real `carf sim record` MCAPs, a real robomimic-style HDF5 without a simulator, and the
camera errors as one line."""

from __future__ import annotations

import json
import os
import subprocess

import h5py
import numpy as np
import polars as pl
import pytest
import torch
from dataset_factory import make_dataset
from train_factory import add_curated, make_camera_dataset
from typer.testing import CliRunner

os.environ.setdefault("MUJOCO_GL", "egl")

from carf_cli.app import app  # noqa: E402
from carf_data.core import schema as S  # noqa: E402
from carf_data.core.errors import CarfError  # noqa: E402
from carf_data.core.store import Dataset  # noqa: E402
from carf_train.camera import encode_like, frame_codec  # noqa: E402
from carf_train.chunks import load_chunks  # noqa: E402
from carf_train.config import make_config  # noqa: E402
from carf_train.train import FlowModel, _sub_batch, train  # noqa: E402

torch.set_num_threads(1)
SIZE = 16  # recorded and decoded frame size of the sim dataset
TINY = ["--hidden", "32", "--blocks", "1", "--batch-size", "8", "--fail-batch-size", "4"]


@pytest.fixture(scope="module")
def cam_ds(tmp_path_factory):
    """pick_lift recorded by `carf sim record` (JPEG frames at 10 Hz of a 20 Hz control) and ingested."""
    return make_camera_dataset(tmp_path_factory.mktemp("cam") / "ds", n_success=3, n_failed=1, image_size=SIZE)


def test_image_batches_carry_each_observed_steps_frame_and_the_proprio_state(tmp_path):
    ds = add_curated(make_dataset(tmp_path / "ds", n_success=2, n_failed=1, num_steps=24, camera="front",
                                  camera_every=3))
    data = load_chunks(ds.path, horizon=4, n_obs=2, cameras=("front",), image_size=8)
    assert data.cameras == ("front",) and data.image_size == 8
    # the factory's mapping names no [fields] proprio: the whole state, said once
    assert data.proprio_columns == list(range(6)) and len(data.warnings) == 1 and "proprio" in data.warnings[0]
    idx = torch.tensor([0, 5, len(data) - 1])
    b = data.batch(idx)
    im = b["images"]["front"]
    assert im.shape == (3, 2, 3, 8, 8) and im.dtype == torch.uint8
    steps = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP]).sort(S.EPISODE_ID, S.STEP)[S.STEP].to_numpy()
    for i, chunk in enumerate(idx.tolist()):
        for j, row in enumerate(data.obs_index[chunk].tolist()):
            step = int(steps[row])
            # tiny_jpeg(step) carries its step in the red channel: the latest frame at or before the step
            assert abs(float(im[i, j, 0].float().mean()) - (step - step % 3)) <= 2
    assert b["obs"].shape == (3, 2 * 6)


def test_the_camera_policy_sees_the_proprio_columns_normalised(cam_ds):
    data = load_chunks(cam_ds.path, horizon=8, n_obs=2, cameras=("front",))
    assert data.proprio_columns == [0, 1, 2, 3] and data.warnings == []  # `carf sim record` names the carriage
    assert data.image_size == SIZE and data.state_dim == 4 and data.full_state_dim == 14
    assert data.camera_info["front"]["every"] == 2  # 10 Hz frames, 20 Hz control
    full = load_chunks(cam_ds.path, horizon=8, n_obs=2)
    torch.testing.assert_close(data.states, full.states[:, :4])  # the whole state's statistics, then cut
    ok = full.states[: int((full.cls == 0).sum())]
    assert abs(float(full.states.mean())) < 1.0 and ok.shape[1] == 14


def test_the_encoder_learns_through_the_flow_loss_and_sees_frames_as_recorded_at_eval(cam_ds):
    cfg = make_config(method="success_only", hidden=32, blocks=1, cameras=("front",), image_size=SIZE)
    data = load_chunks(cam_ds.path, horizon=cfg.horizon, n_obs=cfg.n_obs, cameras=("front",))
    model = FlowModel(cfg, data.n_obs * data.state_dim, data.action_dim)
    b = _sub_batch(data, torch.arange(6), torch.Generator().manual_seed(0))
    assert b["shift"].shape == (6, 1, 2, 2)
    # The FiLM layers start as the identity modulation (zero weights), so the first step's gradient
    # reaches the conditioning only through them; from the second step on it reaches the encoder.
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        loss, _, _ = model(b)
        loss.backward()
        opt.step()
    enc = model.vision.encoders["front"]
    assert enc.conv[0].weight.grad is not None and enc.conv[0].weight.grad.abs().sum() > 0
    assert enc.keypoints.log_temperature.grad is not None
    # train(): the shift moves the frames; eval(): the frame as recorded, whatever shift the batch holds
    other = {**b, "shift": torch.zeros_like(b["shift"])}
    assert not torch.equal(model.observe(b), model.observe(other))
    model.eval()
    a = model.observe(b)
    assert torch.equal(a, model.observe(other)) and torch.equal(a, model.observe({**b, "shift": None}))


def test_the_success_sub_batch_is_the_same_for_every_method_with_a_camera(cam_ds, tmp_path):
    """Common random numbers survive the camera: success_only's first loss is carf's L_suc (same weights,
    batches, noise, flow times and shifts; the failed sub-batch draws from its own streams)."""
    first = {}
    for method in ("success_only", "carf"):
        cfg = make_config(method=method, steps=1, hidden=32, blocks=1, batch_size=8, fail_batch_size=4,
                          cameras=("front",))
        r = train(cam_ds.path, tmp_path / method, cfg)
        first[method] = r.metrics[0]["L_suc"]
    assert first["success_only"] == first["carf"]


def test_eval_encodes_a_rendered_frame_exactly_as_the_recorder_did(cam_ds):
    from carf_train.sim.recorder import RecordConfig, encode_jpeg

    stored = cam_ds.read(S.frames_table("front"))[S.IMAGE][0]
    codec = frame_codec(stored)
    assert codec["format"] == "JPEG" and codec["size"] == [SIZE, SIZE]
    img = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    assert encode_like(img, codec) == encode_jpeg(img, RecordConfig().jpeg_quality)  # same bytes
    assert encode_like(img, codec) != encode_jpeg(img, 95)


def test_a_state_run_config_reads_as_before():
    """cameras / image_size stay out of config.json without a camera: a state run's configuration (which
    the experiment compares against its records) does not change."""
    d = json.loads(make_config().to_json())
    assert "cameras" not in d and "image_size" not in d
    v = json.loads(make_config(cameras=("front",), image_size=32).to_json())
    assert v["cameras"] == ["front"] and v["image_size"] == 32 and set(v) - set(d) == {"cameras", "image_size"}
    with pytest.raises(CarfError, match="needs --camera"):
        make_config(image_size=32)


def test_train_and_eval_a_camera_policy_end_to_end(cam_ds, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    r = runner.invoke(app, ["train", str(cam_ds.path), "--method", "carf", "--camera", "front", "--steps", "3",
                            "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    assert "cameras: front at 16 px" in r.output and "warning" not in r.output
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["cameras"] == ["front"] and cfg["image_size"] == SIZE
    assert cfg["extra"]["vision"]["proprio_columns"] == [0, 1, 2, 3] and cfg["extra"]["state_dim"] == 14
    assert cfg["extra"]["vision"]["cameras"]["front"]["codec"]["size"] == [SIZE, SIZE]

    r = runner.invoke(app, ["eval", str(run), "--task", "pick_lift", "--episodes", "2", "--batch-envs", "2",
                            "--record", "1"])
    assert r.exit_code == 0, r.output
    res = json.loads((run / "eval" / "pick_lift_seed0.json").read_text())
    assert res["episodes"] == 2 and res["timing"]["render_s"] > 0 and res["timing"]["policy_s"] > 0

    import io

    from PIL import Image
    from rerun.chunk import RrdReader

    chunks = list(RrdReader(res["recording"]).stream().to_chunks())
    cam = [c for c in chunks if str(c.entity_path) == "/rollouts/episode_000/camera"]
    assert sum(c.num_rows for c in cam) == res["episode_steps"][0]  # one frame per step: what the policy saw
    assert Image.open(io.BytesIO(_first_recorded_frame(res["recording"]))).size == (SIZE, SIZE)


def test_camera_errors_reach_the_cli_as_one_line(tmp_path):
    ds = add_curated(make_dataset(tmp_path / "ds", n_success=2, n_failed=0, num_steps=30, camera="front",
                                  camera_every=10))
    for cam, expect in (("wrist", "no camera 'wrist' in this dataset (cameras: front)"),
                        ("front", "is 9 steps from the frame it would see (at most 5)")):
        r = subprocess.run(["carf", "train", str(ds.path), "--camera", cam, "--steps", "1", *TINY,
                            "--out", str(tmp_path / "run")], capture_output=True, text=True,
                           env={**os.environ, "COLUMNS": "400"})
        assert r.returncode == 2 and expect in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1  # one line
    assert not (tmp_path / "run").exists()


def _write_robomimic_with_images(path, lengths=(14, 12, 10)):
    """A robomimic-layout HDF5 written with h5py: joint and gripper state, end effector, a 12 x 12 agent
    view with a bright square that moves with the end effector, success / failure masks."""
    with h5py.File(path, "w") as f:
        for i, n in enumerate(lengths):
            g = f.create_group(f"data/demo_{i}")
            t = np.arange(n)[:, None]
            img = np.zeros((n, 12, 12, 3), np.uint8)
            for k in range(n):
                img[k, 2 + k % 8: 4 + k % 8, 3:6] = 255
            g.create_dataset("obs/robot0_joint_pos", data=np.sin(0.1 * t + np.arange(7) + i))
            g.create_dataset("obs/robot0_gripper_qpos", data=np.hstack([0.04 - 0.001 * t, -(0.04 - 0.001 * t)]))
            g.create_dataset("obs/object", data=np.cos(0.2 * t + np.arange(10)))
            g.create_dataset("obs/robot0_eef_pos", data=0.01 * t + np.array([i, 0.5, 1.0]))
            g.create_dataset("obs/agentview_image", data=img)
            wrist = np.zeros((n, 12, 12, 3), np.uint8)  # the second camera: brighter as the gripper closes
            wrist[..., 1] = (255 * np.linspace(0, 1, n))[:, None, None].astype(np.uint8)
            g.create_dataset("obs/robot0_eye_in_hand_image", data=wrist)
            g.create_dataset("actions", data=np.hstack([np.cos(0.1 * t + np.arange(6)), np.where(t < n // 2, -1.0, 1.0)]))
            g.attrs["num_samples"] = n
        f.create_dataset("mask/success", data=np.array([b"demo_0", b"demo_1"]))
        f.create_dataset("mask/failed", data=np.array([b"demo_2"]))


def _robomimic_dataset(tmp_path, cameras: dict[str, str], name: str = "ds"):
    """``_write_robomimic_with_images`` ingested with joint + gripper state and ``cameras`` ({name: HDF5 key}),
    curated; returns its folder."""
    from carf_data.ingest.mapping import parse_mapping
    from carf_data.ingest.stage import ingest

    (tmp_path / "rec").mkdir(exist_ok=True)
    _write_robomimic_with_images(tmp_path / "rec" / "lift.hdf5")
    mapping = parse_mapping({
        "source": {"task": "lift", "fps": 20},
        "fields": {"state": ["obs/robot0_joint_pos", "obs/robot0_gripper_qpos[0:1]"], "action": "actions",
                   "gripper": "obs/robot0_gripper_qpos[0]"},
        "gripper": {"open": 0.04, "closed": 0.0},
        "cameras": cameras,
        "labels": {"success": ["mask"]},
    })
    assert ingest([tmp_path / "rec"], tmp_path / name, mapping).bad == []
    add_curated(Dataset.open(tmp_path / name))
    return tmp_path / name


def _first_recorded_frame(recording) -> bytes:
    """The first camera frame of rollout 0 in a `carf eval --record` recording, as stored (PNG bytes)."""
    from rerun.chunk import RrdReader

    cam = [c for c in RrdReader(recording).stream().to_chunks() if str(c.entity_path) == "/rollouts/episode_000/camera"]
    batch = cam[0].to_record_batch()
    blob = batch.column(next(i for i, n in enumerate(batch.schema.names) if "blob" in n.lower()))[0]
    return bytes(np.asarray(blob.values.flatten(), np.uint8)) if hasattr(blob, "values") else bytes(blob)


def test_a_camera_policy_trains_on_a_real_robot_format_without_a_simulator(tmp_path):
    from carf_data.ingest.mapping import parse_mapping
    from carf_data.ingest.stage import ingest

    (tmp_path / "rec").mkdir()
    _write_robomimic_with_images(tmp_path / "rec" / "lift.hdf5")
    mapping = parse_mapping({
        "source": {"task": "lift", "fps": 20},
        "fields": {"state": ["obs/robot0_joint_pos", "obs/robot0_gripper_qpos[0:1]", "obs/object"],
                   "proprio": ["obs/robot0_joint_pos", "obs/robot0_gripper_qpos[0:1]"], "action": "actions",
                   "gripper": "obs/robot0_gripper_qpos[0]", "ee_pos": "obs/robot0_eef_pos"},
        "gripper": {"open": 0.04, "closed": 0.0, "action_index": -1, "action_open": -1.0, "action_closed": 1.0},
        "cameras": {"agentview": "obs/agentview_image"},
        "labels": {"success": ["mask"]},
    })
    assert ingest([tmp_path / "rec"], tmp_path / "ds", mapping).bad == []
    add_curated(Dataset.open(tmp_path / "ds"))
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(tmp_path / "ds"), "--method", "carf", "--camera", "agentview",
                                 "--steps", "2", "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["image_size"] == 12 and cfg["extra"]["vision"]["proprio_columns"] == list(range(8))  # no object
    assert cfg["extra"]["state_dim"] == 18 and (run / "model.safetensors").is_file()
    from carf_train.evaluate import Policy

    p = Policy(run)  # what `carf eval` loads: it plans from 18-D states and 12-pixel frames
    chunk = p.plan(torch.zeros(3, 2, 18), images={"agentview": torch.zeros(3, 2, 3, 12, 12, dtype=torch.uint8)})
    assert chunk.shape == (3, cfg["horizon"], 7) and torch.isfinite(chunk).all()


def test_two_cameras_train_and_plan_from_both(tmp_path):
    """`--camera` twice: the policy encodes both views (one encoder each, recorded in the run's config) and
    plans only when given both."""
    from carf_train.evaluate import Policy

    ds = _robomimic_dataset(tmp_path, {"agentview": "obs/agentview_image", "wrist": "obs/robot0_eye_in_hand_image"})
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(ds), "--method", "carf", "--camera", "agentview",
                                 "--camera", "wrist", "--steps", "2", "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["cameras"] == ["agentview", "wrist"] and set(cfg["extra"]["vision"]["cameras"]) == {"agentview", "wrist"}
    p = Policy(run)
    views = {c: torch.zeros(2, 2, 3, 12, 12, dtype=torch.uint8) for c in ("agentview", "wrist")}
    x0 = torch.randn(2, cfg["horizon"], 7, generator=torch.Generator().manual_seed(0))
    chunk = p.plan(torch.zeros(2, 2, 8), x0, images=views)
    assert chunk.shape == (2, cfg["horizon"], 7) and torch.isfinite(chunk).all()
    assert torch.equal(p.plan(torch.zeros(2, 2, 8), x0, images=views), chunk)  # same noise, same plan
    views["wrist"] = torch.full_like(views["wrist"], 255)  # the second view reaches the plan
    assert not torch.equal(p.plan(torch.zeros(2, 2, 8), x0, images=views), chunk)
    with pytest.raises(KeyError, match="wrist"):  # a view it was trained on is missing
        p.plan(torch.zeros(2, 2, 8), images={"agentview": views["agentview"]})


def test_a_two_camera_sim_run_is_evaluated_from_both_cameras(tmp_path):
    """pick_lift recorded with its front and wrist cameras, trained on both: `carf eval` renders both (the
    recording shows them side by side, as the policy saw them); a run whose camera the task does not have
    (the robomimic run's agentview) is one line naming the task's cameras."""
    ds = make_camera_dataset(tmp_path / "ds", n_success=2, n_failed=1, image_size=SIZE, cameras=("front", "wrist"))
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(ds.path), "--method", "carf", "--camera", "front", "--camera", "wrist",
                                 "--steps", "2", "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["eval", str(run), "--task", "pick_lift", "--episodes", "2", "--batch-envs", "2",
                                 "--record", "1"])
    assert r.exit_code == 0, r.output
    res = json.loads((run / "eval" / "pick_lift_seed0.json").read_text())
    assert res["episodes"] == 2 and res["timing"]["render_s"] > 0

    import io

    from PIL import Image

    view = np.asarray(Image.open(io.BytesIO(_first_recorded_frame(res["recording"]))))
    assert view.shape == (SIZE, 2 * SIZE, 3)  # front | wrist
    assert np.abs(view[:, :SIZE].astype(int) - view[:, SIZE:]).mean() > 5  # two different views

    rds = _robomimic_dataset(tmp_path, {"agentview": "obs/agentview_image"}, name="rds")
    r = CliRunner().invoke(app, ["train", str(rds), "--method", "carf", "--camera", "agentview",
                                 "--steps", "1", "--out", str(tmp_path / "rrun"), *TINY])
    assert r.exit_code == 0, r.output
    r = subprocess.run(["carf", "eval", str(tmp_path / "rrun"), "--task", "pick_lift", "--episodes", "1"],
                       capture_output=True, text=True, env={**os.environ, "COLUMNS": "400"})
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert "task pick_lift renders front, wrist, not agentview" in r.stderr, r.stderr


def test_a_lerobot_camera_dataset_trains_a_camera_policy(tmp_path):
    """A LeRobot v3 folder with an image feature (carf's export, the layout lerobot 0.4.4 reads:
    tests/test_export_lerobot_judge.py) ingested back and trained from its camera."""
    from export_factory import make_scored
    from test_export_lerobot import ROUND_TRIP_MAPPING

    from carf_data.export import lerobot as L
    from carf_data.ingest.mapping import loads_mapping
    from carf_data.ingest.stage import ingest

    src = make_scored(tmp_path / "src", n_success=3, n_failed=2, num_steps=40, changes=(20,))
    L.export_lerobot(src, tmp_path / "lr", L.ExportConfig())
    assert ingest([tmp_path / "lr"], tmp_path / "ds", loads_mapping(ROUND_TRIP_MAPPING)).bad == []
    add_curated(Dataset.open(tmp_path / "ds"))
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(tmp_path / "ds"), "--method", "success_only", "--camera", "front",
                                 "--steps", "2", "--out", str(run), *TINY])
    assert r.exit_code == 0, r.output
    assert json.loads((run / "config.json").read_text())["cameras"] == ["front"]


def test_every_method_trains_with_a_camera(tmp_path):
    """The camera changes the observation, not the methods: each of them trains a step on a point-mass
    dataset with `scores` (all_data, cgfm, ra_bc), `curated` and carf_soft's stored thresholds, and a
    camera whose frames show the point."""
    import pyarrow as pa
    from dataset_factory import tiny_jpeg
    from train_factory import make_train_dataset

    from carf_train.config import METHODS

    ds = make_train_dataset(tmp_path / "pm", n_success=3, n_failed=2, steps=30)
    st = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP, S.STATE]).filter(pl.col(S.STEP) % 2 == 0)
    ds.write(S.frames_table("front"), pa.table({
        S.EPISODE_ID: st[S.EPISODE_ID].to_list(), S.STEP: pa.array(st[S.STEP].to_numpy(), pa.int32()),
        S.TIMESTAMP_NS: pa.array(st[S.STEP].to_numpy().astype(np.int64) * 50_000_000, pa.int64()),
        S.MEDIA_TYPE: ["image/jpeg"] * len(st), S.IMAGE: [tiny_jpeg(int(255 * s[0])) for s in st[S.STATE].to_list()]}))
    ds.record_stage("score", {"thresholds": {"point_mass": {"tau1": 0.05, "tau2": -0.05}}}, "fp")
    for method in METHODS:
        cfg = make_config(method=method, steps=2, hidden=16, blocks=1, batch_size=4, fail_batch_size=4,
                          cameras=("front",))
        r = train(ds.path, tmp_path / method, cfg)
        assert r.steps == 2 and np.isfinite(r.metrics[-1]["loss"]), method
        assert json.loads((tmp_path / method / "config.json").read_text())["image_size"] == 8
