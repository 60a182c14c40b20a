"""Build small carf datasets directly through the store, for tests of the stages after ingest.

The episodes look like a pick-and-lift: the gripper opens, closes once (or ``closes`` times) and the
end effector moves; failed episodes stop closing half-way. Values are deterministic per seed.
"""

from __future__ import annotations

import io

import numpy as np
import pyarrow as pa

from carf_data.core import schema as S
from carf_data.core.store import Dataset, fingerprint


def gripper_pattern(n: int, changes: list[int]) -> np.ndarray:
    """0/1 gripper signal of length n that toggles at each step in ``changes``."""
    g = np.zeros(n, np.float32)
    state = 0.0
    last = 0
    for c in sorted(changes) + [n]:
        g[last:c] = state
        state = 1.0 - state
        last = c
    return g


def tiny_jpeg(value: int, size: int = 8) -> bytes:
    from PIL import Image

    img = Image.new("RGB", (size, size), (value % 256, 0, 0))
    buf = io.BytesIO()
    img.save(buf, format="JPEG")
    return buf.getvalue()


def make_dataset(path, n_success: int = 6, n_failed: int = 3, num_steps: int = 120, state_dim: int = 6,
                 action_dim: int = 4, changes: tuple[int, ...] = (60,), seed: int = 0, ee_pos: bool = True,
                 camera: str | None = None, camera_every: int = 3, task: str = "toy",
                 failure_step: bool = True) -> Dataset:
    """Write `episodes`, `steps` (and `frames/<camera>`) tables and an ingest stage record.

    ``failure_step=False``: failed episodes record no failure_step (as a CSV sidecar or a mask labels them)."""
    rng = np.random.default_rng(seed)
    ds = Dataset.create(path)
    ep_rows, step_tables, frame_tables = [], [], []
    for i in range(n_success + n_failed):
        success = i < n_success
        eid = f"{'success' if success else 'failure'}/ep_{i:03d}"
        ch = list(changes) if success else list(changes)[: max(0, len(changes) - 1)]
        g = gripper_pattern(num_steps, ch)
        t = np.arange(num_steps)
        ee = np.stack([np.sin(t / 20.0), np.cos(t / 20.0), 0.1 + t / num_steps], 1).astype(np.float32)
        state = np.concatenate([ee, g[:, None], rng.normal(0, 0.01, (num_steps, state_dim - 4))], 1).astype(np.float32)
        action = np.concatenate([np.diff(ee, axis=0, append=ee[-1:]), g[:, None],
                                 np.zeros((num_steps, action_dim - 4), np.float32)], 1).astype(np.float32)
        step_tables.append(pa.table({
            S.EPISODE_ID: [eid] * num_steps,
            S.STEP: pa.array(t, pa.int32()),
            S.TIMESTAMP_NS: pa.array(t * 50_000_000, pa.int64()),
            S.STATE: pa.array(list(state), pa.list_(pa.float32())),
            S.ACTION: pa.array(list(action), pa.list_(pa.float32())),
            S.GRIPPER: pa.array(g, pa.float32()),
            S.EE_POS: pa.array(list(ee) if ee_pos else [None] * num_steps, pa.list_(pa.float32())),
        }))
        if camera:
            fs = t[::camera_every]
            frame_tables.append(pa.table({
                S.EPISODE_ID: [eid] * len(fs), S.STEP: pa.array(fs, pa.int32()),
                S.TIMESTAMP_NS: pa.array(fs * 50_000_000, pa.int64()),
                S.MEDIA_TYPE: ["image/jpeg"] * len(fs), S.IMAGE: [tiny_jpeg(int(s)) for s in fs],
            }))
        ep_rows.append({
            S.EPISODE_ID: eid, S.SOURCE: f"{eid}.mcap", S.SOURCE_SHA256: fingerprint(eid), S.TASK: task,
            S.SUCCESS: success, S.NUM_STEPS: num_steps, S.FPS: 20.0,
            S.FAILURE_MODE: None if success else "no_grasp", S.FAILURE_STEP: None if success or not changes or not failure_step else int(changes[-1]),
            S.CAMERAS: [camera] if camera else [], S.NUM_SUBTASKS: None,
        })
    ds.write(S.EPISODES, pa.Table.from_pylist(ep_rows, schema=S.SCHEMAS[S.EPISODES]))
    ds.write(S.STEPS, pa.concat_tables(step_tables))
    if camera:
        ds.write(S.frames_table(camera), pa.concat_tables(frame_tables))
    # The mapping's gripper convention, as `carf ingest` records it: action dim 3 is the gripper command.
    gripper_cfg = {"open": 0.0, "closed": 1.0, "action_index": 3, "action_open": 0.0, "action_closed": 1.0}
    ds.record_stage("ingest", {"factory": True, "seed": seed, "gripper": gripper_cfg},
                    ds.table_fingerprint(S.EPISODES, S.STEPS))
    return ds
