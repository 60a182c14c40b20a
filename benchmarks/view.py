"""Benchmark of the segment viewer (issue 6, item 6): columns (`rr.send_columns`) vs one `rr.log` per row.

A synthetic scored dataset of N failed episodes x T steps (steps at --fps Hz, one camera at
--camera-hz Hz, small real JPEGs) is written through the store. Then, in the same run:

- columns: `carf_data.view.show(ds, rrd=...)`: read the tables, log every episode with one
  `send_columns` per entity, write one .rrd per episode;
- per row: the same content (same entities, same values, same static parts, same files) logged the
  way `lerobot-dataset-viz` logs: `set_time` + one `rr.log` per entity per step / frame / event.

The per-row loop is slow, so by default it runs on the first --baseline-episodes episodes and its
time is extrapolated linearly to all N (each episode is independent and the same size, so the cost
is linear in N); pass --baseline-episodes N to time it in full.

    python benchmarks/view.py                       # 1000 x 300, baseline on 50 episodes
    python benchmarks/view.py --episodes 100 --baseline-episodes 100
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
import rerun as rr
from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

from carf_data import view as V
from carf_data.core import schema as S
from carf_data.core.defaults import CHUNK_HORIZON
from carf_data.core.store import Dataset, fingerprint


def _jpegs(n: int, size: int) -> list[bytes]:
    from PIL import Image

    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        img = Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8))
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=70)
        out.append(buf.getvalue())
    return out


def make_bench_dataset(path: Path, episodes: int, steps: int, fps: float, camera_hz: float, image_size: int,
                       horizon: int = CHUNK_HORIZON) -> Dataset:
    """Vectorised construction of a scored dataset (no per-step Python)."""
    ds = Dataset.create(path)
    ids = [f"failure/ep_{i:05d}" for i in range(episodes)]
    n = episodes * steps
    ep = np.repeat(np.arange(episodes), steps)
    t = np.tile(np.arange(steps), episodes)
    ts = (t * (1e9 / fps)).astype(np.int64)
    eid = pl.Series(S.EPISODE_ID, ids).gather(ep)
    ee = np.stack([np.sin(t / 40.0), np.cos(t / 40.0), 0.1 + t / steps], 1).astype(np.float32)
    gripper = (t >= steps // 2).astype(np.float32)
    state = np.concatenate([ee, gripper[:, None]], 1)
    ds.write(S.EPISODES, pl.DataFrame({
        S.EPISODE_ID: ids, S.SOURCE: [f"{i}.mcap" for i in ids], S.SOURCE_SHA256: [fingerprint(i) for i in ids],
        S.TASK: ["bench"] * episodes, S.SUCCESS: [False] * episodes, S.NUM_STEPS: [steps] * episodes,
        S.FPS: [fps] * episodes, S.FAILURE_MODE: ["slip"] * episodes, S.FAILURE_STEP: [int(steps * 0.7)] * episodes,
        S.CAMERAS: [["front"]] * episodes, S.NUM_SUBTASKS: [2] * episodes}))
    ds.write(S.STEPS, pl.DataFrame({
        S.EPISODE_ID: eid, S.STEP: t.astype(np.int32), S.TIMESTAMP_NS: ts,
        S.STATE: pl.Series(state).cast(pl.List(pl.Float32)), S.ACTION: pl.Series(state).cast(pl.List(pl.Float32)),
        S.GRIPPER: gripper, S.EE_POS: pl.Series(ee).cast(pl.List(pl.Float32))}))
    every = max(1, round(fps / camera_hz))
    fmask = t % every == 0
    pool = _jpegs(64, image_size)
    ds.write(S.frames_table("front"), pl.DataFrame({
        S.EPISODE_ID: eid.filter(fmask), S.STEP: t[fmask].astype(np.int32), S.TIMESTAMP_NS: ts[fmask],
        S.MEDIA_TYPE: ["image/jpeg"] * int(fmask.sum()),
        S.IMAGE: pl.Series([pool[i % len(pool)] for i in range(int(fmask.sum()))], dtype=pl.Binary)}))
    ds.write(S.SUBTASKS, pl.DataFrame({
        S.EPISODE_ID: np.repeat(ids, 2), S.SUBTASK: np.tile([0, 1], episodes).astype(np.int16),
        S.START_STEP: np.tile([0, steps // 2], episodes).astype(np.int32),
        S.END_STEP: np.tile([steps // 2, steps], episodes).astype(np.int32)}))
    g = (0.12 * np.sin(t / 25.0 + ep) + 0.02 * np.cos(t)).astype(np.float32)
    pred = (np.linspace(0, 1, steps, dtype=np.float32)[t][:, None]
            + g[:, None] * np.linspace(0, 1, horizon, dtype=np.float32)[None, :]).astype(np.float32)
    g = pred[:, -1] - pred[:, 0]
    cls = np.where(g >= 0.05, S.PROGRESSIVE, np.where(g <= -0.05, S.FAILURE_CRITICAL, S.INDETERMINATE))
    scores = pl.DataFrame({S.EPISODE_ID: eid, S.START_STEP: t.astype(np.int32),
                           S.PROGRESS_PRED: pl.Series(pred).cast(pl.List(pl.Float32)), S.IMPORTANCE: g,
                           S.SEGMENT_CLASS: cls})
    from carf_data.score.segments import segments_frame

    ds.write(S.SCORES, scores)
    ds.write(S.SEGMENTS, segments_frame(scores))
    ds.record_stage("score", {"tau1": 0.05, "tau2": -0.05,
                              "thresholds": {"bench": {"K": 2, "tau1": 0.05, "tau2": -0.05}}},
                    ds.table_fingerprint(S.SCORES, S.SEGMENTS))
    assert len(scores) == n
    return ds


# ---- the per-row baseline: the same content, one rr.log per entity per row ------------------------
def _row_time(rec: rr.RecordingStream, step: int, time_ns: int) -> None:
    rec.set_time(V.STEP_TIMELINE, sequence=int(step))
    rec.set_time(V.TIME_TIMELINE, duration=np.timedelta64(int(time_ns), "ns"))


def log_episode_rows(rec: rr.RecordingStream, ep: V.EpisodeData, cfg: V.ViewConfig = V.DEFAULTS) -> int:
    """What `viewer.log_episode` sends, logged row by row. Returns the number of rr.log calls."""
    calls = 0
    ct = ep.chunk_time_ns()
    colors = V.CODE_RGBA[ep.chunk_code]
    rec.log(V.IMPORTANCE_G, rr.SeriesLines(names="g (line colour = class)", widths=3.0), static=True)
    for path, tau, color in ((V.TAU1_LINE, ep.tau1, V.TAU1_COLOR), (V.TAU2_LINE, ep.tau2, V.TAU2_COLOR)):
        rec.log(path, rr.SeriesLines(colors=V.rgba(color), names=f"{tau:+.3f}", widths=1.5), static=True)
        for i in (0, len(ep.chunk_step) - 1):
            _row_time(rec, ep.chunk_step[i], ct[i])
            rec.log(path, rr.Scalars(tau))
            calls += 1
    rec.log(V.PROGRESS_PREDICTED, rr.SeriesLines(colors=V.rgba(V.PREDICTED_COLOR), names="predicted p̂"), static=True)
    for i in range(len(ep.chunk_step)):
        _row_time(rec, ep.chunk_step[i], ct[i])
        rec.log(V.IMPORTANCE_G, rr.Scalars(float(ep.g[i])), rr.SeriesLines(colors=int(colors[i])))
        rec.log(V.PROGRESS_PREDICTED, rr.Scalars(float(ep.predicted[i])))
        calls += 2
    code = ep.step_code()
    step_colors = V.CODE_RGBA[code]
    rec.log(V.GRIPPER_STATE, rr.SeriesLines(colors=V.rgba(V.GRIPPER_COLOR), names="gripper"), static=True)
    for i in range(len(ep.step)):
        _row_time(rec, ep.step[i], ep.time_ns[i])
        rec.log(V.GRIPPER_STATE, rr.Scalars(float(ep.gripper[i])))
        rec.log(V.WORLD_EE, rr.Points3D(ep.ee[i], colors=int(step_colors[i]), radii=-7.0))
        calls += 2
    for s in ep.subtask_start[ep.subtask_start > 0]:
        _row_time(rec, s, ep.time_ns[s])
        rec.log(V.SUBTASK_START, rr.Scalars(1.1))
        calls += 1
    if ep.failure_step is not None:
        i = int(np.clip(np.searchsorted(ep.chunk_step, ep.failure_step, side="right") - 1, 0, len(ep.g) - 1))
        _row_time(rec, ep.failure_step, ep.time_ns[ep.failure_step])
        rec.log(V.FAILURE_MARKER, rr.Scalars(float(ep.g[i])))
        calls += 1
    for a, b, c, m in zip(ep.seg_start, ep.seg_end, V.CLASS_NAMES[ep.seg_code], ep.seg_mean, strict=True):
        _row_time(rec, a, ep.time_ns[a])
        rec.log(V.EVENTS, rr.TextLog(f"{c} · steps {a}–{b - 1} ({b - a}) · mean g {m:+.3f}", level=c,
                                     color=V.rgba(V.CLASS_COLORS[c])))
        calls += 1
    for cam, fr in ep.frames.items():
        for s, ts, mt, img in zip(fr.step, fr.timestamp_ns, fr.media_type, fr.image, strict=True):
            _row_time(rec, s, ts - ep.time0_ns)
            rec.log(V.camera_entity(cam), rr.EncodedImage(contents=img, media_type=mt))
            calls += 1
    V.log_world_static(rec, ep, code, ep.failure_step, cfg)  # static: identical in both runs
    return calls


def data_ids(ds: Dataset, n: int) -> list[str]:
    return ds.read(S.EPISODES, [S.EPISODE_ID])[S.EPISODE_ID].sort().head(n).to_list()


def run_loop(data: V.ViewData, out: Path, limit: int, rows: bool) -> dict:
    """Log the first ``limit`` episodes into one .rrd each, per row or by columns, like `write_view`.

    Returns the wall time in total and inside the logging function alone (the part the two ways of
    logging differ in; recording creation and encoding are the same for both)."""
    from carf_data.view import blueprint

    out.mkdir(parents=True, exist_ok=True)
    failed = data.scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    t0 = time.perf_counter()
    drawing = V.histogram_drawing(V.histogram(failed[S.IMPORTANCE].to_numpy(),
                                              failed[S.SEGMENT_CLASS].to_numpy().astype(object),
                                              list(data.thresholds.values()), V.DEFAULTS.histogram_bins))
    bp = blueprint.episode_blueprint(cameras=data.cameras, has_world=data.has_ee)
    calls = n = 0
    t_log = 0.0
    for i, ep in enumerate(data.iter_episodes()):
        if i >= limit:
            break
        rid, path = f"{ep.episode_id}@{'rows' if rows else 'columns'}", out / V.episode_file(i, ep.episode_id)
        # Per row needs a stream (set_time is its state); columns go to chunks, as in `write_view`.
        if rows or i == 0:
            rec, mem = V.stream_recording("carf_bench", rid, ep.episode_id)
            if i == 0:
                rec.send_blueprint(bp)
        else:
            rec = V.ChunkRecording(ep.episode_id)
        V.log_static(rec, drawing)
        t1 = time.perf_counter()
        if rows:
            calls += log_episode_rows(rec, ep)
        else:
            V.log_episode(rec, ep)
        t_log += time.perf_counter() - t1
        if isinstance(rec, V.ChunkRecording):
            rec.write(path, "carf_bench", rid)
        else:
            path.write_bytes(mem.drain_as_bytes())
        n += 1
    return {"total_s": time.perf_counter() - t0, "log_s": t_log, "episodes": n, "log_calls": calls}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--fps", type=float, default=20.0, help="step rate of the episodes (Hz)")
    p.add_argument("--camera-hz", type=float, default=10.0)
    p.add_argument("--image-size", type=int, default=64, help="side of the square JPEG frames (pixels)")
    p.add_argument("--baseline-episodes", type=int, default=50, help="episodes the per-row loop runs on")
    p.add_argument("--repeat", type=int, default=3, help="alternating repetitions of the logging comparison")
    p.add_argument("--workdir", type=Path, default=None, help="where to build the dataset (default: a temp dir)")
    a = p.parse_args(argv)

    work = a.workdir or Path(tempfile.mkdtemp(prefix="carf-view-bench-"))
    try:
        t0 = time.perf_counter()
        ds = make_bench_dataset(work / "ds", a.episodes, a.steps, a.fps, a.camera_hz, a.image_size)
        build = time.perf_counter() - t0

        t0 = time.perf_counter()
        result = V.show(ds, rrd=work / "columns")  # the real thing, end to end: read, log, write
        columns_s = time.perf_counter() - t0

        # Logging alone, on the same episodes, alternating the two ways (best of --repeat, the
        # machine is shared); the per-row total is then scaled to all episodes.
        data = V.load_view(ds, episodes=data_ids(ds, a.baseline_episodes))
        cols, rows = None, None
        for r in range(a.repeat):
            c = run_loop(data, work / f"columns_loop{r}", a.baseline_episodes, rows=False)
            w = run_loop(data, work / f"rows{r}", a.baseline_episodes, rows=True)
            cols = c if cols is None or c["log_s"] < cols["log_s"] else cols
            rows = w if rows is None or w["total_s"] < rows["total_s"] else rows
        scale = a.episodes / rows["episodes"]
        rows_total, rows_log = rows["total_s"] * scale, rows["log_s"] * scale
        frames = ds.read(S.frames_table("front"), [S.STEP]).height
        size = sum(f.stat().st_size for f in result.path.glob("*.rrd"))
        out = {
            "machine": machine_line(),
            "episodes": a.episodes, "steps": a.steps, "frames": frames, "fps": a.fps, "camera_hz": a.camera_hz,
            "dataset_build_s": round(build, 2),
            "columns_show_s": round(columns_s, 2), "columns_mb": round(size / 2**20, 1),
            "columns_logging_s_timed": round(cols["log_s"], 3),
            "rows_episodes_timed": rows["episodes"], "rows_log_calls_timed": rows["log_calls"],
            "rows_s_timed": round(rows["total_s"], 2), "rows_logging_s_timed": round(rows["log_s"], 2),
            "rows_s_for_all": round(rows_total, 1), "rows_logging_s_for_all": round(rows_log, 1),
            "extrapolated": rows["episodes"] < a.episodes,
            "speedup_end_to_end": round(rows_total / columns_s, 1),
            "speedup_logging": round(rows["log_s"] / cols["log_s"], 1),
        }
        print(json.dumps(out, indent=2))
        return out
    finally:
        if a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
