"""``carf export DS --format lerobot --out DIR``: the curated episodes as a LeRobot v3 dataset that LeRobot loads.

    episodes, steps, scores ──selection──▶ exported episodes (runs of kept classes) ──▶ DIR/
    frames/<camera> (JPEG/PNG bytes, as-of each step)                                 data/chunk-000/file-000.parquet
                                                                                      meta/info.json, stats.json,
                                                                                      tasks.parquet, episodes/...

The layout, column types and statistics are those ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` of
LeRobot 0.4.4 write (docs/export.md lists them), with these choices:

- **frames**: one per step, ``frame_index`` 0..n-1 within the exported episode, ``timestamp = frame_index / fps``
  (LeRobot's own rule when a recorder gives no timestamp), ``index`` running over the whole export;
- **cameras** are ``image`` features (``observation.images.<camera>``): the encoded bytes carf keeps are embedded in
  the data Parquet as they are (no decoding, no re-encoding; LeRobot decodes them on load). A step takes the
  camera's latest image at or before it (the first image for steps before it). Videos would need an encoder
  pass over every frame and are not written;
- **carf's columns** per frame: ``carf.class`` (int64 code, the index into ``schema.CLASSES``: the scorer's class,
  or a person's where an annotation covers the step, as in ``curated``), ``carf.label_source`` (int64 code, the
  index into ``schema.LABEL_SOURCES``: episode, scorer or annotation), ``carf.importance`` (g of the chunk
  starting at the frame, from ``scores``), ``carf.weight`` (selection.frame_weights), ``carf.step`` (the step in
  the carf episode); ``next.success`` is true on the last frame of a successful episode;
- provenance: ``meta/carf.json`` (what was kept, the class codes, the weights) and ``meta/carf_episodes.parquet``
  (episode_index -> carf episode_id, start_step, end_step); LeRobot ignores both.

The folder is written under a temporary name next to DIR and renamed into place, so an error or a kill leaves
DIR as it was; the next export to DIR deletes a killed run's temporary folder. DIR must be new, empty, or an earlier
carf export (its ``.carf-output.json`` lists every file; ``--overwrite`` replaces it and deletes only those files), and
outside any carf dataset (core/outputs.py).
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from carf_data.annotate import annotations
from carf_data.core import outputs
from carf_data.core import schema as S
from carf_data.core.defaults import CHUNK_HORIZON
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.export import image_header, selection
from carf_data.export import lerobot_stats as stats
from carf_data.export.config import DATA_FILE_SIZE_MB, ExportConfig, paper_lambda1  # noqa: F401 - L.ExportConfig

CODEBASE_VERSION = "v3.0"  # the LeRobot format version written (LeRobot 0.4.4 reads it)
CHUNKS_SIZE = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: files per chunk folder
VIDEO_FILE_SIZE_MB = 200  # recorded in info.json as LeRobot does (no videos are written)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CARF_META_PATH = "meta/carf.json"
CARF_EPISODES_PATH = "meta/carf_episodes.parquet"

# Feature keys (LeRobot's conventions for the first ones, carf's own after).
STATE = "observation.state"
ACTION = "action"
GRIPPER = "observation.gripper"
EE_POS = "observation.ee_pos"
IMAGES = "observation.images."  # + camera name
SUCCESS = "next.success"
CLASS = "carf.class"
IMPORTANCE = "carf.importance"
WEIGHT = "carf.weight"
STEP = "carf.step"
LABEL_SOURCE = "carf.label_source"
LABEL_SOURCE_CODE = {name: i for i, name in enumerate(S.LABEL_SOURCES)}  # 0 episode, 1 scorer, 2 annotation
TIMESTAMP, FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX = "timestamp", "frame_index", "episode_index", "index", "task_index"
DEFAULT_FEATURES = {k: {"dtype": d, "shape": [1], "names": None} for k, d in (
    (TIMESTAMP, "float32"), (FRAME_INDEX, "int64"), (EPISODE_INDEX, "int64"), (INDEX, "int64"), (TASK_INDEX, "int64"))}

FPS_TOLERANCE = 0.02  # an episode whose own fps differs from the export's by more is reported


@dataclass
class ExportResult:
    out: Path
    episodes: int
    frames: int
    class_frames: dict[str, int]
    tasks: list[str]
    fps: int
    cameras: list[str]
    notices: list[str] = field(default_factory=list)
    seconds: float = 0.0


# ---- inputs ------------------------------------------------------------------------------------
def _matrix(series: pl.Series, what: str, ids: pl.Series, path: str) -> np.ndarray:
    lens = series.list.len().to_numpy()
    if len(lens) and (lens != lens[0]).any():
        row = int(np.argmax(lens != lens[0]))
        raise CarfError(f"{what} has {lens[row]} values here but {lens[0]} elsewhere", path=path,
                        episode=str(ids[row]), hint="export episodes ingested with one mapping")
    d = int(lens[0]) if len(lens) else 0
    x = series.explode().to_numpy().astype(np.float32).reshape(-1, d)
    bad = ~np.isfinite(x).all(1)
    if bad.any():
        raise CarfError(f"{what} holds NaN or inf", path=path, episode=str(ids[int(np.argmax(bad))]),
                        hint="fix or drop the episode, then re-ingest")
    return x


def _fps(runs: pl.DataFrame, episodes: pl.DataFrame, config: ExportConfig, notices: list[str], path: str) -> int:
    own = runs.select(S.EPISODE_ID).unique().join(episodes.select(S.EPISODE_ID, S.FPS), on=S.EPISODE_ID)
    values = own[S.FPS].drop_nulls().to_numpy()
    if config.fps is not None:
        if config.fps < 1:
            raise CarfError(f"--fps must be >= 1, got {config.fps}")
        fps = int(config.fps)
    elif len(values):
        fps = int(round(float(np.median(values))))
    else:
        raise CarfError("no exported episode records its fps", path=path, hint="pass --fps N")
    off = own.filter((pl.col(S.FPS) - fps).abs() > FPS_TOLERANCE * fps)
    if len(off):
        notices.append(f"{len(off)} episode(s) were recorded at another rate than {fps} fps (e.g. "
                       f"{off[S.EPISODE_ID][0]} at {off[S.FPS][0]:.4g} fps): LeRobot assumes one fps, so their "
                       "timestamps and action horizons are off by that ratio")
    return max(1, fps)


class _Frames:
    """One camera's images per episode, reading one part of `frames/<camera>` at a time (the part that
    ingest wrote for the episode's source file; the whole table when the manifest does not say). What is known of
    the cached part's images is kept by image (its size checked; its value counts, once decoded)."""

    def __init__(self, ds: Dataset, camera: str):
        self.ds, self.camera, self.table = ds, camera, S.frames_table(camera)
        self.listed = set(ds.parts(self.table))
        self.cached: tuple[str | None, dict[str, pl.DataFrame]] | None = None

    def _part_of(self, source: str) -> str | None:
        part = self.ds.manifest["sources"].get(source, {}).get("parts", {}).get(self.table)
        return part if part in self.listed else None

    def episode(self, episode_id: str, source: str) -> pl.DataFrame | None:
        part = self._part_of(source)
        if self.cached is None or self.cached[0] != part:
            paths = [self.ds.part_path(self.table, part)] if part else self.ds.part_paths(self.table)
            df = pl.read_parquet([str(p) for p in paths], columns=[S.EPISODE_ID, S.STEP, S.IMAGE]) if paths else None
            by = {} if df is None else {k[0]: g.sort(S.STEP) for k, g in df.group_by(S.EPISODE_ID)}
            self.cached = (part, {k: (g[S.STEP].to_numpy(), g[S.IMAGE].to_list()) for k, g in by.items() if len(g)})
            self.checked: set[int] = set()  # ids of the cached images whose size was checked
            self.counted: dict[int, np.ndarray] = {}  # id of a cached image -> its value counts
        return self.cached[1].get(episode_id)

    def check_sizes(self, images: list[bytes], shape: tuple[int, ...], episode: str, path: str) -> None:
        """Every image has the camera's size (read from its header; Pillow when the header does not say)."""
        for data in {id(x): x for x in images if id(x) not in self.checked}.values():
            if _image_shape(data, self.camera, episode, path) != shape:
                raise CarfError(f"camera {self.camera!r} changes image size (LeRobot needs one size per camera)",
                                path=path, episode=episode, hint="leave the camera out with --no-cameras")
            self.checked.add(id(data))

    def counts(self, picked: list[bytes]) -> np.ndarray:
        """The value counts of the picked frames together (an image picked twice counts twice)."""
        total = np.zeros((3, 256), np.int64)
        for data in picked:
            c = self.counted.get(id(data))
            if c is None:
                c = self.counted[id(data)] = stats.image_counts(data)
            total += c
        return total


def _images_at(frames: tuple[np.ndarray, list[bytes]], steps: np.ndarray) -> list[bytes]:
    """The latest image at or before each step (the first image for steps before it)."""
    at = np.searchsorted(frames[0], steps, side="right") - 1
    return [frames[1][i] for i in np.maximum(at, 0)]


@functools.lru_cache(maxsize=64)
def _frame_paths(n: int, ext: str) -> list[str]:
    return [f"frame-{i:06d}.{ext}" for i in range(n)]


def _image_shape(data: bytes, camera: str, episode: str, path: str) -> tuple[int, int, int]:
    """(height, width, 3): LeRobot decodes every image to RGB."""
    hw = image_header.size(data)
    if hw is not None:
        return hw[0], hw[1], 3
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            w, h = img.size
    except (UnidentifiedImageError, OSError) as e:
        raise CarfError(f"camera {camera!r} holds an image that cannot be read ({e})", path=path, episode=episode,
                        hint="re-ingest the recording, or leave the camera out with --no-cameras") from None
    return h, w, 3


# ---- the LeRobot files -------------------------------------------------------------------------
def _hf_type(ft: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` feature spec LeRobot's writer stores in the Parquet metadata."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def _arrow_type(ft: dict[str, Any]) -> pa.DataType:
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    return t if ft["shape"] == [1] else pa.list_(t, ft["shape"][0])


def _column(values: Any, ft: dict[str, Any]) -> pa.Array:
    t = _arrow_type(ft)
    if ft["dtype"] == "image":
        return values
    dtype = np.dtype("bool" if ft["dtype"] == "bool" else ft["dtype"])
    flat = np.ascontiguousarray(values, dtype=dtype).reshape(-1)
    if ft["shape"] == [1]:
        return pa.array(flat, t)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, t.value_type), ft["shape"][0])


def _nbytes(ft: dict[str, Any], frames: np.ndarray) -> np.ndarray:
    """The Arrow size (``Array.nbytes``) of a fixed-width feature's column as ``_column`` builds it, for columns of
    ``frames`` frames: one buffer of values (bits for a bool), no offsets, no validity."""
    bits = 1 if ft["dtype"] == "bool" else 8 * np.dtype(ft["dtype"]).itemsize
    return (frames.astype(np.int64) * int(np.prod(ft["shape"])) * bits + 7) // 8


def _nested_lists(v: np.ndarray) -> pa.Array:
    """One row per episode of ``v`` (E, ...) as the Arrow column ``pa.array(v.tolist())`` infers (lists of lists of
    double, int64 or bool), built from the buffer instead of E Python lists."""
    leaf = {"f": (np.float64, pa.float64()), "i": (np.int64, pa.int64()), "u": (np.int64, pa.int64()),
            "b": (np.bool_, pa.bool_())}[v.dtype.kind]
    arr = pa.array(v.reshape(-1).astype(leaf[0]), leaf[1])
    for dim in reversed(v.shape[1:]):
        arr = pa.ListArray.from_arrays(pa.array(np.arange(len(arr) // dim + 1, dtype=np.int32) * dim), arr)
    return arr


# pandas' own metadata for a frame indexed by the task string (how LeRobot writes meta/tasks.parquet), so that
# pandas.read_parquet restores the index LeRobot looks tasks up by.
_TASKS_PANDAS_META = {
    "index_columns": ["__index_level_0__"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
}


def _write_json(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False)


def _check_out(out: Path, ds: Dataset, overwrite: bool) -> outputs.Output:
    """--out as carf may write it (core/outputs.py): new, empty, or an earlier carf export (with --overwrite);
    never inside a carf dataset, never a folder that holds the dataset."""
    src = ds.path.resolve()
    if out.resolve() == src or out.resolve() in src.parents:
        raise CarfError("--out would contain the carf dataset itself", path=str(out), hint="choose another folder")
    return outputs.claim(out, "export", "--out", in_dataset=False, replace=overwrite)


# ---- the stage ---------------------------------------------------------------------------------
def export_lerobot(ds: Dataset, out: str | os.PathLike, config: ExportConfig = ExportConfig(),
                   on_episode: Callable[[int, int], None] | None = None) -> ExportResult:
    """Write the export of ``ds`` to ``out``; ``on_episode(done, total)`` reports progress."""
    t0 = time.perf_counter()
    out, path, notices = Path(out), str(ds.path), []
    selection.check_classes(config.keep)
    if config.min_length < 1:
        raise CarfError(f"--min-length must be >= 1, got {config.min_length}")
    w = config.progressive_weight
    if w is not None and not (np.isfinite(w) and w >= 0):  # NaN or inf would make every carf.weight NaN
        raise CarfError(f"--progressive-weight must be a finite number >= 0, got {w}")
    ds.require_stage("score", S.SCORES, "scored: the export needs every step's class",
                     "scores are stale (the episodes or labels changed after `carf score`)")
    cameras = list(ds.cameras() if config.cameras is None else config.cameras)
    for cam in cameras:
        if cam not in ds.cameras():
            raise CarfError(f"has no camera {cam!r}; cameras: {', '.join(ds.cameras()) or '(none)'}", path=path,
                            hint="name one of them with --camera, or pass --no-cameras")
    outputs.recover(out)  # before the check: an earlier export a killed run moved aside is put back first
    target = _check_out(out, ds, config.overwrite)
    episodes = ds.read(S.EPISODES)
    # The person's class where an annotation covers a step (the rule `curated` follows), with its label_source.
    scores = annotations.overridden(ds.read(S.SCORES), annotations.read(ds))
    sel = selection.select(episodes, ds.read(S.STEPS, [S.EPISODE_ID, S.STEP]), scores, config.keep,
                           config.class_weights(), config.min_length, path)
    runs, frames = sel.runs, sel.frames
    if sel.dropped_short:
        notices.append(f"left out {sel.dropped_short} run(s) shorter than --min-length {config.min_length}")
    if not len(runs):
        raise CarfError(f"nothing to export: no step is of the kept class(es) {', '.join(config.keep)}", path=path,
                        hint="keep more classes (--keep), or check `carf score DS`")
    short = runs.filter(pl.col(S.END_STEP) - pl.col(S.START_STEP) < CHUNK_HORIZON)
    if len(short):
        notices.append(f"{len(short)} of {len(runs)} exported episodes are shorter than H = {CHUNK_HORIZON} steps (e.g. "
                       f"{short[S.EPISODE_ID][0]} steps {short[S.START_STEP][0]}..{short[S.END_STEP][0]}): LeRobot pads "
                       f"their action chunks; --min-length {CHUNK_HORIZON} leaves them out")
    no_task = runs.filter(pl.col(S.TASK).is_null())
    if len(no_task) and config.task is None:
        raise CarfError("has no task (LeRobot needs one per frame)", path=path, episode=str(no_task[S.EPISODE_ID][0]),
                        hint='pass --task "..." for episodes without one')
    runs = runs.with_columns(pl.col(S.TASK).fill_null(config.task or ""))
    fps = _fps(runs, episodes, config, notices, path)

    # Step data of the exported frames, in export order.
    used = frames.select(S.EPISODE_ID).unique()
    st = ds.scan(S.STEPS).join(used.lazy(), on=S.EPISODE_ID, how="semi").collect()
    st = frames.select(S.EPISODE_ID, S.STEP).join(st, on=[S.EPISODE_ID, S.STEP], how="left", maintain_order="left")
    ids = st[S.EPISODE_ID]
    state = _matrix(st[S.STATE], "the state", ids, path)
    action = _matrix(st[S.ACTION], "the action", ids, path)
    gripper = st[S.GRIPPER].to_numpy().astype(np.float32) if st[S.GRIPPER].null_count() == 0 and len(st) else None
    ee = st[S.EE_POS]
    ee_pos = _matrix(ee, "ee_pos", ids, path) if ee.null_count() == 0 and len(st) else None

    # Features, in the order LeRobot keeps them (the user's, then its five defaults).
    feats: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": [state.shape[1]], "names": None},
        ACTION: {"dtype": "float32", "shape": [action.shape[1]], "names": None}}
    if gripper is not None:
        feats[GRIPPER] = {"dtype": "float32", "shape": [1], "names": None}
    if ee_pos is not None:
        feats[EE_POS] = {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]}
    sources = dict(zip(episodes[S.EPISODE_ID].to_list(), episodes[S.SOURCE].to_list(), strict=True))
    readers = {cam: _Frames(ds, cam) for cam in cameras}
    first = runs.row(0, named=True)
    for cam in cameras:
        f = readers[cam].episode(first[S.EPISODE_ID], sources[first[S.EPISODE_ID]])
        if f is None:
            raise CarfError(f"has no images of camera {cam!r}", path=path, episode=first[S.EPISODE_ID],
                            hint="leave the camera out with --no-cameras or another --camera")
        shape = _image_shape(f[1][0], cam, first[S.EPISODE_ID], path)
        feats[IMAGES + cam] = {"dtype": "image", "shape": list(shape), "names": ["height", "width", "channels"]}
    feats[SUCCESS] = {"dtype": "bool", "shape": [1], "names": None}
    feats[CLASS] = {"dtype": "int64", "shape": [1], "names": None}
    feats[IMPORTANCE] = {"dtype": "float32", "shape": [1], "names": None}
    feats[WEIGHT] = {"dtype": "float32", "shape": [1], "names": None}
    feats[STEP] = {"dtype": "int64", "shape": [1], "names": None}
    feats[LABEL_SOURCE] = {"dtype": "int64", "shape": [1], "names": None}
    feats.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})

    tasks: dict[str, int] = {}
    for t in runs[S.TASK].to_list():
        tasks.setdefault(t, len(tasks))
    run_of = frames[selection.RUN].to_numpy()
    bounds = np.searchsorted(run_of, np.arange(len(runs) + 1))  # frames are in run order
    lengths = np.diff(bounds)
    hf_meta = json.dumps({"info": {"features": {k: _hf_type(v) for k, v in feats.items()}}})
    schema = pa.schema([pa.field(k, _arrow_type(v)) for k, v in feats.items()], metadata={"huggingface": hf_meta})

    # Every frame's columns at once, in export order (an exported episode is the slice bounds[e]:bounds[e + 1]),
    # in the dtypes LeRobot holds them in before writing (timestamps as Python floats: float64).
    frame_index = np.arange(len(frames), dtype=np.int64) - np.repeat(bounds[:-1], lengths)
    success = np.zeros((len(frames), 1), bool)
    success[bounds[1:] - 1, 0] = runs[S.SUCCESS].fill_null(False).to_numpy()
    cols: dict[str, np.ndarray] = {STATE: state, ACTION: action}
    if gripper is not None:
        cols[GRIPPER] = gripper[:, None]
    if ee_pos is not None:
        cols[EE_POS] = ee_pos
    step = frames[S.STEP].to_numpy().astype(np.int64)
    cols.update({
        SUCCESS: success,
        CLASS: frames[S.CLASS].replace_strict(selection.CLASS_CODE, return_dtype=pl.Int64).to_numpy()[:, None],
        IMPORTANCE: frames[S.IMPORTANCE].to_numpy().astype(np.float32)[:, None],
        WEIGHT: frames["weight"].to_numpy().astype(np.float32)[:, None],
        STEP: step[:, None],
        LABEL_SOURCE: frames[S.LABEL_SOURCE].replace_strict(LABEL_SOURCE_CODE, return_dtype=pl.Int64).to_numpy()[:, None],
        TIMESTAMP: frame_index / fps,
        FRAME_INDEX: frame_index,
        EPISODE_INDEX: np.repeat(np.arange(len(runs), dtype=np.int64), lengths),
        INDEX: np.arange(len(frames), dtype=np.int64),
        TASK_INDEX: np.repeat(np.array([tasks[t] for t in runs[S.TASK].to_list()], np.int64), lengths),
    })
    # LeRobot's per-episode statistics of every feature but the cameras, over whole columns (lerobot_stats).
    vector_stats = {k: stats.episode_stats(v, bounds) for k, v in cols.items()}
    image_counts = {cam: np.zeros((len(runs), 3, 256), np.int64) for cam in cameras}
    sampled = np.array([stats.estimate_num_samples(int(n)) for n in lengths], np.int64) if cameras else None
    # Every other column as one Arrow array over all frames: an episode's part is a slice of it.
    whole = {k: _column(cols[k], ft) for k, ft in feats.items() if ft["dtype"] != "image"}
    fixed_bytes = sum(_nbytes(ft, lengths) for ft in feats.values() if ft["dtype"] != "image")

    tmp = outputs.scratch(target)
    try:
        file_of = np.zeros(len(runs), np.int64)  # the data file (counted over chunks) of each exported episode
        pending: list[int] = []  # the episodes of the data file being filled
        images: dict[str, list[pa.Array]] = {cam: [] for cam in cameras}  # their images, per camera
        pending_bytes, files = 0, 0

        def flush() -> None:
            nonlocal pending, pending_bytes
            if pending:
                chunk_idx, file_idx = divmod(files, CHUNKS_SIZE)
                p = tmp / DATA_PATH.format(chunk_index=chunk_idx, file_index=file_idx)
                p.parent.mkdir(parents=True, exist_ok=True)
                a, n = int(bounds[pending[0]]), int(bounds[pending[-1] + 1] - bounds[pending[0]])
                parts = [pa.concat_arrays(images[k[len(IMAGES):]]) if ft["dtype"] == "image" else whole[k].slice(a, n)
                         for k, ft in feats.items()]
                # page CRCs: a reader that checks them (carf ingest does) refuses a flipped byte
                pq.write_table(pa.Table.from_arrays(parts, schema=schema), p, compression="snappy",
                               write_page_checksum=True)
            pending, pending_bytes = [], 0
            for cam in cameras:
                images[cam] = []

        # Per exported episode: its images (as of each step), their size check and value counts, and its size
        # (the data files split at episode boundaries as LeRobot's writer splits them: by the episode tables'
        # Arrow sizes).
        for e, (eid, a, b) in enumerate(zip(runs[S.EPISODE_ID].to_list(), bounds[:-1].tolist(), bounds[1:].tolist(),
                                            strict=True)):
            n, nbytes, own = b - a, int(fixed_bytes[e]), {}
            for cam in cameras:
                reader = readers[cam]
                f = reader.episode(eid, sources[eid])
                if f is None:
                    raise CarfError(f"has no images of camera {cam!r}", path=path, episode=eid,
                                    hint="leave the camera out with --no-cameras or another --camera")
                at = _images_at(f, step[a:b])
                reader.check_sizes(at, tuple(feats[IMAGES + cam]["shape"]), eid, path)
                image_counts[cam][e] = reader.counts([at[i] for i in stats.sample_indices(n)])
                ext = "png" if at[0][:4] == b"\x89PNG" else "jpg"
                own[cam] = pa.StructArray.from_arrays(
                    [pa.array(at, pa.binary()), pa.array(_frame_paths(n, ext), pa.string())], names=["bytes", "path"])
                nbytes += own[cam].nbytes
            if pending and pending_bytes + nbytes >= config.data_file_size_mb * 1024**2:
                flush()
                files += 1
            file_of[e] = files
            pending.append(e)
            for cam in cameras:
                images[cam].append(own[cam])
            pending_bytes += nbytes
            if on_episode:
                on_episode(e + 1, len(runs))
        flush()

        ep_stats = {k: vector_stats[k] if k in vector_stats else stats.image_stats(image_counts[k[len(IMAGES):]], sampled)
                    for k in feats}
        total_stats = stats.aggregate(ep_stats)
        # meta/episodes: one row per episode, built column by column (what Table.from_pylist of the rows does).
        ep_cols: dict[str, Any] = {
            EPISODE_INDEX: np.arange(len(runs), dtype=np.int64),
            "tasks": pa.ListArray.from_arrays(pa.array(np.arange(len(runs) + 1, dtype=np.int32)),
                                              pa.array(runs[S.TASK].to_list(), pa.string())),
            "length": lengths.astype(np.int64)}
        ep_cols.update({"data/chunk_index": file_of // CHUNKS_SIZE, "data/file_index": file_of % CHUNKS_SIZE,
                        "dataset_from_index": bounds[:-1], "dataset_to_index": bounds[1:]})
        ep_cols.update({f"stats/{k}/{s}": _nested_lists(v) for k, ft in ep_stats.items() for s, v in ft.items()})
        ep_cols.update({"meta/episodes/chunk_index": np.zeros(len(runs), np.int64),
                        "meta/episodes/file_index": np.zeros(len(runs), np.int64)})

        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pydict(ep_cols), ep_path, compression="snappy")
        task_table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                               "__index_level_0__": pa.array(list(tasks), pa.large_string())})
        pq.write_table(task_table.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS_META)}), tmp / TASKS_PATH)
        _write_json(stats.to_json(total_stats), tmp / STATS_PATH)
        _write_json({
            "codebase_version": CODEBASE_VERSION, "robot_type": config.robot_type, "total_episodes": len(runs),
            "total_frames": len(frames), "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": config.data_file_size_mb, "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
            "fps": fps, "splits": {"train": f"0:{len(runs)}"}, "data_path": DATA_PATH, "video_path": None,
            "features": feats}, tmp / INFO_PATH)
        _write_json({"source": str(ds.path.resolve()), "keep": list(selection.check_classes(config.keep)),
                     "class_codes": selection.CLASS_CODE, "label_source_codes": LABEL_SOURCE_CODE,
                     "class_weights": config.class_weights(),
                     "min_length": config.min_length}, tmp / CARF_META_PATH)
        pq.write_table(pa.table({
            EPISODE_INDEX: pa.array(np.arange(len(runs)), pa.int64()), S.EPISODE_ID: runs[S.EPISODE_ID].to_arrow(),
            S.START_STEP: runs[S.START_STEP].to_arrow(), S.END_STEP: runs[S.END_STEP].to_arrow(),
            S.SUCCESS: runs[S.SUCCESS].to_arrow()}), tmp / CARF_EPISODES_PATH)
        outputs.write_marker(tmp, "export", outputs.list_files(tmp))
        outputs.publish(tmp, target)
    except BaseException:
        outputs.discard(tmp)
        raise
    counts = frames.group_by(S.CLASS).len()
    return ExportResult(out=out, episodes=len(runs), frames=len(frames),
                        class_frames=dict(zip(counts[S.CLASS].to_list(), counts["len"].to_list(), strict=True)),
                        tasks=list(tasks), fps=fps, cameras=cameras, notices=notices,
                        seconds=time.perf_counter() - t0)
