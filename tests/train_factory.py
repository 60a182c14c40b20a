"""Datasets and a task for the tests of `carf_train`, written through the store like a real stage.

``PointMass`` is a tiny closed-loop task with the interface of ``carf_train.sim`` tasks
(reset(seed) -> state, step(action) -> state, success(), dims, max_steps, control_hz): a point in
the unit square that must reach a goal; state = [x, y, goal_x, goal_y], action = a velocity
command (2-D) integrated at ``control_hz``. ``make_train_dataset`` records scripted episodes of it
(successes drive to the goal; failures drive towards it, then away) and writes `episodes`,
`steps`, a `scores` table per schema.SCORES (every chunk start of every episode with its
importance g and class, as `carf score` writes it) and `curated` per schema.CURATED: the chunks of
failed episodes that end before the turn are progressive, those after it failure-critical, those
straddling it indeterminate (in `scores`, not in `curated`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from carf_data.core import schema as S
from carf_data.core.store import Dataset, fingerprint


class PointMass:
    state_dim = 4
    action_dim = 2
    max_steps = 60
    control_hz = 20.0
    speed = 1.0  # max velocity command, units per second
    radius = 0.06  # success: within this distance of the goal

    def __init__(self, render: bool = False):
        self.pos = np.zeros(2, np.float32)
        self.goal = np.zeros(2, np.float32)

    def reset(self, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        self.pos = rng.uniform(0.1, 0.3, 2).astype(np.float32)
        self.goal = rng.uniform(0.6, 0.9, 2).astype(np.float32)
        return self.state()

    def state(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal]).astype(np.float32)

    def step(self, action: np.ndarray) -> np.ndarray:
        v = np.clip(np.asarray(action, np.float32)[:2], -self.speed, self.speed)
        self.pos = np.clip(self.pos + v / self.control_hz, 0.0, 1.0).astype(np.float32)
        return self.state()

    def success(self) -> bool:
        return bool(np.linalg.norm(self.pos - self.goal) < self.radius)


def expert_action(state: np.ndarray, gain: float = 3.0) -> np.ndarray:
    """Drive towards the goal, saturated at the task's speed."""
    return np.clip(gain * (state[2:4] - state[0:2]), -PointMass.speed, PointMass.speed).astype(np.float32)


def record_episode(seed: int, fail_at: int | None, steps: int = 60) -> tuple[np.ndarray, np.ndarray, bool]:
    """States and actions of one scripted episode; after ``fail_at`` it drives away from the goal."""
    task = PointMass()
    s = task.reset(seed)
    states, actions = [], []
    for t in range(steps):
        a = expert_action(s)
        if fail_at is not None and t >= fail_at:
            a = -a if np.abs(a).sum() > 1e-3 else np.array([-1.0, -1.0], np.float32)
        states.append(s)
        actions.append(a)
        s = task.step(a)
    return np.stack(states), np.stack(actions), task.success()


def make_train_dataset(path, n_success: int = 8, n_failed: int = 4, steps: int = 60, seed: int = 0,
                       classes: tuple[str, ...] = S.CURATED_CLASSES) -> Dataset:
    """A point-mass dataset with `episodes`, `steps` and `curated` (only the given classes kept)."""
    ds = Dataset.create(path)
    ep_rows, step_tables, cur_rows, score_rows = [], [], [], []
    for i in range(n_success + n_failed):
        ok = i < n_success
        fail_at = None if ok else 10 + 3 * i % 15
        states, actions, _ = record_episode(seed * 1000 + i, fail_at, steps)
        eid = f"{'success' if ok else 'failure'}/ep_{i:03d}"
        t = np.arange(steps)
        step_tables.append(pa.table({
            S.EPISODE_ID: [eid] * steps, S.STEP: pa.array(t, pa.int32()),
            S.TIMESTAMP_NS: pa.array(t * 50_000_000, pa.int64()),
            S.STATE: pa.array(list(states), pa.list_(pa.float32())),
            S.ACTION: pa.array(list(actions), pa.list_(pa.float32())),
            S.GRIPPER: pa.array(np.zeros(steps), pa.float32()),
            S.EE_POS: pa.array([None] * steps, pa.list_(pa.float32())),
        }))
        ep_rows.append({S.EPISODE_ID: eid, S.SOURCE: f"{eid}.mcap", S.SOURCE_SHA256: fingerprint(eid),
                        S.TASK: "point_mass", S.SUCCESS: ok, S.NUM_STEPS: steps, S.FPS: 20.0,
                        S.FAILURE_MODE: None if ok else "drives_away", S.FAILURE_STEP: fail_at,
                        S.CAMERAS: [], S.NUM_SUBTASKS: None})
        for st in t:
            if ok:
                cls, g = S.SUCCESS_CLASS, None
            else:
                cls = S.PROGRESSIVE if st + 16 <= fail_at else S.FAILURE_CRITICAL if st >= fail_at else None
                g = 0.1 if cls == S.PROGRESSIVE else -0.1 if cls == S.FAILURE_CRITICAL else 0.0
            score_g = 0.002 * (st % 20) if ok else g  # successes: some below kappa, some above (ra_bc)
            score_rows.append(_score_row(eid, int(st), score_g, cls or S.INDETERMINATE))
            if cls is not None and cls in classes:
                cur_rows.append({S.EPISODE_ID: eid, S.START_STEP: int(st), S.CLASS: cls, S.IMPORTANCE: g})
    ds.write(S.EPISODES, pa.Table.from_pylist(ep_rows, schema=S.SCHEMAS[S.EPISODES]))
    ds.write(S.STEPS, pa.concat_tables(step_tables))
    ds.write(S.SCORES, pa.Table.from_pylist(score_rows, schema=S.SCHEMAS[S.SCORES]))
    ds.write(S.CURATED, pa.Table.from_pylist(cur_rows, schema=S.SCHEMAS[S.CURATED]))
    ds.record_stage("ingest", {"factory": "point_mass", "seed": seed}, ds.table_fingerprint(S.EPISODES, S.STEPS))
    return ds


def _score_row(eid: str, start: int, g: float, cls: str, horizon: int = 16) -> dict:
    """A `scores` row: predicted progress rising by g over the chunk."""
    return {S.EPISODE_ID: eid, S.START_STEP: start, S.PROGRESS_PRED: list(np.linspace(0.0, g, horizon)),
            S.IMPORTANCE: g, S.SEGMENT_CLASS: cls}


def add_curated(ds: Dataset, every: int = 1) -> Dataset:
    """A `curated` table for a tests/dataset_factory.make_dataset() dataset: success chunks for
    successful episodes; failed ones split half progressive, half failure-critical."""
    eps = ds.read(S.EPISODES, [S.EPISODE_ID, S.SUCCESS, S.NUM_STEPS])
    rows = []
    for eid, ok, n in eps.iter_rows():
        for st in range(0, n, every):
            cls = S.SUCCESS_CLASS if ok else (S.PROGRESSIVE if st < n // 2 else S.FAILURE_CRITICAL)
            rows.append({S.EPISODE_ID: eid, S.START_STEP: st, S.CLASS: cls,
                         S.IMPORTANCE: None if ok else (0.1 if cls == S.PROGRESSIVE else -0.1)})
    ds.write(S.CURATED, pa.Table.from_pylist(rows, schema=S.SCHEMAS[S.CURATED]))
    return ds


def make_pick_lift_dataset(path, n_success: int = 4, n_failed: int = 2, seed: int = 0, horizon: int = 16) -> Dataset:
    """Episodes of the real pick_lift MuJoCo task (the sim's scripted expert, failures injected), with a
    `curated` table: chunks of failed episodes that end before the failure step are progressive,
    those starting at or after it failure-critical, the rest (straddling it) indeterminate, dropped."""
    from carf_train.sim import make_task
    from carf_train.sim.recorder import failure_kinds_for, run_episode

    task = make_task("pick_lift", render=False)
    kinds = failure_kinds_for("pick_lift")
    ds = Dataset.create(path)
    ep_rows, step_tables, cur_rows, score_rows = [], [], [], []
    i, tries = 0, 0
    while i < n_success + n_failed and tries < 10 * (n_success + n_failed):
        tries += 1
        ok_wanted = i < n_success
        ep = run_episode(task, "pick_lift", seed * 1000 + tries, None if ok_wanted else kinds[i % len(kinds)])
        if ep.success != ok_wanted:
            continue
        eid = f"{'success' if ep.success else 'failure'}/pick_lift_{i:03d}"
        n = ep.num_steps
        t = np.arange(n)
        step_tables.append(pa.table({
            S.EPISODE_ID: [eid] * n, S.STEP: pa.array(t, pa.int32()),
            S.TIMESTAMP_NS: pa.array((t * 1e9 / ep.control_hz).astype(np.int64), pa.int64()),
            S.STATE: pa.array(list(ep.states), pa.list_(pa.float32())),
            S.ACTION: pa.array(list(ep.actions), pa.list_(pa.float32())),
            S.GRIPPER: pa.array(np.zeros(n), pa.float32()),
            S.EE_POS: pa.array(list(ep.ee_pos.astype(np.float32)), pa.list_(pa.float32())),
        }))
        ep_rows.append({S.EPISODE_ID: eid, S.SOURCE: f"{eid}.mcap", S.SOURCE_SHA256: fingerprint(eid),
                        S.TASK: "pick_lift", S.SUCCESS: ep.success, S.NUM_STEPS: n, S.FPS: ep.control_hz,
                        S.FAILURE_MODE: ep.failure_mode, S.FAILURE_STEP: ep.failure_step, S.CAMERAS: [],
                        S.NUM_SUBTASKS: None})
        fstep = ep.failure_step if ep.failure_step is not None else n
        for st in t:
            if ep.success:
                cls, g = S.SUCCESS_CLASS, None
            elif st + horizon <= fstep:
                cls, g = S.PROGRESSIVE, 0.1
            elif st >= fstep:
                cls, g = S.FAILURE_CRITICAL, -0.1
            else:
                score_rows.append(_score_row(eid, int(st), 0.0, S.INDETERMINATE, horizon))
                continue
            score_rows.append(_score_row(eid, int(st), 0.002 * (st % 20) if g is None else g, cls, horizon))
            cur_rows.append({S.EPISODE_ID: eid, S.START_STEP: int(st), S.CLASS: cls, S.IMPORTANCE: g})
        i += 1
    ds.write(S.EPISODES, pa.Table.from_pylist(ep_rows, schema=S.SCHEMAS[S.EPISODES]))
    ds.write(S.STEPS, pa.concat_tables(step_tables))
    ds.write(S.SCORES, pa.Table.from_pylist(score_rows, schema=S.SCHEMAS[S.SCORES]))
    ds.write(S.CURATED, pa.Table.from_pylist(cur_rows, schema=S.SCHEMAS[S.CURATED]))
    ds.record_stage("ingest", {"factory": "pick_lift", "seed": seed}, ds.table_fingerprint(S.EPISODES, S.STEPS))
    return ds


def make_camera_dataset(path, n_success: int = 3, n_failed: int = 1, image_size: int = 16, task: str = "pick_lift",
                        seed: int = 0, cameras: tuple[str, ...] | None = None) -> Dataset:
    """A camera dataset the way a user makes one: `carf sim record` (real MCAPs with JPEG frames of the
    task's ``cameras`` (default: the recorder's) at ``image_size``, and the mapping with [fields] proprio) and `carf ingest`, then a
    `curated` table (``add_curated``: no label/score run, to stay fast)."""
    from carf_data.ingest.mapping import load_mapping
    from carf_data.ingest.stage import ingest
    from carf_train.sim.recorder import RecordConfig, record

    rec = Path(path).with_name(Path(path).name + "_recordings")
    record(task, n_success, n_failed, rec, RecordConfig(seed=seed, image_size=image_size,
                                                        cameras=cameras or RecordConfig.cameras))
    ingest([rec], path, load_mapping(rec / "mapping.toml"))
    return add_curated(Dataset.open(path))
