"""Recordings laid out the way third-party rigs hold them, written with real writers (mcap's JSON writer,
mcap_protobuf's writer): three topics at unaligned rates, a gripper reported in millimetres (larger =
more open) that chatters at the grasp, the success label in a metadata record named ``outcome`` under the
key ``result``, optionally no gripper at all, and a velocity array that can be empty.

    /arm/state      {"position": [6], "velocity": [``velocity``] (6, or 0: empty)}   at ``state_hz``
    /arm/command    {"joints": [6], "gripper": -1 open | +1 close}   at ``action_hz``
    /gripper/width  {"width_mm": 85 open .. 40 on the block}    at ``gripper_hz``

Every episode opens, closes on the block at ``CLOSE_S`` and opens again at ``OPEN_S``: K = 3. With
``bounce_s`` the width springs back open for that long, ``bounce_after_s`` after the grasp (chatter),
before it settles closed.

``write_hand_mcap`` writes a second, held-out-style layout (issue 25, item 6) with mcap_ros2's writer, whose
gripper no field name gives away:

    /arm/joint_states  sensor_msgs/JointState: position [6], velocity [6], effort [] (empty)   at 50 Hz
    /teleop/cmd        teleop_msgs/Command: joint_velocity float64[6], grip (0 open | 1 close)  at 20 Hz
    /hand/status       hand_msgs/Status: opening_mm (80 open .. the object's width, a ramp between),
                       force_limit_n (constant), temperature_c (drifting), grasp_success (1.0 while
                       the jaw rests on an object: it follows the command, but is named like an outcome)  at 30 Hz

Episode ``ep`` has ``hand_subtasks(ep)`` subtasks (2 to 5): the command switches K - 1 times, and the jaw
starts to move a few command steps later and ramps to its level at a finite speed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

T0 = 1_700_000_000_000_000_000
OPEN_MM, HELD_MM = 85.0, 40.0
CLOSE_S, OPEN_S = 1.0, 2.0

MAPPING_FIELDS = """
[fields]
state = ["/arm/state.position", "/arm/state.velocity"]
action = ["/arm/command.joints", "/arm/command.gripper"]
gripper = "/gripper/width.width_mm"

[gripper]
open = 85.0
closed = 0.0
action_index = -1
action_open = -1.0
action_closed = 1.0
"""

MAPPING_NO_GRIPPER = """
[fields]
state = "/arm/state.position"
action = "/arm/command.joints"
"""


def _times(hz: float, duration_s: float) -> np.ndarray:
    return T0 + (np.arange(int(round(duration_s * hz))) * (1e9 / hz)).astype(np.int64)


def width_at(t_s: np.ndarray, bounce_s: float = 0.0, bounce_after_s: float = 0.2) -> np.ndarray:
    """The gripper width (mm) at times ``t_s`` after the episode start."""
    closed = (t_s >= CLOSE_S) & (t_s < OPEN_S)
    if bounce_s:  # springs open, then settles closed
        closed &= ~((t_s >= CLOSE_S + bounce_after_s - 1e-9) & (t_s < CLOSE_S + bounce_after_s + bounce_s - 1e-9))
    return np.where(closed, HELD_MM, OPEN_MM)


def write_layout_mcap(path: Path, *, state_hz: float = 40.0, action_hz: float = 20.0, gripper_hz: float = 20.0,
                      duration_s: float = 3.0, bounce_s: float = 0.0, bounce_after_s: float = 0.2,
                      velocity: int = 6, gripper: bool = True,
                      outcome: str | None = "success", encoding: str = "json", ep: int = 0) -> Path:
    """One episode in the third-party layout (see the module docstring); ``encoding`` json or protobuf."""
    path.parent.mkdir(parents=True, exist_ok=True)
    streams: list[tuple[int, str, dict]] = []
    for i, t in enumerate(_times(state_hz, duration_s)):
        pos = [float(np.sin(0.1 * i + j + ep)) for j in range(6)]
        streams.append((int(t), "/arm/state", {"position": pos, "velocity": [0.1 * j for j in range(velocity)]}))
    for i, t in enumerate(_times(action_hz, duration_s)):
        ts = (t - T0) / 1e9
        cmd = 1.0 if CLOSE_S - 0.05 <= ts < OPEN_S - 0.05 else -1.0
        streams.append((int(t) + 2_000_000, "/arm/command",
                        {"joints": [float(np.cos(0.1 * i + j)) for j in range(6)], "gripper": cmd}))
    if gripper:
        gt = _times(gripper_hz, duration_s)
        for t, w in zip(gt, width_at((gt - T0) / 1e9, bounce_s, bounce_after_s), strict=True):
            streams.append((int(t) + 5_000_000, "/gripper/width", {"width_mm": float(w)}))
    streams.sort(key=lambda r: r[0])
    if encoding == "json":
        _write_json(path, streams, outcome)
    else:
        _write_protobuf(path, streams, outcome)
    return path


def _write_json(path: Path, streams: list[tuple[int, str, dict]], outcome: str | None) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="carf-tests")
        channels = {}
        for topic in dict.fromkeys(t for _, t, _ in streams):
            sid = w.register_schema(topic.strip("/").replace("/", "."), "jsonschema", b'{"type": "object"}')
            channels[topic] = w.register_channel(topic, "json", sid)
        for seq, (t, topic, msg) in enumerate(streams):
            w.add_message(channels[topic], log_time=t, publish_time=t, data=json.dumps(msg).encode(), sequence=seq)
        if outcome is not None:
            w.add_metadata("outcome", {"result": outcome, "operator": "lab"})
        w.finish()


def _proto_classes() -> dict:
    """Protobuf classes for the three topics, built from descriptors at run time (no generated code)."""
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message_factory import GetMessageClass

    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="rig_layout.proto", package="rig", syntax="proto3")
    for name, fields in (("ArmState", (("position", True), ("velocity", True))),
                         ("ArmCommand", (("joints", True), ("gripper", False))),
                         ("GripperWidth", (("width_mm", False),))):
        m = fd.message_type.add(name=name)
        for i, (field, repeated) in enumerate(fields):
            m.field.add(name=field, number=i + 1, type=F.TYPE_DOUBLE,
                        label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return {t: GetMessageClass(pool.FindMessageTypeByName(f"rig.{n}")) for t, n in
            (("/arm/state", "ArmState"), ("/arm/command", "ArmCommand"), ("/gripper/width", "GripperWidth"))}


def _write_protobuf(path: Path, streams: list[tuple[int, str, dict]], outcome: str | None) -> None:
    from mcap_protobuf.writer import Writer

    cls = _proto_classes()
    with open(path, "wb") as f:
        w = Writer(f)
        for t, topic, msg in streams:
            w.write_message(topic, cls[topic](**msg), log_time=t, publish_time=t)
        if outcome is not None:
            w.add_metadata("outcome", {"result": outcome, "operator": "lab"})
        w.finish()


# ---- the held-out-style hand layout (issue 25, item 6) ------------------------------------------------
HAND_OPEN_MM = 80.0
HAND_MSGDEFS = {
    "teleop_msgs/msg/Command": "float64[6] joint_velocity\nfloat64 grip\n",
    "hand_msgs/msg/Status": "float64 opening_mm\nfloat64 force_limit_n\nfloat32 temperature_c\nfloat64 grasp_success\n",
}


def hand_subtasks(ep: int) -> int:
    """K of episode ``ep`` of the hand layout: 2, 3, 4, 5, 2, ..."""
    return 2 + ep % 4


def hand_timeline(ep: int) -> dict:
    """The command's switch times (s), the episode's duration, the jaw's lag (s), speed (mm/s) and closed level."""
    rng = np.random.default_rng(2500 + ep)
    k = hand_subtasks(ep)
    switches, t = [], 0.8 + rng.uniform(0, 0.6)
    for _ in range(k - 1):
        switches.append(t)
        t += rng.uniform(1.2, 2.2)
    return {"switches": np.asarray(switches), "duration_s": switches[-1] + rng.uniform(1.2, 2.0),
            "lag_s": (3 + ep % 3) / 20.0, "speed_mm_s": rng.uniform(180, 320),
            "closed_mm": 3.0 if ep % 6 == 5 else rng.uniform(20, 45), "rng": rng}


def hand_opening(t_s: np.ndarray, switches: np.ndarray, lag_s: float, speed_mm_s: float, closed_mm: float) -> np.ndarray:
    """The jaw opening (mm) at ``t_s``: from HAND_OPEN_MM, it moves toward the commanded level at ``speed_mm_s``
    once ``lag_s`` has passed since the command switched (simulated in 1 ms steps)."""
    dt = 0.001
    grid = np.arange(0.0, float(np.max(t_s)) + 2 * dt, dt)
    target = np.where(np.searchsorted(switches + lag_s, grid, side="right") % 2 == 1, closed_mm, HAND_OPEN_MM)
    pos = np.empty(len(grid))
    p = HAND_OPEN_MM
    for i, goal in enumerate(target):
        p += float(np.clip(goal - p, -speed_mm_s * dt, speed_mm_s * dt))
        pos[i] = p
    return np.interp(t_s, grid, pos)


def hand_jaw(ep: int, t_s: np.ndarray, *, follows: bool = True, constant: bool = False) -> np.ndarray:
    """The jaw opening (mm, with sensor noise) of episode ``ep`` at ``t_s`` s; ``follows`` and ``constant`` as in
    ``write_hand_mcap``."""
    tl = hand_timeline(ep)
    rng, sw, dur = tl["rng"], tl["switches"], tl["duration_s"]
    jaw_sw = sw if follows else np.sort((sw + rng.uniform(0.7, 1.1, len(sw)) * rng.choice([-1, 1], len(sw))
                                         ).clip(0.3, dur - 0.5))
    opening = hand_opening(t_s, jaw_sw, tl["lag_s"], tl["speed_mm_s"], tl["closed_mm"])
    opening = np.clip(opening + rng.normal(0, 0.15, len(t_s)), 0, None)
    return np.full(len(t_s), HAND_OPEN_MM) if constant else opening


def write_hand_mcap(path: Path, ep: int = 0, *, follows: bool = True, constant: bool = False) -> Path:
    """Episode ``ep`` of the hand layout (module docstring). ``follows=False``: the jaw still switches between two
    levels, but at times of its own (the command's switches shifted by seconds); ``constant``: the jaw reports
    HAND_OPEN_MM throughout (a status that is not streamed)."""
    from ingest_fixtures import MSGDEFS
    from mcap_ros2.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    tl = hand_timeline(ep)
    sw, dur = tl["switches"], tl["duration_s"]
    streams: list[tuple[int, str, dict]] = []
    for i, t in enumerate(_times(50.0, dur)):
        q = [float(0.4 * np.sin(0.02 * i + j + ep)) for j in range(6)]
        streams.append((int(t), "/arm/joint_states", {
            "header": {"stamp": {"sec": int(t // 1_000_000_000), "nanosec": int(t % 1_000_000_000)}, "frame_id": "base"},
            "name": [f"joint{j + 1}" for j in range(6)], "position": q,
            "velocity": [float(0.008 * np.cos(0.02 * i + j + ep)) for j in range(6)], "effort": []}))
    for i, t in enumerate(_times(20.0, dur)):
        ts = (t - T0) / 1e9
        grip = float(np.searchsorted(sw, ts, side="right") % 2)
        streams.append((int(t) + 1_000_000, "/teleop/cmd", {
            "joint_velocity": [float(0.4 * np.cos(0.02 * 2.5 * i + j + ep)) for j in range(6)], "grip": grip}))
    ht = _times(30.0, dur)
    opening = hand_jaw(ep, (ht - T0) / 1e9, follows=follows, constant=constant)
    for i, (t, w) in enumerate(zip(ht, opening, strict=True)):
        held = float(tl["closed_mm"] > 10 and w < tl["closed_mm"] + 1.0)  # the hand's own grasp flag: an outcome
        streams.append((int(t) + 3_000_000, "/hand/status", {
            "opening_mm": float(w), "force_limit_n": 40.0, "temperature_c": float(31.0 + 0.02 * i + 0.1 * ep),
            "grasp_success": held}))
    streams.sort(key=lambda r: r[0])
    with open(path, "wb") as f:
        w = Writer(f)
        sch = {"/arm/joint_states": w.register_msgdef("sensor_msgs/msg/JointState", MSGDEFS["sensor_msgs/msg/JointState"]),
               "/teleop/cmd": w.register_msgdef("teleop_msgs/msg/Command", HAND_MSGDEFS["teleop_msgs/msg/Command"]),
               "/hand/status": w.register_msgdef("hand_msgs/msg/Status", HAND_MSGDEFS["hand_msgs/msg/Status"])}
        for t, topic, msg in streams:
            w.write_message(topic, sch[topic], msg, log_time=t, publish_time=t)
        w.finish()
    return path


# ---- the hand layout in formats without timestamps (HDF5, Zarr, RLDS, LeRobot v2.1) -------------------
# One step per control period at ``fps``: the joints, the command (6 joint velocities + grip, 0 open | 1 close) and the
# jaw's opening in mm (``hand_jaw``), under a name no gripper pattern matches. Failed episodes: ``ep % 6 == 5``.
def hand_steps(ep: int, fps: float, *, follows: bool = True) -> dict[str, np.ndarray]:
    """Episode ``ep`` of the hand layout sampled at ``fps``: joint_pos (n, 6), action (n, 7), opening_mm (n,)."""
    tl = hand_timeline(ep)
    t = np.arange(int(round(tl["duration_s"] * fps))) / fps
    i = np.arange(len(t))[:, None]
    grip = (np.searchsorted(tl["switches"], t, side="right") % 2).astype(np.float64)
    return {"joint_pos": 0.4 * np.sin(0.02 * 50 / fps * i + np.arange(6) + ep),
            "action": np.hstack([0.4 * np.cos(0.05 * 20 / fps * i + np.arange(6) + ep), grip[:, None]]),
            "opening_mm": hand_jaw(ep, t, follows=follows)}


def hand_success(ep: int) -> bool:
    return ep % 6 != 5


def write_hand_hdf5(path: Path, episodes: int, *, follows: bool = True) -> Path:
    """A robomimic-style file: data/demo_N/{actions, obs/joint_pos, obs/hand_opening_mm (n, 1)} at 20 Hz, and
    mask/success, mask/failed."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for ep in range(episodes):
            v = hand_steps(ep, 20.0, follows=follows)
            g = f.create_group(f"data/demo_{ep}")
            g.create_dataset("actions", data=v["action"])
            g.create_dataset("obs/joint_pos", data=v["joint_pos"])
            g.create_dataset("obs/hand_opening_mm", data=v["opening_mm"][:, None])
        for name, ok in (("success", True), ("failed", False)):
            f.create_dataset(f"mask/{name}", data=np.array([f"demo_{e}".encode() for e in range(episodes)
                                                            if hand_success(e) == ok]))
    return path


def write_hand_zarr(path: Path, episodes: int, *, follows: bool = True) -> Path:
    """A diffusion_policy-style replay buffer at 10 Hz whose data/state holds the joints and, last, the opening (the
    gripper is one column of the state), and a labels.csv beside it."""
    import zarr

    eps = [hand_steps(ep, 10.0, follows=follows) for ep in range(episodes)]
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    state = np.concatenate([np.hstack([v["joint_pos"], v["opening_mm"][:, None]]) for v in eps]).astype(np.float32)
    action = np.concatenate([v["action"] for v in eps]).astype(np.float32)
    for k, a in (("state", state), ("action", action)):
        root.require_group("data").create_array(k, shape=a.shape, chunks=(100, a.shape[1]), dtype=a.dtype)[:] = a
    root.require_group("meta").create_array("episode_ends", shape=(episodes,), dtype="i8")[:] = np.cumsum(
        [len(v["action"]) for v in eps])
    (path.parent / "labels.csv").write_text("episode_index,success\n" + "".join(
        f"{e},{str(hand_success(e)).lower()}\n" for e in range(episodes)))
    return path


def _tfds(kind: str, dtype: str = "float32", shape: tuple[int, ...] = ()) -> dict:
    if kind == "text":
        return {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}
    dims = {"dimensions": [str(d) for d in shape]} if shape else {}
    return {"pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
            "tensor": {"dtype": dtype, "encoding": "none", "shape": dims}}


def _tfds_dict(features: dict) -> dict:
    return {"pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
            "featuresDict": {"features": features}}


def write_hand_rlds(folder: Path, episodes: int, *, follows: bool = True) -> Path:
    """A TFDS builder folder (features.json, dataset_info.json, one shard, carf's own TFRecord framing and
    tf.train.Example encoding) at 15 Hz: steps/action float32[7], steps/observation/joint_pos float64[6],
    steps/observation/hand_opening_mm float32 (a scalar), episode_metadata/file_path under success/ or failure/."""
    from carf_data.ingest.sources import rlds_records as R

    folder.mkdir(parents=True, exist_ok=True)
    steps = _tfds_dict({"action": _tfds("tensor", "float32", (7,)), "is_first": _tfds("tensor", "bool"),
                        "is_last": _tfds("tensor", "bool"), "language_instruction": _tfds("text"),
                        "observation": _tfds_dict({"joint_pos": _tfds("tensor", "float64", (6,)),
                                                   "hand_opening_mm": _tfds("tensor", "float32")})})
    features = _tfds_dict({"episode_metadata": _tfds_dict({"file_path": _tfds("text")}),
                           "steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                                     "sequence": {"feature": steps, "length": "-1"}}})
    (folder / "features.json").write_text(json.dumps(features))
    (folder / "dataset_info.json").write_text(json.dumps({
        "name": "hand_rlds", "version": "1.0.0", "fileFormat": "tfrecord",
        "splits": [{"name": "train", "shardLengths": [str(episodes)],
                    "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"}]}))
    records = []
    for ep in range(episodes):
        v = hand_steps(ep, 15.0, follows=follows)
        n = len(v["action"])
        outcome = "success" if hand_success(ep) else "failure"
        records.append(R.encode_example({
            "steps/action": ("float", v["action"].reshape(-1).tolist()),
            "steps/observation/joint_pos": ("float", v["joint_pos"].reshape(-1).tolist()),
            "steps/observation/hand_opening_mm": ("float", v["opening_mm"].tolist()),
            "steps/is_first": ("int64", [int(i == 0) for i in range(n)]),
            "steps/is_last": ("int64", [int(i == n - 1) for i in range(n)]),
            "steps/language_instruction": ("bytes", [b"hand the part over"] * n),
            "episode_metadata/file_path": ("bytes", [f"/data/hand/{outcome}/ep_{ep:02d}/trajectory.h5".encode()])}))
    (folder / "hand_rlds-train.tfrecord-00000-of-00001").write_bytes(b"".join(R.frame(r) for r in records))
    return folder


DROID_IMAGE = (180, 320, 3)  # DROID's camera frames, as its features.json gives them


def write_droid_layout(folder: Path, episodes: int) -> Path:
    """A TFDS builder folder with DROID's feature layout (the names, dtypes and shapes of the DROID release's
    features.json, as its documentation prints it): steps/observation/{gripper_position float64[1],
    cartesian_position float64[6], joint_position float64[7], exterior_image_1_left / wrist_image_left jpeg
    180x320}, steps/action float64[7] (6 joint velocities + the gripper position), steps/action_dict/*, three
    language instructions and their 512-d embeddings, reward / discount / is_first / is_last / is_terminal,
    episode_metadata/{file_path, recording_folderpath}: success from .../success/... or .../failure/...; the values
    are the hand layout's at 15 Hz (the gripper position 0 open .. 1 closed, following action[6])."""
    import io

    from PIL import Image

    from carf_data.ingest.sources import rlds_records as R

    folder.mkdir(parents=True, exist_ok=True)
    image = {"pythonClassName": "tensorflow_datasets.core.features.image_feature.Image",
             "image": {"shape": {"dimensions": [str(d) for d in DROID_IMAGE]}, "dtype": "uint8",
                       "encodingFormat": "jpeg"}}
    obs = {"gripper_position": _tfds("tensor", "float64", (1,)), "cartesian_position": _tfds("tensor", "float64", (6,)),
           "joint_position": _tfds("tensor", "float64", (7,)), "exterior_image_1_left": image, "wrist_image_left": image}
    act = {k: _tfds("tensor", "float64", (n,)) for k, n in (("gripper_position", 1), ("cartesian_velocity", 6),
                                                           ("cartesian_position", 6), ("gripper_velocity", 1),
                                                           ("joint_position", 7), ("joint_velocity", 7))}
    steps = {"is_terminal": _tfds("tensor", "bool"), "is_last": _tfds("tensor", "bool"),
             "is_first": _tfds("tensor", "bool"), "observation": _tfds_dict(obs), "action_dict": _tfds_dict(act),
             "discount": _tfds("tensor", "float32"), "reward": _tfds("tensor", "float32"),
             "action": _tfds("tensor", "float64", (7,)),
             **{f"language_instruction{s}": _tfds("text") for s in ("", "_2", "_3")},
             **{f"language_embedding{s}": _tfds("tensor", "float32", (512,)) for s in ("", "_2", "_3")}}
    features = _tfds_dict({"steps": {"pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                                     "sequence": {"feature": _tfds_dict(steps), "length": "-1"}},
                           "episode_metadata": _tfds_dict({"recording_folderpath": _tfds("text"),
                                                           "file_path": _tfds("text")})})
    (folder / "features.json").write_text(json.dumps(features))
    (folder / "dataset_info.json").write_text(json.dumps({
        "name": "droid", "version": "1.0.0", "fileFormat": "tfrecord",
        "splits": [{"name": "train", "shardLengths": [str(episodes)],
                    "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"}]}))

    def jpeg(level: int) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(np.full(DROID_IMAGE, level, np.uint8)).save(buf, format="JPEG")
        return buf.getvalue()

    records = []
    for ep in range(episodes):
        v = hand_steps(ep, 15.0)
        n = len(v["action"])
        closed = 1.0 - (v["opening_mm"] - v["opening_mm"].min()) / max(np.ptp(v["opening_mm"]), 1e-9)
        cart = np.hstack([0.3 * np.sin(0.05 * np.arange(n)[:, None] + np.arange(6) + ep)])
        joints = np.hstack([v["joint_pos"], 0.1 * np.ones((n, 1))])
        outcome = "success" if hand_success(ep) else "failure"
        where = f"gs://xembodiment_data/r2d2/r2d2-data-full/LAB/{outcome}/2023-07-0{ep % 9 + 1}/ep_{ep:03d}"
        frames = [jpeg(10 * (i % 20)) for i in range(n)]
        records.append(R.encode_example({
            "steps/observation/gripper_position": ("float", closed.tolist()),
            "steps/observation/cartesian_position": ("float", cart.reshape(-1).tolist()),
            "steps/observation/joint_position": ("float", joints.reshape(-1).tolist()),
            "steps/observation/exterior_image_1_left": ("bytes", frames),
            "steps/observation/wrist_image_left": ("bytes", frames),
            "steps/action": ("float", v["action"].reshape(-1).tolist()),
            **{f"steps/action_dict/{k}": ("float", np.zeros(n * m).tolist())
               for k, m in (("gripper_position", 1), ("cartesian_velocity", 6), ("cartesian_position", 6),
                            ("gripper_velocity", 1), ("joint_position", 7), ("joint_velocity", 7))},
            "steps/is_first": ("int64", [int(i == 0) for i in range(n)]),
            "steps/is_last": ("int64", [int(i == n - 1) for i in range(n)]),
            "steps/is_terminal": ("int64", [int(i == n - 1) for i in range(n)]),
            "steps/reward": ("float", [float(i == n - 1 and outcome == "success") for i in range(n)]),
            "steps/discount": ("float", [1.0] * n),
            **{f"steps/language_instruction{s}": ("bytes", [b"put the marker in the cup"] * n) for s in ("", "_2", "_3")},
            **{f"steps/language_embedding{s}": ("float", np.zeros(n * 512).tolist()) for s in ("", "_2", "_3")},
            "episode_metadata/file_path": ("bytes", [f"{where}/trajectory.h5".encode()]),
            "episode_metadata/recording_folderpath": ("bytes", [f"{where}/recordings/MP4".encode()])}))
    (folder / "droid-train.tfrecord-00000-of-00001").write_bytes(b"".join(R.frame(r) for r in records))
    return folder
