"""Real recordings for the ingest tests and benchmark: ROS 2 MCAP via mcap_ros2's writer (the topics of
the simulator's contract), JSON and protobuf MCAP via mcap's writer, HDF5 via h5py, LeRobot v3 via pyarrow.

Values are deterministic functions of (episode, step), so tests compare what ingest wrote against them.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

HEADER = """std_msgs/Header header
"""
_HEADER_DEFS = """
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
MSGDEFS = {
    "std_msgs/msg/Float32MultiArray": """std_msgs/MultiArrayLayout layout
float32[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
""",
    "sensor_msgs/msg/JointState": HEADER + """string[] name
float64[] position
float64[] velocity
float64[] effort""" + _HEADER_DEFS,
    "geometry_msgs/msg/PoseStamped": HEADER + """geometry_msgs/Pose pose""" + _HEADER_DEFS + """================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
""",
    "sensor_msgs/msg/CompressedImage": HEADER + """string format
uint8[] data""" + _HEADER_DEFS,
    "sensor_msgs/msg/Image": HEADER + """uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data""" + _HEADER_DEFS,
}

RIG_MAPPING = """
[source]
format = "mcap"

[clock]
topic = "/carf/state"
max_staleness_ms = 200

[fields]
state  = "/carf/state.data"
action = "/carf/action.data"
gripper = "/gripper/joint_states.position[0]"
ee_pos = ["/ee_pose.pose.position.x", "/ee_pose.pose.position.y", "/ee_pose.pose.position.z"]

[gripper]
open = 0.04
closed = 0.0
action_index = -1
action_open = -1.0
action_closed = 1.0

[cameras]
front = "/camera/front/image/compressed"

[labels]
success = ["metadata", "path"]
metadata_name = "carf"
success_pattern = "(^|/)success/"
failure_pattern = "(^|/)fail(ure|ed)?/"
csv = "labels.csv"
"""

T0 = 1_700_000_000_000_000_000


def state_of(ep: int, n: int, dim: int) -> np.ndarray:
    t = np.arange(n)[:, None]
    return (np.sin(0.01 * t * (np.arange(dim) + 1) + ep) * (1 + 0.1 * np.arange(dim))).astype(np.float32)


def action_of(ep: int, n: int, dim: int) -> np.ndarray:
    t = np.arange(n)[:, None]
    a = np.cos(0.02 * t + np.arange(dim) + ep).astype(np.float32)
    a[:, -1] = np.where(np.arange(n) >= n // 2, 1.0, -1.0)  # gripper command: open, then close
    return a


def gripper_of(n: int) -> np.ndarray:
    """Raw opening in metres: 0.04 (open) for the first half, closing linearly to 0."""
    t = np.arange(n)
    return np.where(t < n // 2, 0.04, np.maximum(0.0, 0.04 - 0.004 * (t - n // 2))).astype(np.float64)


def ee_of(ep: int, n: int) -> np.ndarray:
    t = np.arange(n)
    return np.stack([0.1 * np.sin(t / 30 + ep), 0.1 * np.cos(t / 30), 0.2 + 0.001 * t], 1)


def jpeg(value: int, size: int = 16) -> bytes:
    from PIL import Image

    img = Image.new("RGB", (size, size), (value % 256, (3 * value) % 256, 40))
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=85)
    return buf.getvalue()


def _header(t_ns: int) -> dict:
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": "base"}


def write_rig_mcap(path: Path, ep: int = 0, n: int = 30, state_dim: int = 10, action_dim: int = 7, hz: float = 30.0,
                   camera_every: int = 3, image_size: int = 16, metadata: dict | None = None, raw_camera: bool = False,
                   state_nan_at: int | None = None, state_len_change_at: int | None = None,
                   skip_topics: tuple[str, ...] = (), images: list[bytes] | None = None,
                   state_jump_at: int | None = None, state_jump_ns: int = 1_000_000_000,
                   state: np.ndarray | None = None) -> Path:
    """One episode on the contract's topics, written with mcap_ros2's writer.

    State/action at ``hz``; gripper and ee_pose at the same times (+1 ms); one camera frame every
    ``camera_every`` steps. ``metadata``: the "carf" record (string values). ``state_jump_at``: from that step
    on, the state topic's clock runs ``state_jump_ns`` behind (a clock that jumps back). ``state``: (n, D)
    values of the state topic instead of ``state_of``'s."""
    from mcap_ros2.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    st, ac, gr, ee = state_of(ep, n, state_dim), action_of(ep, n, action_dim), gripper_of(n), ee_of(ep, n)
    if state is not None:
        st = np.asarray(state, np.float32)
    if state_nan_at is not None:
        st[state_nan_at, 1] = np.nan
    dt = int(1e9 / hz)
    with open(path, "wb") as f:
        w = Writer(f)
        sch = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}
        layout = {"dim": [], "data_offset": 0}
        img = images or [jpeg(i, image_size) for i in range(0, n, camera_every)]
        for i in range(n):
            t = T0 + i * dt
            s = st[i] if state_len_change_at is None or i < state_len_change_at else st[i][:-1]
            if "/carf/state" not in skip_topics:
                ts = t - state_jump_ns if state_jump_at is not None and i >= state_jump_at else t
                w.write_message("/carf/state", sch["std_msgs/msg/Float32MultiArray"],
                                {"layout": layout, "data": s.tolist()}, log_time=ts, publish_time=ts)
            w.write_message("/carf/action", sch["std_msgs/msg/Float32MultiArray"],
                            {"layout": layout, "data": ac[i].tolist()}, log_time=t, publish_time=t)
            if "/gripper/joint_states" not in skip_topics:
                w.write_message("/gripper/joint_states", sch["sensor_msgs/msg/JointState"],
                                {"header": _header(t), "name": ["finger"], "position": [float(gr[i])],
                                 "velocity": [], "effort": []}, log_time=t + 1_000_000, publish_time=t + 1_000_000)
            if "/ee_pose" not in skip_topics:
                x, y, z = ee[i]
                w.write_message("/ee_pose", sch["geometry_msgs/msg/PoseStamped"],
                                {"header": _header(t), "pose": {"position": {"x": x, "y": y, "z": z},
                                                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
                                log_time=t + 1_000_000, publish_time=t + 1_000_000)
            if i % camera_every == 0:
                k = i // camera_every
                if raw_camera:
                    px = np.full((image_size, image_size, 3), (k * 10) % 256, np.uint8)
                    px[..., 1] = 7
                    w.write_message("/camera/front/image", sch["sensor_msgs/msg/Image"],
                                    {"header": _header(t), "height": image_size, "width": image_size,
                                     "encoding": "rgb8", "is_bigendian": 0, "step": image_size * 3,
                                     "data": px.tobytes()}, log_time=t + 2_000_000, publish_time=t + 2_000_000)
                else:
                    w.write_message("/camera/front/image/compressed", sch["sensor_msgs/msg/CompressedImage"],
                                    {"header": _header(t), "format": "jpeg", "data": img[k % len(img)]},
                                    log_time=t + 2_000_000, publish_time=t + 2_000_000)
        if metadata is not None:
            w.add_metadata("carf", {k: str(v) for k, v in metadata.items()})
        w.finish()
    return path


def write_json_mcap(path: Path, n: int = 12, dim: int = 4, reverse: bool = False, camera: bool = False) -> Path:
    """A JSON-encoded MCAP (mcap's writer): /robot with {"joints": [...], "cmd": {"values": [...]}, "grip": x}.

    ``reverse``: messages written newest first (file order != time order). ``camera``: a /cam topic of
    foxglove.CompressedImage JSON messages (base64 data) every other step."""
    import base64

    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    st, ac = state_of(0, n, dim), action_of(0, n, dim)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="carf-tests")
        sid = w.register_schema("robot", "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel("/robot", "json", sid)
        csid = w.register_schema("foxglove.CompressedImage", "jsonschema", json.dumps({"type": "object"}).encode())
        ccid = w.register_channel("/cam", "json", csid)
        for i in (range(n - 1, -1, -1) if reverse else range(n)):
            t = T0 + i * 50_000_000
            msg = {"joints": st[i].tolist(), "cmd": {"values": ac[i].tolist()}, "grip": float(i) / n}
            w.add_message(cid, log_time=t, publish_time=t, data=json.dumps(msg).encode(), sequence=i)
            if camera and i % 2 == 0:
                img = {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "cam", "format": "jpeg",
                       "data": base64.b64encode(jpeg(i)).decode()}
                w.add_message(ccid, log_time=t + 1000, publish_time=t + 1000, data=json.dumps(img).encode(), sequence=i)
        w.finish()
    return path


def _proto_classes() -> dict:
    """Protobuf message classes built from descriptors at run time (no generated code needed)."""
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.message_factory import GetMessageClass

    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(name="carf_test.proto", package="carftest", syntax="proto3")
    vec = fd.message_type.add(name="Vec3")
    for i, n in enumerate("xyz"):
        vec.field.add(name=n, number=i + 1, type=F.TYPE_DOUBLE, label=F.LABEL_OPTIONAL)
    rs = fd.message_type.add(name="RobotState")
    rs.field.add(name="joints", number=1, type=F.TYPE_FLOAT, label=F.LABEL_REPEATED)
    rs.field.add(name="cmd", number=2, type=F.TYPE_FLOAT, label=F.LABEL_REPEATED)
    rs.field.add(name="ee", number=3, type=F.TYPE_MESSAGE, type_name=".carftest.Vec3", label=F.LABEL_OPTIONAL)
    rs.field.add(name="grip", number=4, type=F.TYPE_FLOAT, label=F.LABEL_OPTIONAL)
    fg = descriptor_pb2.FileDescriptorProto(name="foxglove_ci.proto", package="foxglove", syntax="proto3")
    ci = fg.message_type.add(name="CompressedImage")
    ci.field.add(name="data", number=1, type=F.TYPE_BYTES, label=F.LABEL_OPTIONAL)
    ci.field.add(name="format", number=2, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    pool.Add(fg)
    return {"RobotState": GetMessageClass(pool.FindMessageTypeByName("carftest.RobotState")),
            "CompressedImage": GetMessageClass(pool.FindMessageTypeByName("foxglove.CompressedImage"))}


def write_protobuf_mcap(path: Path, n: int = 12, dim: int = 4) -> Path:
    """A protobuf MCAP (mcap_protobuf's writer): /robot RobotState and /cam foxglove.CompressedImage."""
    from mcap_protobuf.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    cls = _proto_classes()
    st, ac, ee = state_of(0, n, dim), action_of(0, n, dim), ee_of(0, n)
    with open(path, "wb") as f:
        w = Writer(f)
        for i in range(n):
            t = T0 + i * 50_000_000
            msg = cls["RobotState"](joints=st[i].tolist(), cmd=ac[i].tolist(), grip=float(i) / n)
            msg.ee.x, msg.ee.y, msg.ee.z = (float(v) for v in ee[i])
            w.write_message("/robot", msg, log_time=t, publish_time=t)
            if i % 2 == 0:
                w.write_message("/cam", cls["CompressedImage"](data=jpeg(i), format="jpeg"), log_time=t, publish_time=t)
        w.finish()
    return path
