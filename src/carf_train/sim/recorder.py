"""Record simulated episodes as ROS 2 MCAP files, the way a real rig's ``ros2 bag record`` would.

One file per episode, written with ``mcap_ros2.writer``; per control step, all at the same log time
``BASE_TIME_NS + step * period`` (no wall clock, so the same seed gives the same bytes):

| topic | type | content |
| --- | --- | --- |
| ``/carf/state`` | std_msgs/msg/Float32MultiArray | the task's state vector |
| ``/carf/action`` | std_msgs/msg/Float32MultiArray | the action applied at this step |
| ``/gripper/joint_states`` | sensor_msgs/msg/JointState | name ["gripper"], position [opening, m] |
| ``/ee_pose`` | geometry_msgs/msg/PoseStamped | end-effector position, frame "world" |
| ``/camera/<name>/image/compressed`` | sensor_msgs/msg/CompressedImage | JPEG, every ``image_every`` steps, per camera |

The cameras are ``RecordConfig.cameras`` (``carf sim record --camera``): ``front`` by default, and ``wrist``, the
carf tasks' eye-in-hand camera (``mjcf.CAMERAS``); each is mapped under its name in ``[cameras]``.

and a metadata record ``carf`` with task, success, failure_mode, failure_step, seed (strings).
Successes go to ``DIR/success/``, failures to ``DIR/failure/``; ``DIR/mapping.toml`` tells
``carf ingest`` how to read them.

**Natural failures** (``record(..., n_natural=N)``, ``carf sim record --natural N``): episodes of a
near-miss expert (``ExpertConfig.grasp_sigma`` / ``place_sigma``: each grasp and place point off by
a Gaussian error, as a hurried teleoperator) that fail by themselves; only the failing ones are kept,
with failure_mode ``natural``. Their failure step is detected where it can be: the first of
``LOST_HOLD_STEPS`` consecutive steps in which the plan expects the object in the gripper (lift,
transport, place) and the object is not held (a grasp that missed or slipped); a failure that shows
no such step (a placement that misses the goal) is kept with no failure step. MetaWorld's reactive
policies have no plan to compare with: their natural failures carry no failure step.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from carf_data.core import outputs
from carf_data.core.errors import CarfError
from carf_train.sim import mjcf
from carf_train.sim.failures import EPISODE_MODES, KEYPOINT_KINDS, FailureConfig

NATURAL = "natural"  # failure_mode of a near-miss expert's own failures
LOST_HOLD_STEPS = 3  # consecutive steps without the expected object in the gripper that mark a natural failure

BASE_TIME_NS = 1_700_000_000_000_000_000  # a fixed epoch for every recording (2023-11-14)
METADATA_NAME = "carf"
STATE_TOPIC = "/carf/state"
ACTION_TOPIC = "/carf/action"
GRIPPER_TOPIC = "/gripper/joint_states"
EE_TOPIC = "/ee_pose"
SIM_CAMERA = "front"  # the dataset's name for a task's default camera (MetaWorld's only one)


def camera_topic(camera: str) -> str:
    """The MCAP topic of a camera's frames."""
    return f"/camera/{camera}/image/compressed"


CAMERA_TOPIC = camera_topic(SIM_CAMERA)

_SEP = "\n" + "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
# The ROS 2 message definitions, concatenated with their dependencies as rosbag2 writes them.
MSGDEFS = {
    "std_msgs/msg/Float32MultiArray": _SEP.join([
        "MultiArrayLayout layout\nfloat32[] data",
        "MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset",
        "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride",
    ]),
    "sensor_msgs/msg/JointState": _SEP.join([
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort",
        _HEADER, _TIME,
    ]),
    "geometry_msgs/msg/PoseStamped": _SEP.join([
        "std_msgs/Header header\nPose pose",
        _HEADER, _TIME,
        "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation",
        "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z",
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    ]),
    "sensor_msgs/msg/CompressedImage": _SEP.join([
        "std_msgs/Header header\nstring format\nuint8[] data",
        _HEADER, _TIME,
    ]),
}


@dataclass(frozen=True)
class RecordConfig:
    """Defaults of ``carf sim record`` (the CLI reads them from here)."""

    seed: int = 0
    images: bool = True
    image_size: int = 96
    image_hz: float = 10.0
    jpeg_quality: int = 70
    noise: float | None = None  # expert action noise; None: the expert's default
    failure_kinds: tuple[str, ...] = ()  # empty: every kind the task supports, in turn
    failure: FailureConfig = FailureConfig()
    cameras: tuple[str, ...] = (SIM_CAMERA,)  # recorded when images is on: the task's `cameras` (mjcf.CAMERAS)
    max_tries: int = 5  # seeds tried per episode before giving up (expert miss / failure that succeeded)
    natural_grasp_sigma: float = 0.012  # m: the near-miss expert's grasp-point error (std per horizontal axis)
    natural_place_sigma: float = 0.02  # m: its place-point error
    natural_max_tries: int = 50  # seeds tried per natural failure (most near-miss episodes still succeed)


@dataclass
class Episode:
    """What one simulated episode produced, step by step (arrays of length num_steps)."""

    task: str
    seed: int
    control_hz: float
    states: np.ndarray  # (T, state_dim) float32
    actions: np.ndarray  # (T, action_dim) float32
    gripper: np.ndarray  # (T,) raw opening, m
    ee_pos: np.ndarray  # (T, 3)
    success: bool
    failure_mode: str | None = None
    failure_step: int | None = None
    images: dict[str, dict[int, bytes]] = field(default_factory=dict)  # camera -> step -> JPEG

    @property
    def num_steps(self) -> int:
        return len(self.states)


def failure_kinds_for(task_name: str, keypoint: bool = False) -> tuple[str, ...]:
    """The failure kinds a task's expert can suffer by default (``keypoint``: with its keypoint
    perturbations, which are recorded only when named)."""
    if task_name.startswith("metaworld/"):
        from carf_train.sim.metaworld_tasks import MetaWorldExpert

        expert = MetaWorldExpert
    else:
        from carf_train.sim.experts import EXPERTS

        expert = EXPERTS[task_name]
    return (*expert.failure_kinds, *(getattr(expert, "keypoint_kinds", ()) if keypoint else ()))


def run_episode(task, task_name: str, seed: int, failure: str | None = None, config: RecordConfig = RecordConfig(),
                render: bool = False) -> Episode:
    """Run the scripted expert (with ``failure`` injected, if given) from the scene of ``seed``.

    Without a failure the episode ends when the expert's plan is done; with one it runs to the
    task's time limit (``continue``) or ``stop_after`` steps past the failure (``stop``).
    ``failure="natural"``: the near-miss expert, nothing injected; in ``continue`` mode it runs to the
    time limit, in ``stop`` mode until ``stop_after`` steps past a detected failure (or its plan's end).
    A keypoint perturbation (``failures.KEYPOINT_KINDS``, near-success by design) in ``stop`` mode runs
    to the time limit all the same, so that its outcome is the task's own, and is then cut
    ``stop_after`` steps past the failure: a perturbation that would have recovered is no failure."""
    from carf_train.sim.experts import ExpertConfig, make_expert

    fc = config.failure
    if fc.mode not in EPISODE_MODES:
        raise ValueError(f"unknown episode mode {fc.mode!r}; choose from {', '.join(EPISODE_MODES)}")
    natural = failure == NATURAL
    ec = ExpertConfig(grasp_sigma=config.natural_grasp_sigma, place_sigma=config.natural_place_sigma) \
        if natural else None
    expert = make_expert(task_name, np.random.default_rng([seed, 1]), noise=config.noise,
                         failure=None if natural else failure, failure_config=fc, config=ec)
    lost = 0  # natural: consecutive steps without the object the plan expects in the gripper
    natural_step: int | None = None
    every = max(1, round(task.control_hz / config.image_hz))
    states, actions, grip, ee = [], [], [], []
    images: dict[str, dict[int, bytes]] = {c: {} for c in config.cameras} if render else {}
    state = task.reset(seed)
    for t in range(task.max_steps):
        if render and t % every == 0:
            for c in images:
                images[c][t] = encode_jpeg(task.render(c), config.jpeg_quality)
        action = expert.act(task)
        states.append(state)
        actions.append(action)
        grip.append(task.gripper())
        ee.append(task.ee_pos())
        state = task.step(action)
        if natural and natural_step is None:
            obj = expert.holding()
            lost = lost + 1 if obj is not None and not task._held(obj) else 0
            if lost >= LOST_HOLD_STEPS:
                natural_step = t + 1 - LOST_HOLD_STEPS
        failure_step = natural_step if natural else expert.failure_step
        if expert.done and (failure is None or natural and fc.mode == "stop"):
            break  # a success ends with the plan; a natural failure in stop mode with no step detected too
        if failure is not None and fc.mode == "stop" and failure_step is not None \
                and t + 1 >= failure_step + fc.stop_after and failure not in KEYPOINT_KINDS:
            break
    success = task.success()
    if failure in KEYPOINT_KINDS and fc.mode == "stop" and expert.failure_step is not None:
        cut = expert.failure_step + fc.stop_after
        states, actions, grip, ee = states[:cut], actions[:cut], grip[:cut], ee[:cut]
        images = {c: {k: v for k, v in frames.items() if k < cut} for c, frames in images.items()}
    return Episode(
        task=task_name, seed=seed, control_hz=task.control_hz,
        states=np.asarray(states, np.float32), actions=np.asarray(actions, np.float32),
        gripper=np.asarray(grip, np.float64), ee_pos=np.asarray(ee, np.float64),
        success=success, failure_mode=failure, failure_step=natural_step if natural else expert.failure_step,
        images=images,
    )


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": frame}


def _multiarray(v: np.ndarray, label: str) -> dict:
    return {"layout": {"dim": [{"label": label, "size": len(v), "stride": len(v)}], "data_offset": 0},
            "data": v.tolist()}


def write_mcap(path: str | os.PathLike, ep: Episode) -> None:
    """Write one episode as a ROS 2 MCAP (atomically: a temporary name, then a rename)."""
    from mcap_ros2.writer import Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    period = round(1e9 / ep.control_hz)
    with open(tmp, "wb") as f:
        w = Writer(f)
        sch = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        f32, js, pose, img = (sch["std_msgs/msg/Float32MultiArray"], sch["sensor_msgs/msg/JointState"],
                              sch["geometry_msgs/msg/PoseStamped"], sch["sensor_msgs/msg/CompressedImage"])
        for t in range(ep.num_steps):
            ts = BASE_TIME_NS + t * period
            w.write_message(STATE_TOPIC, f32, _multiarray(ep.states[t], "state"), log_time=ts, publish_time=ts, sequence=t)
            w.write_message(ACTION_TOPIC, f32, _multiarray(ep.actions[t], "action"), log_time=ts, publish_time=ts,
                            sequence=t)
            w.write_message(GRIPPER_TOPIC, js, {"header": _header(ts, "gripper"), "name": ["gripper"],
                                                "position": [float(ep.gripper[t])], "velocity": [], "effort": []},
                            log_time=ts, publish_time=ts, sequence=t)
            x, y, z = (float(v) for v in ep.ee_pos[t])
            w.write_message(EE_TOPIC, pose, {"header": _header(ts, "world"), "pose": {
                "position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
                log_time=ts, publish_time=ts, sequence=t)
            for cam, frames in ep.images.items():
                if t in frames:
                    w.write_message(camera_topic(cam), img, {"header": _header(ts, f"camera_{cam}"), "format": "jpeg",
                                                             "data": frames[t]}, log_time=ts, publish_time=ts, sequence=t)
        w.add_metadata(METADATA_NAME, {
            "task": ep.task,
            "success": "true" if ep.success else "false",
            "failure_mode": ep.failure_mode or "",
            "failure_step": "" if ep.failure_step is None else str(int(ep.failure_step)),
            "seed": str(int(ep.seed)),
            "control_hz": repr(float(ep.control_hz)),
        })
        w.finish()
    os.replace(tmp, path)


MAPPING_TOML = """# How `carf ingest` reads the recordings of `carf sim record` (see docs/mapping.md).
[source]
format = "mcap"

[clock]
topic = "{state}"
max_staleness_ms = 200

[fields]
state = {state_fields}
{roles}action = "{action}.data"
gripper = "{gripper}.position[0]"
ee_pos = ["{ee}.pose.position.x", "{ee}.pose.position.y", "{ee}.pose.position.z"]

[gripper]
open = {open}
closed = {closed}
action_index = -1
action_open = -1.0
action_closed = 1.0

{cameras}[labels]
success = ["metadata", "path"]
metadata_name = "{meta}"
success_pattern = "(^|/)success/"
failure_pattern = "(^|/)fail(ure|ed)?/"
"""


def write_mapping(out_dir: str | os.PathLike, images: bool = True, gripper_open: float = mjcf.OPEN,
                  gripper_closed: float = mjcf.CLOSED, state_fields: list[tuple[int, int, str | None]] | None = None,
                  cameras: tuple[str, ...] = RecordConfig.cameras) -> Path:
    """Write ``mapping.toml`` beside the recordings (its [cameras], one line per camera, only with images).
    ``state_fields`` (the task's ``state_fields()``): the state is mapped part by part, and the parts
    with a role are named under ``proprio`` and ``objects`` (the same state either way)."""
    if state_fields:
        spec = [f"{STATE_TOPIC}.data[{a}:{b}]" for a, b, _ in state_fields]
        quoted = lambda specs: "[" + ", ".join(f'"{s}"' for s in specs) + "]"  # noqa: E731
        state = quoted(spec)
        roles = "".join(f"{key} = {quoted([s for s, f in zip(spec, state_fields, strict=True) if f[2] == role])}\n"
                        for key, role in (("proprio", "proprio"), ("objects", "object"))
                        if any(f[2] == role for f in state_fields))
    else:
        state, roles = f'"{STATE_TOPIC}.data"', ""
    cams = "[cameras]\n" + "".join(f'{c} = "{camera_topic(c)}"\n' for c in cameras) + "\n" if images else ""
    text = MAPPING_TOML.format(cameras=cams, state_fields=state, roles=roles, state=STATE_TOPIC, action=ACTION_TOPIC,
                               gripper=GRIPPER_TOPIC, ee=EE_TOPIC, meta=METADATA_NAME, open=gripper_open,
                               closed=gripper_closed)
    path = Path(out_dir) / "mapping.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@dataclass
class RecordSummary:
    paths: list[Path]
    tried: int = 0  # episodes simulated
    expert_misses: int = 0  # expert episodes that failed the success check (not kept)
    failures_that_succeeded: int = 0  # injected failures that still passed (not kept)
    natural_tried: int = 0  # near-miss episodes simulated
    natural_kept: int = 0  # ... that failed (kept)
    natural_with_step: int = 0  # ... of which a failure step was detected


def record(task_name: str, n_success: int, n_failures: int, out_dir: str | os.PathLike,
           config: RecordConfig = RecordConfig(), on_episode: Callable[[Path], None] | None = None,
           n_natural: int = 0) -> RecordSummary:
    """Record ``n_success`` expert episodes, ``n_failures`` injected failures and ``n_natural`` natural
    failures (the near-miss expert's own, see the module docstring) of a task.

    Kept episodes really pass / fail the success check (their labels are ground truth): an expert
    miss or a failure that succeeded anyway is dropped and the next seed is tried, at most
    ``max_tries`` per episode (``natural_max_tries`` for a natural failure). Success i uses seeds from
    ``seed + i``, failure j from ``seed + 100_000 + j``, natural failure k from ``seed + 200_000 + k``
    (then ``+ 1_000_000`` per retry), so adding episodes keeps earlier files.
    """
    from carf_train.sim import make_task

    kinds = tuple(config.failure_kinds) or failure_kinds_for(task_name)
    unsupported = set(kinds) - set(failure_kinds_for(task_name, keypoint=True))
    if unsupported:
        raise ValueError(f"task {task_name!r} has no failure {sorted(unsupported)}; it supports "
                         f"{', '.join(failure_kinds_for(task_name, keypoint=True))}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CarfError("is a file, not a folder for the recordings", path=str(out), hint="pass another --out")
    task = make_task(task_name, render=config.images, image_size=config.image_size)
    try:
        missing = [c for c in config.cameras if c not in task.cameras] if config.images else []
        if missing or config.images and not config.cameras:  # before anything is written
            raise CarfError(f"task {task_name} has no camera {', '.join(missing) or '(none named)'}",
                            hint=f"name its cameras: {', '.join(task.cameras)}")
        target = outputs.claim(out, "sim record", "--out")  # new, empty or carf's recordings: never a user's folder
        summary = RecordSummary(paths=[])
        jobs = [(f"success/{task_name}_{i:04d}.mcap", config.seed + i, None) for i in range(n_success)]
        jobs += [(f"failure/{task_name}_{j:04d}_{kinds[j % len(kinds)]}.mcap", config.seed + 100_000 + j, kinds[j % len(kinds)])
                 for j in range(n_failures)]
        jobs += [(f"failure/{task_name}_{k:04d}_{NATURAL}.mcap", config.seed + 200_000 + k, NATURAL)
                 for k in range(n_natural)]
        outputs.begin(target, [rel for rel, _, _ in jobs] + ["mapping.toml"])
        for rel, seed0, kind in jobs:
            # a near miss (natural, or a keypoint perturbation) often still succeeds: more seeds
            tries = config.natural_max_tries if kind == NATURAL or kind in KEYPOINT_KINDS else config.max_tries
            for attempt in range(tries):
                seed = seed0 + attempt * 1_000_000
                ep = run_episode(task, task_name, seed, kind, config, render=config.images)
                summary.tried += 1
                summary.natural_tried += kind == NATURAL
                if ep.success == (kind is None):
                    break
                if kind is None:
                    summary.expert_misses += 1
                elif kind != NATURAL:
                    summary.failures_that_succeeded += 1
            else:
                want = "successful" if kind is None else f"failing {kind}"
                hint = ("lower --noise" if kind is None else "raise the near-miss sigmas" if kind == NATURAL
                        else "use --mode stop or other --failure-kinds")
                raise CarfError(f"{task_name}: no {want} episode in {tries} seeds from {seed0}",
                                path=str(out / rel), hint=hint)
            if kind == NATURAL:
                summary.natural_kept += 1
                summary.natural_with_step += ep.failure_step is not None
            path = out / rel
            write_mcap(path, ep)
            summary.paths.append(path)
            if on_episode is not None:
                on_episode(path)
    finally:
        task.close()
    write_mapping(out, images=config.images, gripper_open=task.gripper_open, gripper_closed=task.gripper_closed,
                  state_fields=task.state_fields(), cameras=config.cameras)
    outputs.finish(target, [p.relative_to(out).as_posix() for p in summary.paths] + ["mapping.toml"])
    return summary
