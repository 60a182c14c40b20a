"""One episode's recording: one ``send_columns`` per time-varying entity, the 3D path as static strips."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

from carf_data.core import schema as S
from carf_data.view.arrow import Static, arrow_vec3, blobs, col, component, scalars, times
from carf_data.view.config import DEFAULTS, ViewConfig
from carf_data.view.data import EpisodeData
from carf_data.view.paths import (
    EVENTS,
    FAILURE_MARKER,
    GRIPPER_STATE,
    IMPORTANCE_G,
    LANE_PERSON,
    LANE_SCORER,
    PROGRESS_LABEL,
    PROGRESS_PREDICTED,
    SUBTASK_START,
    TAU1_LINE,
    TAU2_LINE,
    WORLD,
    WORLD_ARROWS,
    WORLD_EE,
    WORLD_FAILURE,
    WORLD_PATH,
    camera_entity,
)
from carf_data.view.recording import log_shared
from carf_data.view.style import CLASS_NAMES, CLASS_RGBA, CODE_RGBA, FAILURE_COLOR, rgba, series_style, span


def log_episode(rec: rr.RecordingStream, ep: EpisodeData, cfg: ViewConfig = DEFAULTS) -> None:
    """Send one episode's recording: one ``send_columns`` per time-varying entity."""
    send = rec.send_columns

    def static(path: str, value: float | None = None) -> None:
        log_shared(rec, path, series_style(path, value))

    step_t = times(ep.step, ep.time_ns)
    if len(ep.chunk_step):
        chunk_ns = ep.chunk_time_ns()
        ct = times(ep.chunk_step, chunk_ns)
        static(IMPORTANCE_G)
        send(IMPORTANCE_G, ct, [scalars(ep.g), col(rr.SeriesLines, "colors", CODE_RGBA[ep.chunk_code])])
        end_t = times(ep.chunk_step[[0, -1]], chunk_ns[[0, -1]])
        for path, tau in ((TAU1_LINE, ep.tau1), (TAU2_LINE, ep.tau2)):
            static(path, tau)
            send(path, end_t, [scalars(np.full(2, tau))])
        static(PROGRESS_PREDICTED)
        send(PROGRESS_PREDICTED, ct, [scalars(ep.predicted)])
        if ep.person_code is not None:
            _log_lanes(rec, ep, chunk_ns)
    if ep.label is not None:
        static(PROGRESS_LABEL)
        send(PROGRESS_LABEL, step_t, [scalars(ep.label)])
    if ep.gripper is not None:
        static(GRIPPER_STATE)
        send(GRIPPER_STATE, step_t, [scalars(ep.gripper)])
    in_ep = ep.subtask_start[(ep.subtask_start > 0) & (ep.subtask_start < len(ep.step))]
    if len(in_ep):
        static(SUBTASK_START)
        send(SUBTASK_START, times(in_ep, ep.time_ns[in_ep]), [scalars(np.full(len(in_ep), 1.1))])

    failure = ep.failure_step if ep.failure_step is not None and 0 <= ep.failure_step < len(ep.step) else None
    if failure is not None and len(ep.chunk_step):
        i = int(np.clip(np.searchsorted(ep.chunk_step, failure, side="right") - 1, 0, len(ep.g) - 1))
        static(FAILURE_MARKER)
        send(FAILURE_MARKER, times(np.array([failure]), ep.time_ns[[failure]]), [scalars(ep.g[[i]])])

    _log_events(rec, ep, failure)
    for cam, fr in ep.frames.items():
        # Frames keep their own timestamps, put on the episode's clock (since its first step).
        send(camera_entity(cam), times(fr.step, fr.timestamp_ns - ep.time0_ns),
             [col(rr.EncodedImage, "blob", blobs(fr.blob, ep.episode_id)), col(rr.EncodedImage, "media_type", fr.media)])
    if ep.ee is not None:
        code = ep.step_code()
        log_world_static(rec, ep, code, failure, cfg)
        send(WORLD_EE, step_t, [col(rr.Points3D, "positions", ep.ee), col(rr.Points3D, "colors", CODE_RGBA[code]),
                                col(rr.Points3D, "radii", np.full(len(code), -7.0, np.float32))])


def _log_lanes(rec: rr.RecordingStream, ep: EpisodeData, chunk_ns: np.ndarray) -> None:
    """The class lanes (when the view has annotations): every chunk's scorer class at y = 1 and, under
    it at y = 0, the person's class of each annotated chunk; one coloured square per chunk."""
    log_shared(rec, LANE_SCORER, series_style(LANE_SCORER))
    n = len(ep.chunk_step)
    rec.send_columns(LANE_SCORER, times(ep.chunk_step, chunk_ns),
                     [scalars(np.ones(n)), col(rr.SeriesPoints, "colors", CODE_RGBA[ep.chunk_code])])
    mine = ep.person_code >= 0
    if mine.any():
        log_shared(rec, LANE_PERSON, series_style(LANE_PERSON))
        rec.send_columns(LANE_PERSON, times(ep.chunk_step[mine], chunk_ns[mine]),
                         [scalars(np.zeros(int(mine.sum()))), col(rr.SeriesPoints, "colors", CODE_RGBA[ep.person_code[mine]])])


def annotation_text(row: dict) -> str:
    """An annotation as an event line: class, span, id, author and note."""
    note = f": {row[S.NOTE]}" if row.get(S.NOTE) else ""
    return (f"person: {row[S.CLASS]} · {span(row[S.START_STEP], row[S.END_STEP])} · #{row[S.ANNOTATION_ID]} "
            f"by {row[S.AUTHOR]}{note}")


def _log_events(rec: rr.RecordingStream, ep: EpisodeData, failure: int | None) -> None:
    """One text event per segment start (class, span, mean g), annotation start (the person's class
    and note), subtask start and recorded failure."""
    names = CLASS_NAMES[ep.seg_code]
    text = [f"{c} · {span(x, y)} · mean g {m:+.3f}"
            for x, y, c, m in zip(ep.seg_start.tolist(), ep.seg_end.tolist(), names, ep.seg_mean.tolist(), strict=True)]
    level = list(names)
    color = [CODE_RGBA[ep.seg_code]]
    steps = [ep.seg_start]
    k = len(ep.subtask_start)
    text += [f"subtask {i + 1} starts" for i in range(k)]
    level += ["subtask"] * k
    color.append(np.full(k, rgba((255, 255, 255)), np.uint32))
    steps.append(ep.subtask_start)
    if ep.annotations is not None and len(ep.annotations):
        rows = ep.annotations.sort(S.ANNOTATION_ID).to_dicts()
        text += [annotation_text(r) for r in rows]
        level += ["annotation"] * len(rows)
        color.append(np.array([CLASS_RGBA[r[S.CLASS]] for r in rows], np.uint32))
        steps.append(np.array([r[S.START_STEP] for r in rows], np.int64))
    if failure is not None:
        text.append(f"recorded failure{f' ({ep.failure_mode})' if ep.failure_mode else ''}")
        level.append("failure")
        color.append(np.array([rgba(FAILURE_COLOR)], np.uint32))
        steps.append(np.array([failure], np.int64))
    if not text:
        return
    steps_a = np.concatenate(steps).astype(np.int64)
    order = np.argsort(steps_a, kind="stable")
    steps_a = steps_a[order]
    t = ep.time_ns[np.clip(steps_a, 0, len(ep.time_ns) - 1)]
    rec.send_columns(EVENTS, times(steps_a, t), [
        col(rr.TextLog, "text", [text[i] for i in order]), col(rr.TextLog, "level", [level[i] for i in order]),
        col(rr.TextLog, "color", np.concatenate(color)[order])])


def log_world_static(rec: rr.RecordingStream, ep: EpisodeData, code: np.ndarray, failure: int | None,
                     cfg: ViewConfig = DEFAULTS) -> None:
    """The paper's Fig. 4 view, static parts: the end-effector path in one strip per class run
    (coloured by class), motion arrows, the failure position. ``code``: class code per step."""
    ee, n, cls = ep.ee, len(ep.step), code
    change = np.flatnonzero(cls[1:] != cls[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [n]])
    # Each run's strip also takes the next run's first point, so the path has no gaps: strip k is
    # ee[starts[k] : min(ends[k] + 1, n)], gathered with one index array (no Python per strip).
    lengths = np.minimum(ends + 1, n) - starts
    offsets = np.zeros(len(starts) + 1, np.int32)
    np.cumsum(lengths, out=offsets[1:])
    gather = np.arange(offsets[-1]) - np.repeat(offsets[:-1] - starts, lengths)
    strip_t = component(rr.LineStrips3D, "strips")[1]
    strips = pa.ListArray.from_arrays(pa.array(offsets), arrow_vec3(ee[gather], strip_t.value_type), type=strip_t)
    rec.log(WORLD_PATH, Static(rr.LineStrips3D, strips=strips, colors=CODE_RGBA[cls[starts]],
                                radii=np.array([-3.0], np.float32)), static=True)
    idx = np.arange(0, n, max(1, cfg.arrow_every))
    # The motion the step's action commands, seen as where the end effector goes next.
    vec = ee[np.minimum(idx + cfg.arrow_lookahead, n - 1)] - ee[idx]
    log_shared(rec, WORLD, _Z_UP)  # robot frames are z-up
    rec.log(WORLD_ARROWS, Static(rr.Arrows3D, vectors=vec, origins=ee[idx], colors=CODE_RGBA[cls[idx]],
                                  radii=np.array([-2.0], np.float32)), static=True)
    if failure is not None:
        rec.log(WORLD_FAILURE, Static(rr.Points3D, positions=ee[[failure]], radii=np.array([-5.0], np.float32),
                                       colors=np.array([rgba(FAILURE_COLOR)], np.uint32),
                                       labels=[f"failure @ {failure}"], show_labels=[True]), static=True)


_Z_UP = rr.ViewCoordinates.RIGHT_HAND_Z_UP
