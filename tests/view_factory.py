"""A small scored dataset for the viewer's tests: the factory's episodes plus `subtasks`, `labels`,
`scores` and `segments` tables written through the store exactly per ``schema.py``.

The importance g of each chunk follows a fixed pattern per failed episode so that every class
occurs: g ramps up (progressive), sits near 0 (indeterminate), then drops (failure-critical) around
the recorded failure step. Values are exact float32 so tests can compare them with what was logged.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from dataset_factory import make_dataset

from carf_data.core import schema as S
from carf_data.core.defaults import CHUNK_HORIZON
from carf_data.core.store import Dataset

TAU1, TAU2 = 0.05, -0.05


def _runs(codes: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, end, code) of the maximal runs of equal values in ``codes`` (end exclusive)."""
    change = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(codes)]])
    return [(int(a), int(b), int(codes[a])) for a, b in zip(starts, ends, strict=True)]


def make_scored_dataset(path, n_success: int = 2, n_failed: int = 3, num_steps: int = 60, camera: str | None = "front",
                        camera_every: int = 3, horizon: int = CHUNK_HORIZON, tau1: float = TAU1, tau2: float = TAU2,
                        ee_pos: bool = True, seed: int = 0, failure_step: bool = True) -> Dataset:
    """make_dataset(...) plus label and score outputs, with ``tau1``/``tau2`` recorded as the score config."""
    changes = (num_steps // 2,)
    ds = make_dataset(path, n_success=n_success, n_failed=n_failed, num_steps=num_steps, changes=changes,
                      camera=camera, camera_every=camera_every, ee_pos=ee_pos, seed=seed,
                      failure_step=failure_step)
    eps = ds.read(S.EPISODES)
    steps = ds.read(S.STEPS, [S.EPISODE_ID, S.STEP, S.GRIPPER])

    sub_rows, label_tables, score_tables = [], [], []
    for i, (eid, success) in enumerate(eps.select(S.EPISODE_ID, S.SUCCESS).iter_rows()):
        g_signal = steps.filter(pl.col(S.EPISODE_ID) == eid)[S.GRIPPER].to_numpy()
        runs = _runs(g_signal.astype(np.int8))
        for k, (a, b, _) in enumerate(runs):
            sub_rows.append({S.EPISODE_ID: eid, S.SUBTASK: k, S.START_STEP: a, S.END_STEP: b})
        t = np.arange(num_steps)
        if success:
            k_of_t = np.repeat(np.arange(len(runs)), [b - a for a, b, _ in runs])
            progress = ((k_of_t + (t - np.array([runs[k][0] for k in k_of_t]))
                         / np.array([runs[k][1] - runs[k][0] for k in k_of_t])) / len(runs)).astype(np.float32)
            label_tables.append(pl.DataFrame({S.EPISODE_ID: [eid] * num_steps, S.STEP: t.astype(np.int32),
                                              S.SUBTASK: k_of_t.astype(np.int16), S.PROGRESS: progress}))
        # One chunk per step. g: three phases, shifted per episode so the runs differ.
        phase = (t + 5 * i) % num_steps / num_steps
        g = np.where(phase < 0.4, 0.12, np.where(phase < 0.7, 0.0, -0.15)).astype(np.float32)
        g = (g + np.float32(0.01) * np.sin(t).astype(np.float32)).astype(np.float32)
        base = np.linspace(0, 0.5, num_steps, dtype=np.float32)
        pred = base[:, None] + (g[:, None] * np.linspace(0, 1, horizon, dtype=np.float32)[None, :])
        pred = pred.astype(np.float32)
        g = (pred[:, -1] - pred[:, 0]).astype(np.float32)  # g = p[H-1] - p[0] exactly, in float32
        if success:
            cls = np.full(num_steps, S.SUCCESS_CLASS, object)
        else:
            cls = np.where(g >= tau1, S.PROGRESSIVE, np.where(g <= tau2, S.FAILURE_CRITICAL, S.INDETERMINATE))
        score_tables.append(pl.DataFrame({
            S.EPISODE_ID: [eid] * num_steps, S.START_STEP: t.astype(np.int32),
            S.PROGRESS_PRED: pl.Series(list(pred), dtype=pl.List(pl.Float32)),
            S.IMPORTANCE: g, S.SEGMENT_CLASS: cls.astype(str),
        }))
    scores = pl.concat(score_tables)
    seg_rows = []
    for eid, df in scores.group_by(S.EPISODE_ID, maintain_order=True):
        codes = df[S.SEGMENT_CLASS].replace_strict({c: j for j, c in enumerate(S.CLASSES)}).to_numpy()
        gs = df[S.IMPORTANCE].to_numpy()
        for a, b, c in _runs(codes):
            seg_rows.append({S.EPISODE_ID: eid[0], S.START_STEP: a, S.END_STEP: b, S.SEGMENT_CLASS: S.CLASSES[c],
                             S.MEAN_IMPORTANCE: float(gs[a:b].mean())})

    ds.write(S.SUBTASKS, pl.DataFrame(sub_rows))
    ds.write(S.LABELS, pl.concat(label_tables))
    ds.write(S.EPISODES, eps.with_columns(
        pl.col(S.EPISODE_ID).replace_strict(
            dict(pl.DataFrame(sub_rows).group_by(S.EPISODE_ID).len().rows()), return_dtype=pl.Int16
        ).alias(S.NUM_SUBTASKS)))
    ds.record_stage("label", {"factory": True}, ds.table_fingerprint(S.SUBTASKS, S.LABELS))
    ds.write(S.SCORES, scores)
    ds.write(S.SEGMENTS, pl.DataFrame(seg_rows))
    # The effective thresholds, recorded the way `carf score` records them.
    ds.record_stage("score", {"tau1": tau1, "tau2": tau2, "horizon": horizon,
                              "thresholds": {"toy": {"K": 1, "tau1": tau1, "tau2": tau2}}},
                    ds.table_fingerprint(S.SCORES, S.SEGMENTS))
    return ds
