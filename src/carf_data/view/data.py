"""What a view shows, as arrays: the tables of a view (`ViewData`) and one episode's slice of them (`EpisodeData`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import polars as pl
import pyarrow as pa

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.score.segments import CODE as CLASS_CODE
from carf_data.view.style import CLASS_NAMES, class_codes


@dataclass
class Frames:
    """One camera's frames of one episode, still encoded."""

    step: np.ndarray  # (F,) int64
    timestamp_ns: np.ndarray  # (F,) int64
    media: pa.Array  # (F,) utf8
    blob: pa.Array  # (F,) large_binary, the encoded bytes as stored

    @property
    def media_type(self) -> list[str]:
        return self.media.to_pylist()

    @property
    def image(self) -> list[bytes]:
        return self.blob.to_pylist()


@dataclass
class EpisodeData:
    """Everything one episode's recording shows, as arrays (one entry per step, chunk, segment or frame)."""

    episode_id: str
    task: str | None
    success: bool
    tau1: float
    tau2: float
    failure_step: int | None
    failure_mode: str | None
    step: np.ndarray  # (T,) int64
    time_ns: np.ndarray  # (T,) int64, since the episode's first step
    time0_ns: int  # timestamp of the episode's first step
    gripper: np.ndarray | None  # (T,) float32
    ee: np.ndarray | None  # (T, 3) float32
    chunk_step: np.ndarray  # (C,) int64 start step of each scored chunk
    g: np.ndarray  # (C,) float32
    chunk_code: np.ndarray  # (C,) int8 class, index into schema.CLASSES
    predicted: np.ndarray  # (C,) float32: p̂ at the chunk's first step
    label: np.ndarray | None  # (T,) float32 progress label (successful episodes)
    subtask_start: np.ndarray  # (K,) int64
    seg_start: np.ndarray  # (R,) int64, this episode's rows of `segments`
    seg_end: np.ndarray  # (R,) int64, exclusive
    seg_code: np.ndarray  # (R,) int8
    seg_mean: np.ndarray  # (R,) float32 mean g
    frames: dict[str, Frames] = field(default_factory=dict)
    person_code: np.ndarray | None = None  # (C,) int8 the person's class of each chunk, -1 where none annotates it
    annotations: pl.DataFrame | None = None  # this episode's rows of `annotations` (None: the view has none)

    @property
    def chunk_class(self) -> np.ndarray:
        return CLASS_NAMES[self.chunk_code]

    def step_code(self) -> np.ndarray:
        """Class code of each step: that of the last chunk starting at or before it (chunks tile the episode)."""
        if len(self.chunk_step) == 0:
            return np.full(len(self.step), CLASS_CODE[S.INDETERMINATE], np.int8)
        i = np.clip(np.searchsorted(self.chunk_step, self.step, side="right") - 1, 0, len(self.chunk_step) - 1)
        return self.chunk_code[i]

    def chunk_time_ns(self) -> np.ndarray:
        idx = np.clip(np.searchsorted(self.step, self.chunk_step), 0, max(len(self.step) - 1, 0))
        return self.time_ns[idx] if len(self.step) else np.zeros(len(self.chunk_step), np.int64)


@dataclass
class ViewData:
    """The tables a view shows, filtered to its episodes, and the thresholds in effect."""

    name: str
    episodes: pl.DataFrame
    thresholds: dict[str, tuple[float, float]]  # task -> (tau1, tau2)
    scores: pl.DataFrame
    segments: pl.DataFrame
    steps: pl.DataFrame
    subtasks: pl.DataFrame | None
    labels: pl.DataFrame | None
    frames: dict[str, pl.LazyFrame]  # camera -> its frames, read a batch of episodes at a time
    reclassified: bool
    frame_batch: int = 64  # episodes whose frames are in memory at once
    annotations: pl.DataFrame | None = None  # the shown episodes' rows of `annotations` (None: there are none)
    blind_spot: dict | None = None  # score.blind_spot.summary at these thresholds (None: never estimated)

    @property
    def has_annotations(self) -> bool:
        return self.annotations is not None and len(self.annotations) > 0

    @property
    def cameras(self) -> list[str]:
        return sorted(self.frames)

    @property
    def has_ee(self) -> bool:
        return bool(self.steps[S.EE_POS].is_not_null().any()) if len(self.steps) else False

    def iter_episodes(self) -> Iterator[EpisodeData]:
        """Per-episode arrays: each table is sorted and turned into numpy once, then sliced."""
        by = S.EPISODE_ID
        st = self.steps.sort(by, S.STEP)
        st_at = _slices(st[by])
        st_step = st[S.STEP].to_numpy().astype(np.int64)
        st_ts = st[S.TIMESTAMP_NS].to_numpy().astype(np.int64)
        st_grip = st[S.GRIPPER].cast(pl.Float32).fill_null(np.nan).to_numpy()
        st_ee = np.stack([st[S.EE_POS].list.get(k, null_on_oob=True).cast(pl.Float32).fill_null(np.nan).to_numpy()
                          for k in range(3)], 1)
        sc = self.scores.sort(by, S.START_STEP)
        sc_at = _slices(sc[by])
        sc_step = sc[S.START_STEP].to_numpy().astype(np.int64)
        sc_g = sc[S.IMPORTANCE].to_numpy().astype(np.float32)
        sc_code = class_codes(sc[S.SEGMENT_CLASS])
        sc_p0 = sc[S.PROGRESS_PRED].list.first().cast(pl.Float32).to_numpy()
        sc_person = person_codes(sc) if PERSON_CLASS in sc.columns else None
        ann_by = ({e: df for (e,), df in self.annotations.group_by(by)} if self.has_annotations else {})
        sg = self.segments.sort(by, S.START_STEP)
        sg_at = _slices(sg[by])
        sg_cols = (sg[S.START_STEP].to_numpy().astype(np.int64), sg[S.END_STEP].to_numpy().astype(np.int64),
                   class_codes(sg[S.SEGMENT_CLASS]), sg[S.MEAN_IMPORTANCE].to_numpy().astype(np.float32))
        if self.subtasks is not None:
            sub = self.subtasks.sort(by, S.START_STEP)
            sub_at, sub_start = _slices(sub[by]), sub[S.START_STEP].to_numpy().astype(np.int64)
        else:
            sub_at, sub_start = {}, np.zeros(0, np.int64)
        if self.labels is not None:
            lab = self.labels.sort(by, S.STEP)
            lab_at, lab_p = _slices(lab[by]), lab[S.PROGRESS].to_numpy().astype(np.float32)
        else:
            lab_at, lab_p = {}, np.zeros(0, np.float32)
        batch: list[str] = []
        cams: dict = {}
        none = slice(0, 0)
        ids = self.episodes[S.EPISODE_ID].to_list()
        for i, row in enumerate(self.episodes.iter_rows(named=True)):
            eid = row[S.EPISODE_ID]
            if i % self.frame_batch == 0:
                # Frames are the bulk of the data: hold one batch of episodes' frames at a time.
                batch = ids[i:i + self.frame_batch]
                cams = {cam: _frames_arrays(lf.filter(pl.col(by).is_in(batch)).collect())
                        for cam, lf in self.frames.items()}
            if eid not in st_at:
                raise CarfError("has no steps", episode=eid, hint="re-run `carf ingest`")
            s, c, r = st_at[eid], sc_at.get(eid, none), sg_at.get(eid, none)
            ts = st_ts[s]
            grip, ee = st_grip[s], st_ee[s]
            lab_s = lab_at.get(eid, none)
            tau1, tau2 = _thresholds_for(self.thresholds, row[S.TASK], eid)
            yield EpisodeData(
                episode_id=eid, task=row[S.TASK], success=bool(row[S.SUCCESS]), tau1=tau1, tau2=tau2,
                failure_step=row.get(S.FAILURE_STEP), failure_mode=row.get(S.FAILURE_MODE),
                step=st_step[s], time_ns=ts - ts[0], time0_ns=int(ts[0]),
                gripper=None if np.isnan(grip).all() else grip,
                ee=None if np.isnan(ee).all() else ee,
                chunk_step=sc_step[c], g=sc_g[c], chunk_code=sc_code[c], predicted=sc_p0[c],
                person_code=None if sc_person is None else sc_person[c],
                annotations=ann_by.get(eid, self.annotations.head(0)) if self.has_annotations else None,
                label=lab_p[lab_s] if lab_s.stop - lab_s.start == s.stop - s.start else None,
                subtask_start=sub_start[sub_at.get(eid, none)],
                seg_start=sg_cols[0][r], seg_end=sg_cols[1][r], seg_code=sg_cols[2][r], seg_mean=sg_cols[3][r],
                frames={cam: Frames(fs[f], ft[f], fm[f.start:f.stop], fi[f.start:f.stop])
                        for cam, (at, fs, ft, fm, fi) in cams.items() if (f := at.get(eid)) is not None},
            )


PERSON_CLASS = "person_class"  # column the view adds to `scores`: the person's class of the chunk (or null)


def person_codes(scores: pl.DataFrame) -> np.ndarray:
    """int8 class code of the person's class per chunk (index into schema.CLASSES), -1 where none."""
    return scores[PERSON_CLASS].replace_strict(CLASS_CODE, default=-1, return_dtype=pl.Int8).to_numpy()


def _frames_arrays(df: pl.DataFrame) -> tuple:
    df = df.sort(S.EPISODE_ID, S.STEP)
    return (_slices(df[S.EPISODE_ID]), df[S.STEP].to_numpy().astype(np.int64),
            df[S.TIMESTAMP_NS].to_numpy().astype(np.int64), pa.array(df[S.MEDIA_TYPE].to_list(), pa.utf8()),
            df[S.IMAGE].to_arrow().cast(pa.large_binary()))  # 64-bit offsets: a batch may pass 2 GiB


def _slices(ids: pl.Series) -> dict[str, slice]:
    """Row span of each id in a column sorted by id."""
    arr = ids.to_numpy()
    if len(arr) == 0:
        return {}
    change = np.flatnonzero(arr[1:] != arr[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(arr)]])
    return {arr[a]: slice(int(a), int(b)) for a, b in zip(starts, ends, strict=True)}


def _thresholds_for(thresholds: dict[str, tuple[float, float]], task: str | None, eid: str) -> tuple[float, float]:
    if task in thresholds:
        return thresholds[task]
    if "" in thresholds:
        return thresholds[""]
    if len(set(thresholds.values())) == 1:
        return next(iter(thresholds.values()))
    raise CarfError(f"no thresholds recorded for task {task!r}", episode=eid,
                    hint="pass --tau1 and --tau2, or re-run `carf score`")
