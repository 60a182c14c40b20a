"""MuJoCo tasks, scripted experts, failure injection and the MCAP recorder (own tasks, any mujoco >= 3.3)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from carf_data.core.errors import CarfError  # noqa: E402
from carf_train.sim import (  # noqa: E402
    TASKS,
    make_task,
    mjcf,  # noqa: E402
)
from carf_train.sim.failures import FailureConfig  # noqa: E402
from carf_train.sim.recorder import (  # noqa: E402
    ACTION_TOPIC,
    CAMERA_TOPIC,
    EE_TOPIC,
    GRIPPER_TOPIC,
    STATE_TOPIC,
    RecordConfig,
    failure_kinds_for,
    record,
    run_episode,
    write_mapping,
    write_mcap,
)


def _rollout(name: str, seed: int, failure: str | None = None, mode: str = "continue"):
    task = make_task(name)
    cfg = RecordConfig(images=False, failure=FailureConfig(mode=mode))
    return task, run_episode(task, name, seed, failure, cfg)


@pytest.mark.parametrize("name", TASKS)
def test_interface(name):
    task = make_task(name)
    s = task.reset(3)
    assert s.dtype == np.float32 and s.shape == (task.state_dim,)
    np.testing.assert_array_equal(task.reset(3), s)  # same seed, same scene
    assert not np.array_equal(task.reset(4), s)
    s2 = task.step(np.zeros(task.action_dim, np.float32))
    assert s2.shape == (task.state_dim,) and task.action_dim == 4
    np.testing.assert_allclose(s2[:3], task.ee_pos(), atol=1e-6)
    assert s2[3] == pytest.approx(task.gripper(), abs=1e-6)
    assert abs(task.gripper() - mjcf.OPEN) < 2e-3  # starts open
    assert task.max_steps > 0 and task.control_hz > 0 and task.num_subtasks >= 2
    with pytest.raises(ValueError):
        task.step(np.array([np.nan, 0, 0, 0]))


def test_action_moves_the_end_effector_and_closes_the_gripper():
    task = make_task("pick_lift")
    task.reset(0)
    start = task.ee_pos()
    for _ in range(5):
        task.step(np.array([0.01, 0.0, 0.0, 1.0], np.float32))
    moved = task.ee_pos() - start
    assert 0.03 < moved[0] < 0.06 and abs(moved[1]) < 0.005  # ~5 x 1 cm along x
    assert task.gripper() < 0.005  # closed on nothing


@pytest.mark.parametrize("name", TASKS)
def test_expert_succeeds_with_k_long_subtasks(name):
    """The expert succeeds; its gripper changes split the episode into the task's K subtasks, each
    well over the labeler's t0 = 30 steps."""
    for seed in range(3):
        task, ep = _rollout(name, seed)
        assert ep.success, f"{name} expert failed on seed {seed}"
        assert ep.num_steps < task.max_steps
        closed = ep.gripper < mjcf.OPEN / 2
        edges = np.flatnonzero(np.diff(closed.astype(int))) + 1
        assert len(edges) + 1 == task.num_subtasks
        assert np.diff(np.concatenate([[0], edges, [ep.num_steps]])).min() > 35


@pytest.mark.parametrize("name,kind", [(n, k) for n in TASKS for k in failure_kinds_for(n)])
def test_each_failure_fails(name, kind):
    task, ep = _rollout(name, 11, kind)
    assert not ep.success and ep.failure_mode == kind
    assert ep.failure_step is not None and 0 <= ep.failure_step < ep.num_steps
    assert ep.num_steps == task.max_steps  # continue mode runs to the time limit


def test_stop_mode_ends_soon_after_the_failure():
    task, ep = _rollout("pick_lift", 5, "slip", mode="stop")
    assert ep.num_steps == ep.failure_step + FailureConfig().stop_after
    assert not ep.success


def test_recording_reads_back_and_is_deterministic(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    cfg = RecordConfig(images=True, image_size=32)
    summary = record("pick_lift", 1, 1, tmp_path / "a", cfg)
    record("pick_lift", 1, 1, tmp_path / "b", cfg)
    for p in summary.paths:
        q = tmp_path / "b" / p.relative_to(tmp_path / "a")
        assert p.read_bytes() == q.read_bytes()  # same seed, same bytes
    assert (tmp_path / "a" / "mapping.toml").exists()
    fail = [p for p in summary.paths if p.parent.name == "failure"][0]

    # the simulator's own values for that episode
    task = make_task("pick_lift", render=True, image_size=32)
    ep = run_episode(task, "pick_lift", 100_000, "no_grasp", cfg, render=True)
    with open(fail, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["carf"]
        msgs: dict[str, list] = {}
        for schema, channel, message, ros in reader.iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append((message.log_time, schema.name, ros))
    assert meta["task"] == "pick_lift" and meta["success"] == "false" and meta["failure_mode"] == "no_grasp"
    assert meta["failure_step"] == str(ep.failure_step) and meta["seed"] == "100000"
    assert len(msgs[STATE_TOPIC]) == len(msgs[ACTION_TOPIC]) == len(msgs[GRIPPER_TOPIC]) == ep.num_steps
    np.testing.assert_array_equal(np.array([m[2].data for m in msgs[STATE_TOPIC]], np.float32), ep.states)
    np.testing.assert_array_equal(np.array([m[2].data for m in msgs[ACTION_TOPIC]], np.float32), ep.actions)
    np.testing.assert_allclose([m[2].position[0] for m in msgs[GRIPPER_TOPIC]], ep.gripper)
    assert msgs[GRIPPER_TOPIC][0][2].name == ["gripper"] and msgs[GRIPPER_TOPIC][0][1] == "sensor_msgs/msg/JointState"
    pose = msgs[EE_TOPIC][7][2]
    assert pose.header.frame_id == "world"
    np.testing.assert_allclose([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z], ep.ee_pos[7])
    times = [m[0] for m in msgs[STATE_TOPIC]]
    assert times == [m[0] for m in msgs[ACTION_TOPIC]] and np.all(np.diff(times) == 50_000_000)
    imgs = msgs[CAMERA_TOPIC]
    assert len(imgs) == len(range(0, ep.num_steps, 2)) and imgs[0][2].format == "jpeg"
    assert bytes(imgs[0][2].data) == ep.images["front"][0] and bytes(imgs[0][2].data[:2]) == b"\xff\xd8"


def test_the_wrist_camera_is_recorded_beside_the_front_one_and_mapped(tmp_path):
    """`--camera front --camera wrist`: a topic and a [cameras] line per camera, the same steps for both; the
    wrist camera moves with the end effector (its view changes as the carriage moves, the front one's geometry
    does not); the default records and maps the front camera alone, as before; an unknown camera is refused
    before anything is written."""
    import tomllib
    from mcap.reader import make_reader

    from carf_train.sim.recorder import camera_topic

    cfg = RecordConfig(image_size=24, image_hz=10.0, cameras=("front", "wrist"))
    summary = record("pick_lift", 1, 0, tmp_path / "two", cfg)
    with open(summary.paths[0], "rb") as f:
        topics: dict[str, list] = {}
        for _, channel, message in make_reader(f).iter_messages():
            topics.setdefault(channel.topic, []).append(message.log_time)
    assert CAMERA_TOPIC == "/camera/front/image/compressed"  # the front camera's topic, as every recording has it
    assert topics[camera_topic("wrist")] == topics[CAMERA_TOPIC] and len(topics[CAMERA_TOPIC]) > 3
    cams = tomllib.loads((tmp_path / "two" / "mapping.toml").read_text())["cameras"]
    assert cams == {"front": CAMERA_TOPIC, "wrist": camera_topic("wrist")}
    assert list(tomllib.loads(write_mapping(tmp_path / "one").read_text())["cameras"]) == ["front"]

    task = make_task("pick_lift", render=True, image_size=24)
    task.reset(0)
    front0, wrist0 = task.render("front"), task.render("wrist")
    assert front0.shape == wrist0.shape == (24, 24, 3) and np.abs(front0.astype(int) - wrist0).mean() > 5
    for _ in range(8):
        task.step(np.array([0.02, 0.0, 0.0, -1.0]))
    assert np.abs(task.render("wrist").astype(int) - wrist0).mean() > np.abs(task.render("front").astype(int) - front0).mean()
    with pytest.raises(ValueError, match="no camera 'side'"):
        task.render("side")
    task.close()
    with pytest.raises(CarfError, match="has no camera side"):
        record("pick_lift", 1, 0, tmp_path / "bad", RecordConfig(cameras=("side",)))
    assert not (tmp_path / "bad").exists()


def test_kept_success_labels_are_true(tmp_path):
    """A kept episode's label is ground truth: the written success flag matches the success check."""
    from mcap.reader import make_reader

    summary = record("pick_lift", 2, 0, tmp_path, RecordConfig(images=False))
    for p in summary.paths:
        with open(p, "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["carf"]
        assert meta["success"] == "true" and meta["failure_mode"] == ""


def test_write_mcap_is_atomic(tmp_path):
    _, ep = _rollout("pick_lift", 0)
    path = tmp_path / "x" / "ep.mcap"
    write_mcap(path, ep)
    assert path.exists() and not list(path.parent.glob("*.tmp"))


def test_cli_record(tmp_path):
    from typer.testing import CliRunner

    from carf_cli.app import app
    from carf_data.core.errors import CarfError

    out = tmp_path / "rec"
    r = CliRunner().invoke(app, ["sim", "record", "--task", "pick_lift", "--success", "1", "--failures", "1",
                                 "--no-images", "--mode", "stop", "--failure-kinds", "slip", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert len(list((out / "success").glob("*.mcap"))) == 1
    assert [p.name for p in (out / "failure").glob("*.mcap")] == ["pick_lift_0000_slip.mcap"]
    assert "[cameras]" not in (out / "mapping.toml").read_text()
    r = CliRunner().invoke(app, ["sim", "record", "--task", "nope", "--out", str(out)])
    assert isinstance(r.exception, CarfError) and "nope" in str(r.exception)
    r = CliRunner().invoke(app, ["sim", "record", "--task", "pick_lift", "--failure-kinds", "wrong_order",
                                 "--failures", "1", "--out", str(out)])
    assert isinstance(r.exception, CarfError) and "wrong_order" in str(r.exception)
    for bad in ("0.02,0.01", "x", "-1,0.01", "nan,0.1"):
        r = CliRunner().invoke(app, ["sim", "record", "--task", "pick_lift", "--failure-kinds", "translation",
                                     "--failures", "1", "--translation-range", bad, "--out", str(tmp_path / "r2")])
        assert isinstance(r.exception, CarfError) and "--translation-range" in str(r.exception), bad
    assert not (tmp_path / "r2").exists()
    r = CliRunner().invoke(app, ["sim", "record", "--task", "pick_lift", "--success", "0", "--failures", "1",
                                 "--no-images", "--failure-kinds", "close_late", "--translation-range", "0.01,0.02",
                                 "--out", str(tmp_path / "r3")])
    assert r.exit_code == 0, r.output
    assert [p.name for p in (tmp_path / "r3" / "failure").glob("*.mcap")] == ["pick_lift_0000_close_late.mcap"]


def test_recording_ingests_with_the_shipped_mapping(tmp_path):
    """`carf ingest` with the mapping written beside the recordings gives back the simulator's values."""
    from carf_data.core import schema as S
    from carf_data.core.store import Dataset
    from carf_data.ingest.mapping import load_mapping
    from carf_data.ingest.stage import ingest

    cfg = RecordConfig(images=True, image_size=32, failure_kinds=("slip",))
    rec = tmp_path / "rec"
    record("pick_lift", 1, 1, rec, cfg)
    report = ingest([rec], tmp_path / "ds", load_mapping(rec / "mapping.toml"))
    assert not report.bad and report.episodes_added == 2
    ds = Dataset(tmp_path / "ds")
    eps = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    steps = ds.read(S.STEPS)
    assert eps[S.SUCCESS].to_list() == [False, True]
    fail = eps.row(0, named=True)
    task = make_task("pick_lift", render=True, image_size=32)
    sim = run_episode(task, "pick_lift", 100_000, "slip", cfg, render=True)
    assert fail[S.FAILURE_MODE] == "slip" and fail[S.FAILURE_STEP] == sim.failure_step
    assert fail[S.NUM_STEPS] == sim.num_steps and fail[S.TASK] == "pick_lift"
    got = steps.filter(steps[S.EPISODE_ID] == fail[S.EPISODE_ID]).sort(S.STEP)
    np.testing.assert_array_equal(np.stack(got[S.STATE].to_numpy()), sim.states)
    np.testing.assert_array_equal(np.stack(got[S.ACTION].to_numpy()), sim.actions)
    np.testing.assert_allclose(np.stack(got[S.EE_POS].to_numpy()), sim.ee_pos, atol=1e-6)
    # the mapping's gripper convention: 0 open .. 1 closed, from the raw opening in metres
    expect = np.clip((sim.gripper - mjcf.OPEN) / (mjcf.CLOSED - mjcf.OPEN), 0, 1)
    np.testing.assert_allclose(got[S.GRIPPER].to_numpy(), expect, atol=1e-6)
    assert got[S.GRIPPER].max() > 0.5  # the grasp shows up as "closed" for the labeler
    frames = ds.read(S.frames_table("front"))
    assert frames.height == sum(len(range(0, n, 2)) for n in eps[S.NUM_STEPS].to_list())


def test_wrong_order_stacks_in_another_order():
    from carf_train.sim.sequence import ORDER

    task, ep = _rollout("sequence", 11, "wrong_order")
    z = [task.block_pos(i)[2] for i in range(3)]
    assert tuple(np.argsort(z)) != ORDER and max(z) > 0.05  # a stack, but not red-green-blue


def test_wrong_object_carries_a_distractor_to_the_bin():
    task, ep = _rollout("pick_place", 11, "wrong_object")
    assert not task.in_bin(0, task.goal) and (task.in_bin(1, task.goal) or task.in_bin(2, task.goal))


def test_no_kept_episode_in_max_tries_is_a_user_error(tmp_path):
    """An expert that cannot succeed (here: far too much action noise) ends in a CarfError naming the fix."""
    from carf_data.core.errors import CarfError

    with pytest.raises(CarfError, match="no successful episode in 2 seeds") as e:
        record("pick_lift", 1, 0, tmp_path, RecordConfig(images=False, noise=0.05, max_tries=2))
    assert "--noise" in str(e.value)
    (tmp_path / "afile").write_text("")
    with pytest.raises(CarfError, match="is a file"):
        record("pick_lift", 1, 0, tmp_path / "afile", RecordConfig(images=False))


def test_rendering_works_without_mujoco_gl_in_the_environment():
    """carf sets MUJOCO_GL itself (README): a task made with render=True renders in a process started without it."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = ("from carf_train.sim import make_task; t = make_task('pick_lift', render=True, image_size=16); "
            "t.reset(0); print(t.render().shape)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "(16, 16, 3)"


# ---- keypoint perturbations (issue 28): near-success failures at the expert's keyframes -------------
def _keypoint_kinds(name: str) -> tuple[str, ...]:
    return tuple(k for k in failure_kinds_for(name, keypoint=True) if k not in failure_kinds_for(name))


def test_keypoint_kinds_are_named_only_never_in_the_default_rotation():
    from carf_train.sim.failures import KEYPOINT_KINDS

    assert failure_kinds_for("pick_lift") == ("no_grasp", "slip", "offset")  # the recordings of the default
    assert failure_kinds_for("pick_place") == ("no_grasp", "slip", "offset", "wrong_object", "wrong_target")
    assert failure_kinds_for("sequence") == ("no_grasp", "slip", "offset", "wrong_order")
    assert set(_keypoint_kinds("pick_place")) == set(KEYPOINT_KINDS)
    assert _keypoint_kinds("pick_lift") == ("translation", "close_early", "close_late")


def test_adding_kinds_leaves_the_other_kinds_draws_as_they_were():
    """The drawn failure of an existing kind is the formula it had before the keypoint kinds existed."""
    from carf_train.sim.failures import draw_failure

    stages = ["approach", "align", "descend", "grasp", "lift", "transport", "place"]
    for kind in ("offset", "slip", "no_grasp"):
        f = draw_failure(kind, stages, np.random.default_rng(3), FailureConfig(), 2)
        rng = np.random.default_rng(3)
        eligible = [i for i, s in enumerate(stages) if s in {"offset": ("approach", "align", "descend", "lift",
                    "transport", "place"), "slip": ("lift", "transport"), "no_grasp": ("grasp",)}[kind]]
        phase, angle, r = int(rng.choice(eligible)), rng.uniform(0, 2 * np.pi), rng.uniform(0.06, 0.09)
        delay, alt = int(rng.integers(0, 11)), int(rng.integers(0, 2))
        assert (f.phase, f.offset[:2], f.delay, f.alternative) == (phase, (r * np.cos(angle), r * np.sin(angle)),
                                                                    delay, alt)


def test_translation_is_a_near_miss_of_the_stated_size():
    from carf_train.sim.failures import draw_failure

    cfg = FailureConfig()
    sizes = [np.hypot(*draw_failure("translation", ["align", "descend"], np.random.default_rng(s), cfg).offset[:2])
             for s in range(200)]
    assert cfg.translation_min <= min(sizes) and max(sizes) <= cfg.translation_max
    assert cfg.translation_max <= 0.03 < FailureConfig().offset_min  # smaller than the coarse `offset`


@pytest.mark.parametrize("name,kind", [(n, k) for n in ("pick_lift", "pick_place") for k in _keypoint_kinds(n)])
def test_each_keypoint_perturbation_is_recorded_as_a_real_failure_with_its_step(tmp_path, name, kind):
    """Kept keypoint failures fail the task's own check; a perturbation that still succeeds is dropped
    (counted), and in stop mode the outcome is the task's at its time limit, cut after the failure."""
    from carf_data.core import schema as S
    from carf_data.core.store import Dataset
    from carf_data.ingest.mapping import load_mapping
    from carf_data.ingest.stage import ingest

    cfg = RecordConfig(images=False, failure_kinds=(kind,), failure=FailureConfig(mode="stop"))
    summary = record(name, 0, 2, tmp_path / "rec", cfg)
    assert len(summary.paths) == 2
    ingest([tmp_path / "rec"], tmp_path / "ds", load_mapping(tmp_path / "rec" / "mapping.toml"))
    eps = Dataset(tmp_path / "ds").read(S.EPISODES)
    assert eps[S.SUCCESS].to_list() == [False, False]
    assert eps[S.FAILURE_MODE].to_list() == [kind, kind]
    stop = FailureConfig().stop_after
    for row in eps.iter_rows(named=True):
        assert row[S.FAILURE_STEP] is not None and row[S.NUM_STEPS] == row[S.FAILURE_STEP] + stop


def test_a_keypoint_perturbation_that_recovers_is_no_failure():
    """Small translations often still succeed: the episode's label is the task's, never assumed."""
    task = make_task("pick_lift")
    cfg = RecordConfig(images=False, failure=FailureConfig(mode="stop", translation_min=0.005, translation_max=0.006))
    outcomes = [run_episode(task, "pick_lift", s, "translation", cfg).success for s in range(6)]
    assert any(outcomes)  # a 5-6 mm shift of a keyframe is mostly absorbed by the grasp
