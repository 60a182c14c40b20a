"""What the review page shows, read from the dataset: the failed episodes' chunks (once, at start) and one
episode at a time (steps, subtasks, frames: when the page opens it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from carf_data.annotate import annotations as ann
from carf_data.core import schema as S
from carf_data.core.defaults import CHUNK_HORIZON
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset


@dataclass
class Scored:
    """The failed episodes and their scored chunks (the scorer's classes), read once when the server starts."""

    episodes: pl.DataFrame  # failed episodes: episode_id, task, num_steps, failure_step, failure_mode, cameras
    scores: pl.DataFrame  # their chunks: episode_id, start_step, importance, segment_class (sorted)
    thresholds: dict[str, tuple[float, float]]  # task -> (tau1, tau2) the scorer classified with
    horizon: int  # H: the actions of one chunk

    def tau(self, task: str | None) -> tuple[float, float]:
        if task in self.thresholds:
            return self.thresholds[task]
        return next(iter(self.thresholds.values()))


def load(ds: Dataset) -> Scored:
    """The failed, scored episodes of ``ds``; one CarfError if there are none or the scores are missing."""
    from carf_data.score.stage import stored_thresholds  # the score stage's own record

    if not ds.has(S.SCORES) or ds.stage("score") is None:
        raise CarfError("has no scores yet", path=str(ds.path), hint="run `carf score DS` first")
    recorded = stored_thresholds(ds) or {}
    if not recorded:
        raise CarfError("the score stage recorded no thresholds (tau1, tau2)", path=str(ds.path),
                        hint="re-run `carf score DS`")
    eps = (ds.read(S.EPISODES, [S.EPISODE_ID, S.TASK, S.SUCCESS, S.NUM_STEPS, S.FAILURE_STEP, S.FAILURE_MODE])
           .filter(pl.col(S.SUCCESS) == False).drop(S.SUCCESS).sort(S.EPISODE_ID))  # noqa: E712
    if eps.is_empty():
        raise CarfError("has no failed episodes to review", path=str(ds.path),
                        hint="the review page corrects the classes of failed episodes; ingest some")
    scores = (ds.scan(S.SCORES).select(S.EPISODE_ID, S.START_STEP, S.IMPORTANCE, S.SEGMENT_CLASS)
              .filter(pl.col(S.EPISODE_ID).is_in(eps[S.EPISODE_ID].implode())).collect()
              .sort(S.EPISODE_ID, S.START_STEP))
    horizon = ds.scan(S.SCORES).select(pl.col(S.PROGRESS_PRED).list.len()).head(1).collect()  # H values per chunk
    return Scored(eps, scores, {t: (float(v["tau1"]), float(v["tau2"])) for t, v in recorded.items()},
                  int(horizon.item()) if len(horizon) else CHUNK_HORIZON)


def _runs(values: list) -> list[dict]:
    """[{start, end, value}] of the maximal runs of equal values (end exclusive)."""
    out: list[dict] = []
    for i, v in enumerate(values):
        if out and out[-1]["value"] == v:
            out[-1]["end"] = i + 1
        else:
            out.append({"start": i, "end": i + 1, "value": v})
    return out


def episode(ds: Dataset, scored: Scored, episode_id: str, annotations: pl.DataFrame) -> dict:
    """Everything the page draws for one failed episode, as JSON-ready values (one entry per step or chunk)."""
    row = scored.episodes.filter(pl.col(S.EPISODE_ID) == episode_id)
    if row.is_empty():
        raise CarfError(f"no failed, scored episode {episode_id!r}", path=str(ds.path),
                        hint="pick one from the review queue")
    ep = row.row(0, named=True)
    sel = pl.col(S.EPISODE_ID) == episode_id
    steps = (ds.scan(S.STEPS).filter(sel).select(S.STEP, S.GRIPPER, S.EE_POS).collect().sort(S.STEP))
    chunks = scored.scores.filter(sel)
    mine = annotations.filter(sel)
    person = (ann.resolve(chunks, mine)[S.CLASS].to_list() if len(mine) else [None] * len(chunks))
    subtasks = (ds.scan(S.SUBTASKS).filter(sel).select(S.START_STEP).collect()[S.START_STEP].sort().to_list()
                if ds.has(S.SUBTASKS) else [])
    ee = None
    if steps[S.EE_POS].is_not_null().any():
        ee = [None if p is None else [round(float(x), 5) for x in p[:3]] for p in steps[S.EE_POS].to_list()]
    grip = steps[S.GRIPPER].to_list() if steps[S.GRIPPER].is_not_null().any() else None
    frames = {}
    for cam in ds.cameras():
        at = ds.scan(S.frames_table(cam)).filter(sel).select(S.STEP).collect()[S.STEP].sort().to_list()
        if at:
            frames[cam] = at
    tau1, tau2 = scored.tau(ep[S.TASK])
    g = chunks[S.IMPORTANCE].to_numpy().astype(np.float64)
    return {
        "episode_id": episode_id, "task": ep[S.TASK], "num_steps": int(ep[S.NUM_STEPS]),
        "failure_step": ep[S.FAILURE_STEP], "failure_mode": ep[S.FAILURE_MODE], "tau1": tau1, "tau2": tau2,
        "horizon": scored.horizon,
        "chunk_step": chunks[S.START_STEP].to_list(), "g": [round(float(x), 6) for x in g],
        "scorer": chunks[S.SEGMENT_CLASS].to_list(), "person": person,
        "scorer_runs": _runs(chunks[S.SEGMENT_CLASS].to_list()),
        "gripper": None if grip is None else [None if v is None else round(float(v), 4) for v in grip],
        "ee": ee, "subtask_starts": subtasks, "frames": frames,
        "annotations": [{"id": r[S.ANNOTATION_ID], "start": r[S.START_STEP], "end": r[S.END_STEP],
                         "class": r[S.CLASS], "author": r[S.AUTHOR], "note": r[S.NOTE],
                         "time": r[S.TIME].isoformat(timespec="seconds")}
                        for r in mine.sort(S.ANNOTATION_ID).iter_rows(named=True)],
    }


def frames(ds: Dataset, camera: str, episode_id: str) -> dict[int, tuple[str, bytes]]:
    """step -> (media type, encoded bytes) of one camera's frames of one episode, as stored."""
    if camera not in ds.cameras():
        raise CarfError(f"no camera {camera!r}", path=str(ds.path), hint=f"cameras: {', '.join(ds.cameras()) or 'none'}")
    df = (ds.scan(S.frames_table(camera)).filter(pl.col(S.EPISODE_ID) == episode_id)
          .select(S.STEP, S.MEDIA_TYPE, S.IMAGE).collect())
    return {int(s): (m, b) for s, m, b in df.iter_rows()}
