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
