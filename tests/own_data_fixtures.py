"""Recordings shaped like a new user's own (issue 24), written with the real writers:

- ``write_lift_hdf5``: a simulator's shipped robomimic-style demos of a Panda lift (h5py): ``data`` with
  an ``env`` attribute (``Lift``) and ``env_args`` JSON, ``data/demo_N/{states, actions, rewards, dones,
  obs/...}``, no ``mask/`` (every demo succeeded); ``write_sidecar`` marks some of them failed in a CSV.
- ``write_franka_mcap``: a real Franka teleop JSON MCAP (mcap's writer): ``/robot_state`` with joint
  positions, all-zero joint velocities and efforts, ``cartesian_position`` [x y z roll pitch yaw] and a
  gripper position; ``/vr_controller`` with four booleans (``movement_enabled``, ``controller_on``,
  ``success``, ``failure``: the operator's outcome buttons); ``/action`` with ``data`` float[7] (six
  joint velocity commands and a gripper command); ``/tf`` whose first message has log time 0 (a static
  transform published before the clock was set), which makes its rate absurd.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

T0 = 1_700_000_000_000_000_000
LIFT_ENV = "Lift"
ACTION_TOPIC, ACTION_FIELD = "/action", "/action.data"
OUTCOME_FIELDS = ("/vr_controller.success", "/vr_controller.failure")
ZERO_FIELDS = ("/robot_state.joint_velocities", "/robot_state.joint_efforts")
EE_FIELD = "/robot_state.cartesian_position"


def lift_demo(i: int, n: int) -> dict[str, np.ndarray]:
    """One demo of the lift: the gripper closes half-way (robosuite: -1 open, +1 closed)."""
    t = np.arange(n)[:, None]
    closing = np.clip((t - n // 2) / 5.0, 0, 1)
    return {
        "obs/robot0_eef_pos": np.hstack([0.01 * t + 0.1 * i, 0.5 + 0 * t, 1.0 + 0.002 * t]).astype(np.float64),
        "obs/robot0_joint_pos": np.sin(0.1 * t + np.arange(7) + i),
        "obs/robot0_gripper_qpos": np.hstack([0.04 - 0.035 * closing, -(0.04 - 0.035 * closing)]),
        "obs/object": np.hstack([0.02 * t, 0 * t, 0.8 + 0.001 * t * (t > n // 2)]).astype(np.float64),
        "actions": np.hstack([0.1 * np.cos(0.1 * t + np.arange(6)), np.where(t < n // 2, -1.0, 1.0)]),
        "rewards": (np.arange(n) >= n - 3).astype(np.float64), "dones": (np.arange(n) == n - 1).astype(np.int64),
        "states": np.tile(np.arange(32.0), (n, 1)) + t,
    }


def write_lift_hdf5(path: Path, n_demos: int = 6, n: int = 48, env: str = LIFT_ENV) -> Path:
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env"] = env
        data.attrs["env_args"] = json.dumps({"env_name": env, "type": 1, "env_kwargs": {"robots": ["Panda"]}})
        for i in range(n_demos):
            g = data.create_group(f"demo_{i + 1}")
            for k, v in lift_demo(i, n + 2 * i).items():
                g.create_dataset(k, data=v)
            g.attrs["num_samples"] = n + 2 * i
    return path


def write_sidecar(path: Path, episode_ids: dict[str, bool]) -> Path:
    """A CSV sidecar (columns episode_id, success) beside the recordings."""
    path.write_text("episode_id,success\n" + "".join(f"{e},{str(s).lower()}\n" for e, s in episode_ids.items()))
    return path


def write_franka_mcap(path: Path, ep: int = 0, n: int = 90, hz: float = 15.0) -> Path:
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    dt = int(1e9 / hz)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="franka-teleop")
        channels = {}
        for topic in ("/robot_state", "/vr_controller", ACTION_TOPIC, "/tf"):
            sid = w.register_schema(topic.strip("/"), "jsonschema", b'{"type": "object"}')
            channels[topic] = w.register_channel(topic, "json", sid)
        seq = 0

        def put(topic: str, t: int, msg: dict) -> None:
            nonlocal seq
            w.add_message(channels[topic], log_time=t, publish_time=t, data=json.dumps(msg).encode(), sequence=seq)
            seq += 1

        put("/tf", 0, {"transforms": [{"child_frame_id": "base", "translation": [0.0, 0.0, 0.0]}]})
        for i in range(n):
            t = T0 + i * dt
            closing = float(np.clip((i - n // 2) / 6.0, 0, 1))
            joints = [float(np.sin(0.05 * i + j + ep)) for j in range(7)]
            xyz = [0.4 + 0.002 * i, 0.1 * np.sin(0.03 * i + ep), 0.3 - 0.001 * i]
            put("/robot_state", t, {"joint_positions": joints, "joint_velocities": [0.0] * 7,
                                    "joint_efforts": [0.0] * 7,
                                    "cartesian_position": [float(v) for v in xyz] + [3.14, 0.0, 0.1 * ep],
                                    "gripper_position": closing})
            put("/vr_controller", t + 1_000_000, {"movement_enabled": i > 2, "controller_on": True,
                                                  "success": i == n - 1, "failure": False})
            cmd = [float(0.2 * np.cos(0.05 * i + j)) for j in range(6)] + [1.0 if i >= n // 2 else 0.0]
            put(ACTION_TOPIC, t + 2_000_000, {"data": cmd})
            if i % 30 == 29:
                put("/tf", t, {"transforms": [{"child_frame_id": "ee", "translation": xyz}]})
        w.finish()
    return path
