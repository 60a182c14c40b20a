"""The segment viewer: scored episodes as Rerun recordings, logged by columns.

One recording per episode, all under one application (``ViewConfig.application_id``), so the
viewer's recording list steps through a hundred failed episodes with one click each and the one
default layout (``blueprint.py``) applies to every one of them. A second application
(``ViewConfig.dataset_application_id``) holds one recording of the dataset-level view: the
histogram of g with the thresholds, class counts per episode and the list of all segments, each
naming the episode (= the recording) it leads to. A view is a folder with one .rrd per recording
(``dataset.rrd``, ``0000_<episode>.rrd``, ...): the Rerun 0.41 viewer shows one recording per file.

Each episode recording has two timelines, ``step`` (sequence) and ``time`` (duration since the
episode's first step), and these entities:

    importance/g            g of the chunk starting at each step; line colour = its class
    importance/tau1, tau2   the thresholds, as horizontal lines
    importance/failure      the recorded failure step (when known), as a marker
    progress/predicted      the scorer's p̂_t (first value of the chunk starting at t)
    progress/label          the progress label (successful episodes)
    gripper/state           the gripper signal, 0 open .. 1 closed
    gripper/subtask_start   a marker at each subtask boundary
    events                  a text event at each segment start (class, span, mean g), subtask
                            start and the recorded failure
    camera/<name>           the frames, logged encoded (never decoded)
    world/path, world/arrows, world/ee, world/failure
                            the end-effector path coloured by class, arrows for the motion,
                            the current position, the failure position (when ee_pos is known)
    histogram/...           the dataset's histogram of g (static, the same in every recording)

Speed: every time-varying entity is sent with one ``send_columns`` call per episode (never one
``rr.log`` per step), its columns built straight from Arrow, and the episode files are written on
worker threads while the next episodes are logged; ``benchmarks/view.py`` measures the difference.
See ``docs/viewer.md``.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import rerun as rr

from carf_data import schema as S
from carf_data.errors import CarfError
from carf_data.segments import CODE as CLASS_CODE  # the score stage's class codes (index into schema.CLASSES)
from carf_data.store import Dataset

# The one class -> colour map (RGB): green progressive, red failure-critical, grey indeterminate.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    S.PROGRESSIVE: (46, 160, 67),
    S.FAILURE_CRITICAL: (218, 54, 51),
    S.INDETERMINATE: (150, 150, 150),
    S.SUCCESS_CLASS: (66, 133, 244),
}
TAU1_COLOR = CLASS_COLORS[S.PROGRESSIVE]
TAU2_COLOR = CLASS_COLORS[S.FAILURE_CRITICAL]
FAILURE_COLOR = (255, 200, 0)
PREDICTED_COLOR = (66, 133, 244)
LABEL_COLOR = (255, 255, 255)
GRIPPER_COLOR = (200, 120, 255)

# ---- entity paths and timelines (blueprint.py and the tests read these) ---------------------------
STEP_TIMELINE = "step"
TIME_TIMELINE = "time"
EPISODE_TIMELINE = "episode"  # the dataset recording: one tick per episode

IMPORTANCE = "importance"
IMPORTANCE_G = "importance/g"
TAU1_LINE = "importance/tau1"
TAU2_LINE = "importance/tau2"
FAILURE_MARKER = "importance/failure"
PROGRESS = "progress"
PROGRESS_PREDICTED = "progress/predicted"
PROGRESS_LABEL = "progress/label"
GRIPPER = "gripper"
GRIPPER_STATE = "gripper/state"
SUBTASK_START = "gripper/subtask_start"
EVENTS = "events"
CAMERA = "camera"
WORLD = "world"
WORLD_PATH = "world/path"
WORLD_ARROWS = "world/arrows"
WORLD_EE = "world/ee"
WORLD_FAILURE = "world/failure"
HISTOGRAM = "histogram"
HISTOGRAM_BARS = "histogram/bars"
HISTOGRAM_THRESHOLDS = "histogram/thresholds"
HISTOGRAM_AXIS = "histogram/axis"
DATASET = "dataset"
DATASET_COUNTS = "dataset/counts"  # dataset/counts/<class>
DATASET_SEGMENTS = "dataset/segments"
DATASET_SUMMARY = "dataset/summary"


def camera_entity(camera: str) -> str:
    return f"{CAMERA}/{camera}"


@dataclass(frozen=True)
class ViewConfig:
    """Defaults of the viewer (the CLI reads them from here)."""

    application_id: str = "carf"
    dataset_application_id: str = "carf_dataset"
    default_name: str = "segments"  # DS/views/<name>/ when tasks have different thresholds
    views_dir: str = "views"
    arrow_every: int = 6  # one motion arrow in 3D every this many steps
    arrow_lookahead: int = 4  # an arrow points from ee[t] to ee[t + lookahead]
    histogram_bins: int = 40
    web_port: int = 9090
    grpc_port: int = 9876
    serve_wait_s: float = 20.0  # how long to wait for the web viewer's port to open
    write_threads: int = 2  # episode files encoded and written beside the logging (rerun releases the GIL)


DEFAULTS = ViewConfig()


@dataclass
class ViewResult:
    """What `show` did: ``message`` is the line to print, ``path`` the folder of .rrd written."""

    message: str
    path: Path | None
    url: str | None = None
    recordings: int = 0
    pid: int | None = None  # the spawned viewer / web server, when one was started


# ---- data ----------------------------------------------------------------------------------------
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

    @property
    def chunk_class(self) -> np.ndarray:
        return _CLASS_NAMES[self.chunk_code]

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
                label=lab_p[lab_s] if lab_s.stop - lab_s.start == s.stop - s.start else None,
                subtask_start=sub_start[sub_at.get(eid, none)],
                seg_start=sg_cols[0][r], seg_end=sg_cols[1][r], seg_code=sg_cols[2][r], seg_mean=sg_cols[3][r],
                frames={cam: Frames(fs[f], ft[f], fm[f.start:f.stop], fi[f.start:f.stop])
                        for cam, (at, fs, ft, fm, fi) in cams.items() if (f := at.get(eid)) is not None},
            )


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


def stored_thresholds(ds: Dataset) -> dict[str, tuple[float, float]]:
    """The effective (tau1, tau2) per task that `carf score` recorded ({} if none), as pairs."""
    from carf_data.score import stored_thresholds as recorded  # the score stage reads its own record

    return {t: (float(v["tau1"]), float(v["tau2"])) for t, v in (recorded(ds) or {}).items()}


def resolve_thresholds(ds: Dataset, tau1: float | None, tau2: float | None) -> dict[str, tuple[float, float]]:
    """Stored thresholds with ``tau1``/``tau2`` overriding them (for every task)."""
    stored = stored_thresholds(ds)
    if tau1 is None and tau2 is None:
        if not stored:
            raise CarfError("the score stage recorded no thresholds (tau1, tau2)", path=str(ds.path),
                            hint="pass --tau1 and --tau2, or re-run `carf score DS`")
        return stored
    if not stored and (tau1 is None or tau2 is None):
        raise CarfError("only one threshold given and none recorded", path=str(ds.path),
                        hint="pass both --tau1 and --tau2")
    base = stored or {"": (tau1, tau2)}
    out = {k: (float(v[0] if tau1 is None else tau1), float(v[1] if tau2 is None else tau2)) for k, v in base.items()}
    from carf_data.thresholds import check_pair

    for a, b in out.values():
        check_pair(a, b)  # the score stage's own rule: finite, tau2 < tau1
    return out


def load_view(ds: Dataset, *, include_success: bool = False, name: str | None = None, tau1: float | None = None,
              tau2: float | None = None, episodes: list[str] | None = None) -> ViewData:
    """Read and filter the tables a view shows; re-classify from stored g when thresholds are given."""
    if not ds.has(S.SCORES):
        raise CarfError("has no scores yet", path=str(ds.path), hint="run `carf score DS` first")
    eps = ds.read(S.EPISODES)
    if episodes:
        known = set(eps[S.EPISODE_ID].to_list())
        missing = [e for e in episodes if e not in known]
        if missing:
            some = ", ".join(sorted(known)[:3])
            raise CarfError(f"no episode {missing[0]!r}", path=str(ds.path), hint=f"episode ids look like {some}")
        eps = eps.filter(pl.col(S.EPISODE_ID).is_in(episodes))
    else:
        keep = pl.col(S.SUCCESS).eq(False)
        if include_success:
            keep = keep | pl.col(S.SUCCESS).eq(True)
        eps = eps.filter(keep)
    if eps.is_empty():
        raise CarfError("no failed episodes to show", path=str(ds.path),
                        hint="pass --include-success to show successful ones")
    eps = eps.sort(pl.col(S.SUCCESS).cast(pl.Int8), S.EPISODE_ID)  # failed first
    ids = eps[S.EPISODE_ID].to_list()
    sel = pl.col(S.EPISODE_ID).is_in(ids)

    thresholds = resolve_thresholds(ds, tau1, tau2)
    reclassified = tau1 is not None or tau2 is not None
    if reclassified:
        from carf_data.score import reclassify  # the score stage's own rule (eq. 8), no model

        scores, segments = reclassify(ds, tau1, tau2)
        scores, segments = scores.filter(sel), segments.filter(sel)
    else:
        scores = ds.scan(S.SCORES).filter(sel).collect()
        if ds.has(S.SEGMENTS):
            segments = ds.scan(S.SEGMENTS).filter(sel).collect()
        else:
            from carf_data.segments import segments_frame

            segments = segments_frame(scores)
    if name is None:
        # Named after its thresholds, so two choices give two views side by side.
        pairs = set(thresholds.values())
        name = "tau1={:g}_tau2={:g}".format(*pairs.pop()) if len(pairs) == 1 else DEFAULTS.default_name
    steps = ds.scan(S.STEPS).filter(sel).select(S.EPISODE_ID, S.STEP, S.TIMESTAMP_NS, S.GRIPPER, S.EE_POS).collect()
    subtasks = ds.scan(S.SUBTASKS).filter(sel).collect() if ds.has(S.SUBTASKS) else None
    labels = ds.scan(S.LABELS).filter(sel).collect() if ds.has(S.LABELS) else None
    frames = {cam: ds.scan(S.frames_table(cam)).filter(sel) for cam in ds.cameras()}
    # Cameras with no frame in the shown episodes get no panel.
    frames = {c: lf for c, lf in frames.items() if lf.select(pl.len()).collect().item()}
    return ViewData(name=name, episodes=eps, thresholds=thresholds, scores=scores, segments=segments, steps=steps,
                    subtasks=subtasks, labels=labels, frames=frames,
                    reclassified=reclassified)


# ---- logging -------------------------------------------------------------------------------------
def rgba(rgb: tuple[int, int, int], alpha: int = 255) -> int:
    """Rerun's packed 0xRRGGBBAA colour."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | alpha


_CLASS_RGBA = {c: rgba(v) for c, v in CLASS_COLORS.items()}


_CLASS_NAMES = np.asarray(S.CLASSES, dtype=object)
_CODE_RGBA = np.array([_CLASS_RGBA[c] for c in S.CLASSES], np.uint32)


def class_codes(classes) -> np.ndarray:
    """int8 code (index into ``schema.CLASSES``) per class name."""
    return (pl.Series(values=np.asarray(classes, dtype=object), dtype=pl.String)
            .replace_strict(CLASS_CODE, return_dtype=pl.Int8).to_numpy())


def class_colors(classes) -> np.ndarray:
    """Packed RGBA colour per class name."""
    return _CODE_RGBA[class_codes(classes)]


def _times(step: np.ndarray, time_ns: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(STEP_TIMELINE, sequence=step),
            rr.TimeColumn(TIME_TIMELINE, duration=np.asarray(time_ns, "timedelta64[ns]"))]


# ---- component columns straight from Arrow --------------------------------------------------------
# Rerun's archetype constructors and `Archetype.columns` convert their inputs in Python (a list
# comprehension per blob or strip, validators per field): at 150 frames and a dozen entities per
# episode that was most of the logging time. These helpers build the same Arrow arrays from numpy
# in a few vectorised calls and hand them over with the archetype's own component descriptors, so
# the chunks written are the ones `rr.<Archetype>.columns(...)` would have made.
class _Column:
    """A component column (one list of values per row), in the shape `send_columns` takes."""

    __slots__ = ("array", "descriptor")

    def __init__(self, descriptor: rr.ComponentDescriptor, array: pa.Array):
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _Batch:
    """One component batch (all instances of one static row)."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array):
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _Static:
    """A static row of an archetype from Arrow batches: what `rec.log(path, rr.<Archetype>(...), static=True)` logs."""

    def __init__(self, archetype: type, **values):
        self.batches = [rr.DescribedComponentBatch(_Batch(_arrow(archetype, k, v)), _component(archetype, k)[0])
                        for k, v in values.items()]

    def as_component_batches(self) -> list:
        return self.batches


@functools.cache
def _component(archetype: type, name: str) -> tuple[rr.ComponentDescriptor, pa.DataType]:
    """Descriptor and Arrow type of field ``name`` of ``archetype``, as rerun's own logging names them."""
    batch = next(f for f in archetype.__attrs_attrs__ if f.name == name).converter.__self__
    descr = rr.ComponentDescriptor(f"{archetype.archetype_short_name()}:{name}", component_type=batch._COMPONENT_TYPE,
                                   archetype=archetype.archetype())
    return descr, batch._ARROW_DATATYPE


def _arrow(archetype: type, name: str, values) -> pa.Array:
    """``values`` (numpy, a list, or Arrow already) as the component's Arrow type."""
    typ = _component(archetype, name)[1]
    if isinstance(values, pa.Array):
        return values if values.type == typ else values.cast(typ)
    if pa.types.is_fixed_size_list(typ):  # Vec3D-like: (N, 3) floats
        return _arrow_vec3(np.asarray(values), typ)
    if isinstance(values, np.ndarray):
        return pa.array(values.astype(typ.to_pandas_dtype(), copy=False), typ)
    return pa.array(values if isinstance(values, (list, tuple)) else [values], typ)


def _arrow_vec3(points: np.ndarray, typ: pa.DataType) -> pa.Array:
    flat = np.ascontiguousarray(points, np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), type=typ)


def _col(archetype: type, name: str, values, offsets: np.ndarray | None = None) -> _Column:
    """A column of ``archetype.name``: one value per row, or rows split at ``offsets`` (int32, leading 0)."""
    arr = _arrow(archetype, name, values)
    if offsets is None:
        offsets = np.arange(len(arr) + 1, dtype=np.int32)
    return _Column(_component(archetype, name)[0], pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), arr))


def _blobs(binary: pa.Array, episode_id: str) -> pa.Array:
    """One episode's frames (Arrow large_binary, maybe a slice of a batch's) as rerun blobs
    (list<uint8>, int32 offsets), sharing the bytes: no copy and no Python per blob."""
    if binary.type != pa.large_binary():
        binary = binary.cast(pa.large_binary())
    if binary.null_count:
        raise CarfError(f"{binary.null_count} frame(s) have no image bytes", episode=episode_id,
                        hint="re-run `carf ingest`")
    _, offsets, data = binary.buffers()
    off = np.frombuffer(offsets, np.int64, count=len(binary) + 1, offset=binary.offset * 8)
    start, size = int(off[0]), int(off[-1] - off[0])
    if size >= 2**31:  # rerun's blobs have 32-bit offsets
        raise CarfError(f"a camera's frames of this episode take {size / 2**30:.1f} GiB (rerun's limit is 2 GiB)",
                        episode=episode_id, hint="pass fewer --episode or ingest smaller frames")
    values = pa.Array.from_buffers(pa.uint8(), size, [None, data.slice(start, size)])
    return pa.ListArray.from_arrays(pa.array((off - start).astype(np.int32)), values,
                                    type=_component(rr.EncodedImage, "blob")[1])


def _span(a: int, b: int) -> str:
    return f"steps {a}–{b - 1} ({b - a})"


@functools.lru_cache(maxsize=1024)
def _style(path: str, value: float | None = None) -> rr.AsComponents:
    """The static look of a series (name, colour, width): built once, logged into every recording."""
    if path == IMPORTANCE_G:
        return rr.SeriesLines(names="g (line colour = class)", widths=3.0)
    if path in (TAU1_LINE, TAU2_LINE):
        label, color = ("τ1", TAU1_COLOR) if path == TAU1_LINE else ("τ2", TAU2_COLOR)
        return rr.SeriesLines(colors=rgba(color), names=f"{label} = {value:+.3f}", widths=1.5)
    if path == PROGRESS_PREDICTED:
        return rr.SeriesLines(colors=rgba(PREDICTED_COLOR), names="predicted p̂", widths=2.0)
    if path == PROGRESS_LABEL:
        return rr.SeriesLines(colors=rgba(LABEL_COLOR), names="label", widths=1.5)
    if path == GRIPPER_STATE:
        return rr.SeriesLines(colors=rgba(GRIPPER_COLOR), names="gripper (1 = closed)")
    if path == SUBTASK_START:
        return rr.SeriesPoints(colors=rgba((255, 255, 255)), markers="Down", marker_sizes=6.0, names="subtask boundary")
    if path == FAILURE_MARKER:
        return rr.SeriesPoints(colors=rgba(FAILURE_COLOR), markers="Cross", marker_sizes=8.0, names="recorded failure")
    raise KeyError(path)


def log_episode(rec: rr.RecordingStream, ep: EpisodeData, cfg: ViewConfig = DEFAULTS) -> None:
    """Send one episode's recording: one ``send_columns`` per time-varying entity."""
    send = rec.send_columns

    def static(path: str, value: float | None = None) -> None:
        _log_shared(rec, path, _style(path, value))

    step_t = _times(ep.step, ep.time_ns)
    if len(ep.chunk_step):
        chunk_ns = ep.chunk_time_ns()
        ct = _times(ep.chunk_step, chunk_ns)
        static(IMPORTANCE_G)
        send(IMPORTANCE_G, ct, [_scalars(ep.g), _col(rr.SeriesLines, "colors", _CODE_RGBA[ep.chunk_code])])
        end_t = _times(ep.chunk_step[[0, -1]], chunk_ns[[0, -1]])
        for path, tau in ((TAU1_LINE, ep.tau1), (TAU2_LINE, ep.tau2)):
            static(path, tau)
            send(path, end_t, [_scalars(np.full(2, tau))])
        static(PROGRESS_PREDICTED)
        send(PROGRESS_PREDICTED, ct, [_scalars(ep.predicted)])
    if ep.label is not None:
        static(PROGRESS_LABEL)
        send(PROGRESS_LABEL, step_t, [_scalars(ep.label)])
    if ep.gripper is not None:
        static(GRIPPER_STATE)
        send(GRIPPER_STATE, step_t, [_scalars(ep.gripper)])
    in_ep = ep.subtask_start[(ep.subtask_start > 0) & (ep.subtask_start < len(ep.step))]
    if len(in_ep):
        static(SUBTASK_START)
        send(SUBTASK_START, _times(in_ep, ep.time_ns[in_ep]), [_scalars(np.full(len(in_ep), 1.1))])

    failure = ep.failure_step if ep.failure_step is not None and 0 <= ep.failure_step < len(ep.step) else None
    if failure is not None and len(ep.chunk_step):
        i = int(np.clip(np.searchsorted(ep.chunk_step, failure, side="right") - 1, 0, len(ep.g) - 1))
        static(FAILURE_MARKER)
        send(FAILURE_MARKER, _times(np.array([failure]), ep.time_ns[[failure]]), [_scalars(ep.g[[i]])])

    _log_events(rec, ep, failure)
    for cam, fr in ep.frames.items():
        # Frames keep their own timestamps, put on the episode's clock (since its first step).
        send(camera_entity(cam), _times(fr.step, fr.timestamp_ns - ep.time0_ns),
             [_col(rr.EncodedImage, "blob", _blobs(fr.blob, ep.episode_id)), _col(rr.EncodedImage, "media_type", fr.media)])
    if ep.ee is not None:
        code = ep.step_code()
        log_world_static(rec, ep, code, failure, cfg)
        send(WORLD_EE, step_t, [_col(rr.Points3D, "positions", ep.ee), _col(rr.Points3D, "colors", _CODE_RGBA[code]),
                                _col(rr.Points3D, "radii", np.full(len(code), -7.0, np.float32))])


def _scalars(values: np.ndarray) -> _Column:
    return _col(rr.Scalars, "scalars", np.asarray(values, np.float64))


def _log_events(rec: rr.RecordingStream, ep: EpisodeData, failure: int | None) -> None:
    """One text event per segment start (class, span, mean g), subtask start and recorded failure."""
    names = _CLASS_NAMES[ep.seg_code]
    text = [f"{c} · {_span(x, y)} · mean g {m:+.3f}"
            for x, y, c, m in zip(ep.seg_start.tolist(), ep.seg_end.tolist(), names, ep.seg_mean.tolist(), strict=True)]
    level = list(names)
    color = [_CODE_RGBA[ep.seg_code]]
    steps = [ep.seg_start]
    k = len(ep.subtask_start)
    text += [f"subtask {i + 1} starts" for i in range(k)]
    level += ["subtask"] * k
    color.append(np.full(k, rgba((255, 255, 255)), np.uint32))
    steps.append(ep.subtask_start)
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
    rec.send_columns(EVENTS, _times(steps_a, t), [
        _col(rr.TextLog, "text", [text[i] for i in order]), _col(rr.TextLog, "level", [level[i] for i in order]),
        _col(rr.TextLog, "color", np.concatenate(color)[order])])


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
    strip_t = _component(rr.LineStrips3D, "strips")[1]
    strips = pa.ListArray.from_arrays(pa.array(offsets), _arrow_vec3(ee[gather], strip_t.value_type), type=strip_t)
    rec.log(WORLD_PATH, _Static(rr.LineStrips3D, strips=strips, colors=_CODE_RGBA[cls[starts]],
                                radii=np.array([-3.0], np.float32)), static=True)
    idx = np.arange(0, n, max(1, cfg.arrow_every))
    # The motion the step's action commands, seen as where the end effector goes next.
    vec = ee[np.minimum(idx + cfg.arrow_lookahead, n - 1)] - ee[idx]
    _log_shared(rec, WORLD, _Z_UP)  # robot frames are z-up
    rec.log(WORLD_ARROWS, _Static(rr.Arrows3D, vectors=vec, origins=ee[idx], colors=_CODE_RGBA[cls[idx]],
                                  radii=np.array([-2.0], np.float32)), static=True)
    if failure is not None:
        rec.log(WORLD_FAILURE, _Static(rr.Points3D, positions=ee[[failure]], radii=np.array([-5.0], np.float32),
                                       colors=np.array([rgba(FAILURE_COLOR)], np.uint32),
                                       labels=[f"failure @ {failure}"], show_labels=[True]), static=True)


_Z_UP = rr.ViewCoordinates.RIGHT_HAND_Z_UP


# ---- the histogram of g (drawn in 2D so the thresholds can be drawn in) ---------------------------
HIST_WIDTH = 100.0  # scene units of the histogram's x axis
HIST_HEIGHT = 50.0  # height of the tallest bar


@dataclass
class Histogram:
    """Stacked bars of g per class over failed chunks, in scene units (y grows upwards as -y)."""

    edges: np.ndarray  # (B+1,) g values
    counts: dict[str, np.ndarray]  # class -> (B,) chunks per bin
    thresholds: list[tuple[float, float]]
    lo: float
    hi: float

    def x(self, g) -> np.ndarray:
        return (np.asarray(g, np.float64) - self.lo) / (self.hi - self.lo) * HIST_WIDTH

    @property
    def total(self) -> int:
        return int(sum(int(c.sum()) for c in self.counts.values()))


_HIST_CLASSES = (S.FAILURE_CRITICAL, S.INDETERMINATE, S.PROGRESSIVE)


def histogram(g: np.ndarray, classes: np.ndarray, thresholds: list[tuple[float, float]], bins: int) -> Histogram:
    """Counts of g per bin and class; the range covers g and every threshold, padded by 5 %."""
    g = np.asarray(g, np.float64)
    vals = np.concatenate([g, np.ravel(thresholds)]) if len(thresholds) else g
    lo, hi = (float(vals.min()), float(vals.max())) if len(vals) else (-1.0, 1.0)
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    lo, hi = lo - pad, hi + pad
    edges = np.linspace(lo, hi, bins + 1)
    counts = {c: np.histogram(g[classes == c], edges)[0] for c in _HIST_CLASSES}
    return Histogram(edges=edges, counts=counts, thresholds=sorted(set(thresholds)), lo=lo, hi=hi)


def histogram_drawing(h: Histogram) -> list[tuple[str, rr.AsComponents]]:
    """The histogram as static 2D archetypes: stacked class-coloured bars, the tau lines, an axis
    with ticks. Built once per view, logged into every recording."""
    parts: list[tuple[str, rr.AsComponents]] = []
    total = sum(h.counts.values())
    scale = HIST_HEIGHT / max(1, int(total.max()) if len(total) else 1)
    x0, x1 = h.x(h.edges[:-1]), h.x(h.edges[1:])
    xc, half = (x0 + x1) / 2, (x1 - x0) * 0.45
    # Bars as thick vertical line strips (Boxes2D draws outlines only), stacked per class.
    bars, colors, radii = [], [], []
    bottom = np.zeros(len(x0))
    for c in _HIST_CLASSES:
        hgt = h.counts[c] * scale
        for i in np.flatnonzero(hgt > 0):  # one strip per non-empty bin, at most `bins` per class
            bars.append([[xc[i], -bottom[i]], [xc[i], -(bottom[i] + hgt[i])]])
            colors.append(_CLASS_RGBA[c])
            radii.append(half[i])
        bottom += hgt
    if bars:
        parts.append((HISTOGRAM_BARS, rr.LineStrips2D(bars, colors=np.asarray(colors, np.uint32),
                                                     radii=np.asarray(radii, np.float32))))
    strips, labels, cols, tops = [], [], [], []
    for k, (t1, t2) in enumerate(h.thresholds):
        for tau, name, color, side in ((t1, "τ1", TAU1_COLOR, 1), (t2, "τ2", TAU2_COLOR, -1)):
            x = float(h.x(tau))
            strips.append([[x, 2.0], [x, -HIST_HEIGHT * 1.1]])
            labels.append(f"{name} = {tau:+.3f}")
            cols.append(rgba(color))
            # Label above the line, pushed outwards so that tau1's and tau2's never overlap.
            tops.append([x + side * 7.0, -HIST_HEIGHT * 1.17 - 4.0 * k])
    if strips:
        parts.append((HISTOGRAM_THRESHOLDS, rr.LineStrips2D(strips, colors=cols, labels=labels, radii=-2.0,
                                                           show_labels=False)))
        parts.append((f"{HISTOGRAM_THRESHOLDS}/labels", rr.Points2D(tops, colors=cols, labels=labels, radii=-0.1,
                                                                   show_labels=True)))
    ticks = np.array(sorted({h.lo + (h.hi - h.lo) * 0.02, 0.0 if h.lo < 0 < h.hi else h.lo, h.hi - (h.hi - h.lo) * 0.02}))
    parts.append((HISTOGRAM_AXIS, rr.LineStrips2D([[[0.0, 0.0], [HIST_WIDTH, 0.0]]], colors=rgba((200, 200, 200)),
                                                 radii=-1.0)))
    parts.append((f"{HISTOGRAM_AXIS}/ticks", rr.Points2D(np.stack([h.x(ticks), np.full(len(ticks), 4.0)], 1),
                                                   labels=[f"g = {t:+.2f}" for t in ticks], radii=-2.0,
                                                   colors=rgba((200, 200, 200)), show_labels=True)))
    parts.append((f"{HISTOGRAM_AXIS}/title", rr.Points2D([[HIST_WIDTH / 2, -HIST_HEIGHT * 1.32]], radii=-0.1, show_labels=True,
                                                   labels=f"g of {h.total} failed chunks · tallest bin "
                                                          f"{int(total.max()) if len(total) else 0}",
                                                   colors=rgba((200, 200, 200)))))
    return parts


def log_static(rec: rr.RecordingStream, parts: list[tuple[str, rr.AsComponents]]) -> None:
    for path, archetype in parts:
        _log_shared(rec, path, archetype)


# ---- the dataset recording ----------------------------------------------------------------------
def log_dataset(rec: rr.RecordingStream, data: ViewData, drawing: list[tuple[str, rr.AsComponents]]) -> None:
    """Histogram, class counts per episode (on the ``episode`` timeline), the segment list, a summary."""
    log_static(rec, drawing)
    ids = data.episodes[S.EPISODE_ID].to_list()
    index = {e: i for i, e in enumerate(ids)}
    counts = (data.scores.group_by(S.EPISODE_ID, S.SEGMENT_CLASS).len()
              .pivot(on=S.SEGMENT_CLASS, index=S.EPISODE_ID, values="len"))
    counts = pl.DataFrame({S.EPISODE_ID: ids}).join(counts, on=S.EPISODE_ID, how="left").fill_null(0)
    ep_t = [rr.TimeColumn(EPISODE_TIMELINE, sequence=np.arange(len(ids)))]
    for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE):
        if c not in counts.columns:
            continue
        path = f"{DATASET_COUNTS}/{c}"
        rec.log(path, rr.SeriesLines(colors=_CLASS_RGBA[c], names=f"{c} chunks", widths=2.0), static=True)
        rec.send_columns(path, ep_t, rr.Scalars.columns(scalars=counts[c].to_numpy().astype(np.float64)))
    seg = data.segments.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS).sort(S.EPISODE_ID, S.START_STEP)
    if len(seg):
        e, a, b = seg[S.EPISODE_ID].to_list(), seg[S.START_STEP].to_list(), seg[S.END_STEP].to_list()
        c, m = seg[S.SEGMENT_CLASS].to_list(), seg[S.MEAN_IMPORTANCE].to_list()
        text = [f"{ei} · {ci} · {_span(ai, bi)} · mean g {mi:+.3f}" for ei, ai, bi, ci, mi in zip(e, a, b, c, m, strict=True)]
        rec.send_columns(DATASET_SEGMENTS, [rr.TimeColumn(EPISODE_TIMELINE, sequence=[index[x] for x in e])],
                         rr.TextLog.columns(text=text, level=c, color=class_colors(np.asarray(c, object))))
    rec.log(DATASET_SUMMARY, rr.TextDocument(_summary_markdown(data, counts), media_type="text/markdown"),
            static=True)


def _summary_markdown(data: ViewData, counts: pl.DataFrame) -> str:
    thr = "; ".join(f"{k or 'all tasks'}: τ1 = {a:+.3f}, τ2 = {b:+.3f}" for k, (a, b) in data.thresholds.items())
    how = "re-classified from the stored g" if data.reclassified else "as `carf score` classified them"
    cols = [c for c in (S.PROGRESSIVE, S.FAILURE_CRITICAL, S.INDETERMINATE) if c in counts.columns]
    worst = counts.sort(S.FAILURE_CRITICAL if S.FAILURE_CRITICAL in cols else S.EPISODE_ID, descending=True)
    lines = [
        f"# {data.name}", "",
        f"{len(data.episodes)} episodes, thresholds {thr} ({how}).", "",
        "Each episode is a recording of its own (application `carf`, named after the episode): pick one in the "
        "recordings list on the left to see its importance, progress, gripper, camera and 3D path. The segment "
        "list here names the episode each segment belongs to.", "",
        "| episode | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols),
    ]
    for row in worst.head(50).iter_rows(named=True):
        lines.append(f"| {row[S.EPISODE_ID]} | " + " | ".join(str(row[c]) for c in cols) + " |")
    if len(worst) > 50:
        lines.append(f"| … {len(worst) - 50} more | " + " | ".join("" for _ in cols) + " |")
    lines += ["", "## Classes before / spanning / after the recorded failure_step", ""] + _position_lines(data)
    return "\n".join(lines)


def _position_lines(data: ViewData) -> list[str]:
    """failure_position's headline and per-mode table for the shown (failed) episodes, as shown."""
    from carf_data import failure_position

    sc = data.scores
    horizon = int(sc[S.PROGRESS_PRED].list.len()[0]) if len(sc) else 1
    return failure_position.markdown(failure_position.summary(sc, data.episodes, horizon))


# ---- writing, spawning, serving ------------------------------------------------------------------
def rerun_binary() -> str | None:
    """The `rerun` executable shipped with rerun-sdk (or on PATH)."""
    try:
        import rerun_cli

        p = Path(rerun_cli.__file__).parent / "rerun"
        if p.is_file():
            return str(p)
    except ImportError:
        pass
    return shutil.which("rerun")


def _recording(app: str, recording_id: str, name: str) -> tuple[rr.RecordingStream, rr.MemoryRecording]:
    rec = rr.RecordingStream(app, recording_id=recording_id)
    mem = rec.memory_recording()
    rec.send_recording_name(name)
    return rec, mem


_SHARED_CHUNKS: dict[tuple[str, int], tuple[rr.AsComponents, rr.chunk.Chunk]] = {}


def _log_shared(rec, entity_path: str, archetype: rr.AsComponents) -> None:
    if isinstance(rec, ChunkRecording):
        rec.log_shared(entity_path, archetype)
    else:
        rec.log(entity_path, archetype, static=True)


class ChunkRecording:
    """A recording built as chunks and written with `ChunkStore.write_rrd`: the two calls of
    `RecordingStream` that the viewer uses (`send_columns`, static `log`), without a stream.

    Why: each `RecordingStream` keeps about as much memory as it was sent until the process exits
    (1.7 MB per sample-sized episode), so a thousand episodes would hold gigabytes. Chunks go away
    with the file written."""

    def __init__(self, name: str):
        self.chunks: list[rr.chunk.Chunk] = []
        self.log("/__properties", rr.archetypes.RecordingInfo(name=name), static=True)

    def send_columns(self, entity_path: str, indexes, columns) -> None:
        self.chunks.append(rr.chunk.Chunk.from_columns(entity_path, indexes, list(columns)))

    def log(self, entity_path: str, archetype: rr.AsComponents, static: bool = True) -> None:
        if not static:
            raise ValueError("ChunkRecording logs static data only; use send_columns for the rest")
        batches = archetype.as_component_batches()
        # One row holding all instances of each component.
        self.chunks.append(rr.chunk.Chunk.from_columns(
            entity_path, [], [b.partition([len(b.as_arrow_array())]) for b in batches]))

    def log_shared(self, entity_path: str, archetype: rr.AsComponents) -> None:
        """Static data that every recording of a view shares (styles, histogram): built into a chunk once."""
        key = (entity_path, id(archetype))
        hit = _SHARED_CHUNKS.get(key)
        if hit is None or hit[0] is not archetype:
            if len(_SHARED_CHUNKS) > 512:  # a long-lived process making many views: start over
                _SHARED_CHUNKS.clear()
            self.log(entity_path, archetype)
            _SHARED_CHUNKS[key] = hit = (archetype, self.chunks.pop())
        self.chunks.append(hit[1])

    def write(self, path: Path, application_id: str, recording_id: str) -> None:
        rr.chunk.ChunkStore.from_chunks(self.chunks).write_rrd(path, application_id=application_id,
                                                               recording_id=recording_id)


DATASET_FILE = "dataset.rrd"
BLUEPRINT_FILE = "carf.rbl"


def episode_file(index: int, episode_id: str) -> str:
    """File name of an episode's recording in a view folder: sorted like the episode list."""
    return f"{index:04d}_{_file_name(episode_id)}.rrd"


def write_view(data: ViewData, out_dir: Path, *, cfg: ViewConfig = DEFAULTS,
               on_episode: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write a view folder: ``dataset.rrd`` plus one .rrd per episode. Returns the files.

    One file per recording because the Rerun viewer (0.41) shows one recording per .rrd file; a
    folder of them opens as one dataset whose segments are the episodes. The folder is replaced
    atomically (written aside, then renamed)."""
    from carf_data import blueprint

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():  # say so before logging every episode, not after
        raise CarfError("exists and is not a folder", path=str(out_dir), hint="pass another --rrd folder")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    failed = data.scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    hist = histogram(failed[S.IMPORTANCE].to_numpy(), failed[S.SEGMENT_CLASS].to_numpy().astype(object),
                     list(data.thresholds.values()), cfg.histogram_bins)
    drawing = histogram_drawing(hist)
    n_eps = len(data.episodes)
    files = [DATASET_FILE]
    try:
        rec, mem = _recording(cfg.dataset_application_id, f"dataset@{data.name}", f"dataset · {data.name}")
        rec.send_blueprint(blueprint.dataset_blueprint())
        log_dataset(rec, data, drawing)
        (tmp / DATASET_FILE).write_bytes(mem.drain_as_bytes())
        ep_bp = blueprint.episode_blueprint(cameras=data.cameras, has_world=data.has_ee)
        # The layout once per folder (~100 kB): in the first episode's recording, which the viewer
        # applies to every recording of the application, and as a .rbl for opening single files.
        ep_bp.save(cfg.application_id, tmp / BLUEPRINT_FILE)
        with _Writer(cfg.write_threads) as writer:
            for i, ep in enumerate(data.iter_episodes()):
                rid, title = f"{ep.episode_id}@{data.name}", f"{ep.episode_id} · {data.name}"
                files.append(episode_file(i, ep.episode_id))
                if i == 0:  # a stream: the blueprint can only be sent through one
                    rec, mem = _recording(cfg.application_id, rid, title)
                    rec.send_blueprint(ep_bp)
                else:
                    rec = ChunkRecording(title)
                log_static(rec, drawing)
                log_episode(rec, ep, cfg)
                if i == 0:
                    (tmp / files[-1]).write_bytes(mem.drain_as_bytes())
                else:
                    writer.submit(rec.write, tmp / files[-1], cfg.application_id, rid)
                if on_episode is not None:
                    on_episode(i + 1, n_eps)
        _replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [out_dir / f for f in files]


class _Writer:
    """Runs the episode files' `write_rrd` on worker threads while the next episodes are logged.

    Encoding and writing a file (~2 ms per episode, in rerun's Rust code, which releases the GIL)
    was as long as logging it; overlapped, the view takes about the longer of the two. At most
    two files per thread wait, so memory stays that of a few episodes. The first error is raised
    on leaving the block, after every submitted write has finished."""

    def __init__(self, threads: int):
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(max(1, threads), thread_name_prefix="carf-rrd") if threads > 0 else None
        self.limit = 2 * max(1, threads)
        self.pending: list = []

    def submit(self, fn: Callable, *args) -> None:
        if self.pool is None:
            fn(*args)
            return
        if len(self.pending) >= self.limit:
            self.pending.pop(0).result()
        self.pending.append(self.pool.submit(fn, *args))

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc) -> None:
        try:
            for f in self.pending:
                f.result() if exc[0] is None else f.exception()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True)


def _replace_dir(new: Path, target: Path) -> None:
    """Put folder ``new`` at ``target`` (a folder or nothing); a previous view there is removed after the rename."""
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(target, old)
    os.replace(new, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def can_spawn_viewer() -> bool:
    """A native viewer can be opened: a display is set and the `rerun` executable exists."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and rerun_binary() is not None


def _port_open(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def serve_web(files: list[Path], cfg: ViewConfig = DEFAULTS) -> tuple[int, str]:
    """Start `rerun FILES --serve-web` on 127.0.0.1 in the background; return (pid, viewer URL)."""
    binary = rerun_binary()
    if binary is None:
        raise CarfError("the `rerun` executable is missing", hint="reinstall rerun-sdk")
    folder = files[0].parent
    for port in (cfg.web_port, cfg.grpc_port):
        if _port_open(port):
            raise CarfError(f"port {port} on 127.0.0.1 is in use (another viewer?)",
                            hint=f"stop it, or open the recordings with `rerun {folder}`")
    log = folder / "serve.log"
    cmd = [binary, *map(str, files), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(cfg.web_port),
           "--port", str(cfg.grpc_port)]
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)  # keeps serving after carf exits
    deadline = time.monotonic() + cfg.serve_wait_s
    while not _port_open(cfg.web_port):
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.kill()
            tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
            raise CarfError(f"the web viewer did not start ({tail[0]})", path=str(log))
        time.sleep(0.1)
    from urllib.parse import quote

    url = f"http://127.0.0.1:{cfg.web_port}/?url={quote(f'rerun+http://127.0.0.1:{cfg.grpc_port}/proxy', safe='')}"
    return proc.pid, url


def spawn_viewer(path: Path) -> int:
    """Open ``path`` in a native viewer, detached from carf; returns its pid."""
    proc = subprocess.Popen([rerun_binary(), str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    return proc.pid


def _file_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name).strip("._") or DEFAULTS.default_name


def default_path(ds: Dataset, name: str, cfg: ViewConfig = DEFAULTS) -> Path:
    """DS/views/<name>/, the folder of a view's recordings."""
    return ds.path / cfg.views_dir / _file_name(name)


def show(ds: Dataset, *, rrd: Path | None = None, serve: bool = False, include_success: bool = False,
         name: str | None = None, tau1: float | None = None, tau2: float | None = None,
         episodes: list[str] | None = None, on_episode: Callable[[int, int], None] | None = None) -> ViewResult:
    """Write the segment view of ``ds`` and open it where it can be opened.

    The view is a folder of recordings (``dataset.rrd`` and one .rrd per episode). ``rrd``: write
    the folder there (and only write). ``serve``: also start the web viewer on 127.0.0.1. Otherwise a
    native viewer opens when a display is available, else the folder goes to DS/views/<name>/ and the
    message says how to open it. ``tau1``/``tau2`` re-classify the stored g (no scorer run); ``name``
    defaults to "tau1=<tau1>_tau2=<tau2>" (the thresholds in effect; "segments" if tasks differ).
    """
    data = load_view(ds, include_success=include_success, name=name, tau1=tau1, tau2=tau2, episodes=episodes)
    path = Path(rrd) if rrd is not None else default_path(ds, data.name)
    files = write_view(data, path, on_episode=on_episode)
    ds.record_stage("view", {"name": data.name, "path": str(path), "include_success": include_success,
                             "thresholds": {k: list(v) for k, v in data.thresholds.items()},
                             "episodes": len(data.episodes)},
                    ds.table_fingerprint(S.SCORES, S.SEGMENTS), outputs_changed=False)
    what = f"{path}/ ({len(files) - 1} episode recordings + {DATASET_FILE})"
    note = ""
    if (ds.stage("score") or {}).get("status") == "stale":  # shown anyway, but not silently
        note = " (note: the scores are stale, the labels changed since `carf score`; re-run `carf score DS`)"
    if serve:
        pid, url = serve_web(files)
        return ViewResult(f"wrote {what}; web viewer at {url} (stop it with `kill {pid}`){note}", path, url, len(files), pid)
    if rrd is None and can_spawn_viewer():
        pid = spawn_viewer(path)
        return ViewResult(f"wrote {what}; opened it in the Rerun viewer{note}", path, None, len(files), pid)
    return ViewResult(f"wrote {what}; open it with: rerun {path}{note}", path, None, len(files))


def screenshot(folder: Path, png: Path, *, episode: int = 0, step: int | None = None, port: int = 9877,
               settle_s: float = 4.0) -> Path:
    """PNG of the default layout of one episode of a view folder, from a headless viewer.

    Unlike `rerun --headless FOLDER --screenshot-to PNG` (which paints the first frame, before the
    lazily loaded chunks arrive, while playing), this waits for the data and pauses at ``step``
    (default: the recorded failure step, else the middle). Needs a Vulkan driver (e.g. Mesa lavapipe)."""
    from rerun.experimental import ViewerClient

    files = sorted(p for p in Path(folder).glob("*.rrd") if p.name != DATASET_FILE)
    if not files:
        raise CarfError("holds no episode recordings", path=str(folder), hint="write one with `carf view DS`")
    target = files[min(episode, len(files) - 1)]
    if step is None:
        store = rr.chunk.RrdReader(target).stream().collect()
        steps = [s for c in store.stream().to_chunks() if c.entity_path == f"/{FAILURE_MARKER}" and not c.is_static
                 for s in c.to_record_batch().column(STEP_TIMELINE).to_pylist()]
        if not steps:
            steps = [s for c in store.stream().to_chunks() if c.entity_path == f"/{IMPORTANCE_G}"
                     for s in c.to_record_batch().column(STEP_TIMELINE).to_pylist()]
            steps = [steps[len(steps) // 2]] if steps else [0]
        step = int(steps[0])
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True, executable_path=rerun_binary())
    try:
        viewer.open([str(p) for p in files])
        viewer.open(str(target))
        time.sleep(settle_s / 2)
        viewer.set_time(STEP_TIMELINE, sequence=step, play_state="paused")
        time.sleep(settle_s / 2)
        png = Path(png).resolve()
        png.parent.mkdir(parents=True, exist_ok=True)
        viewer.save_screenshot(str(png))
    finally:
        viewer.quit()
    return png
