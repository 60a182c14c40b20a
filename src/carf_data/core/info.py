"""`carf info DS`: what a dataset holds, computed from its tables and manifest (no per-step Python)."""

from __future__ import annotations

from typing import Any

import polars as pl

from carf_data.core import schema as S
from carf_data.core.store import Dataset


def summary(ds: Dataset) -> dict[str, Any]:
    """Counts, dimensions, tasks, cameras and stage status of a dataset, as plain JSON-able values."""
    out: dict[str, Any] = {"path": str(ds.path), "format_version": ds.manifest.get("format_version"),
                           "sources": len(ds.manifest.get("sources", {}))}
    if ds.has(S.EPISODES):
        ep = ds.read(S.EPISODES, [S.EPISODE_ID, S.TASK, S.SUCCESS, S.NUM_STEPS, S.FPS])
        out["episodes"] = ep.height
        out["successful"] = int(ep[S.SUCCESS].eq(True).sum())
        out["failed"] = int(ep[S.SUCCESS].eq(False).sum())
        out["unlabeled"] = int(ep[S.SUCCESS].null_count())
        out["steps"] = int(ep[S.NUM_STEPS].sum() or 0)
        out["steps_per_episode"] = _range(ep[S.NUM_STEPS])
        fps = ep[S.FPS].drop_nulls()
        out["fps"] = round(float(fps.median()), 3) if len(fps) else None
        tasks = ep.group_by(S.TASK).len().sort("len", descending=True)
        out["tasks"] = {(t if t is not None else "(none)"): int(n) for t, n in tasks.iter_rows()}
    if ds.has(S.STEPS):
        lf = ds.scan(S.STEPS)
        dims = lf.select(
            pl.col(S.STATE).list.len().min().alias("state_min"), pl.col(S.STATE).list.len().max().alias("state_max"),
            pl.col(S.ACTION).list.len().min().alias("action_min"), pl.col(S.ACTION).list.len().max().alias("action_max"),
            pl.col(S.GRIPPER).is_not_null().any().alias("gripper"), pl.col(S.EE_POS).is_not_null().any().alias("ee_pos"),
        ).collect().row(0, named=True)
        out["state_dim"] = dims["state_min"] if dims["state_min"] == dims["state_max"] else [dims["state_min"], dims["state_max"]]
        out["action_dim"] = (dims["action_min"] if dims["action_min"] == dims["action_max"]
                             else [dims["action_min"], dims["action_max"]])
        out["gripper"] = bool(dims["gripper"])
        out["ee_pos"] = bool(dims["ee_pos"])
    out["cameras"] = {cam: ds.scan(S.frames_table(cam)).select(pl.len()).collect().item() for cam in ds.cameras()}
    out["tables"] = {t: len(ds.parts(t)) for t in ds.tables()}
    out["stages"] = {name: st.get("status") for name, st in sorted(ds.manifest.get("stages", {}).items())}
    return out


def episode_rows(ds: Dataset) -> list[dict[str, Any]]:
    """`carf info DS --episodes`: one row per episode, in id order: the id to pass to `carf annotate` and
    `carf view --episode`, task, success, steps, K (subtasks, after `carf label`), the recorded
    failure_step, and how many annotations (`carf annotate`) cover how many of its steps."""
    if not ds.has(S.EPISODES):
        return []
    ep = ds.read(S.EPISODES, [S.EPISODE_ID, S.TASK, S.SUCCESS, S.NUM_STEPS, S.NUM_SUBTASKS, S.FAILURE_STEP,
                              S.SOURCE]).sort(S.EPISODE_ID)
    if ds.has(S.ANNOTATIONS):
        ann = ds.read(S.ANNOTATIONS, [S.EPISODE_ID, S.START_STEP, S.END_STEP]).group_by(S.EPISODE_ID).agg(
            pl.len().alias("annotations"), pl.int_ranges(S.START_STEP, S.END_STEP).explode().n_unique().alias("annotated_steps"))
        ep = ep.join(ann, on=S.EPISODE_ID, how="left")
    else:
        ep = ep.with_columns(pl.lit(None, pl.UInt32).alias("annotations"), pl.lit(None, pl.Int64).alias("annotated_steps"))
    ep = ep.with_columns(pl.col("annotations").fill_null(0).cast(pl.Int64), pl.col("annotated_steps").fill_null(0))
    return ep.rename({S.NUM_SUBTASKS: "K"}).to_dicts()


def _range(s: pl.Series) -> list[int] | None:
    if s.is_empty():
        return None
    return [int(s.min()), int(s.max())]
