"""The scorer's step arrays (the "bank"), streamed from the dataset's Parquet parts into files mapped in
memory, so that `carf score`'s peak memory does not grow with the number of episodes (issue 14).

    steps ─┐  one pass each, in record batches of BATCH rows, each row written to its place:
    labels ├─▶  rows 0 .. R-1: every real episode's steps (episodes by id, steps in order)
    synthetic┘  rows R .. N-1: every synthetic variant's steps (variants by id, steps in order)

That is the layout the in-memory bank had, so the scorer trains on the same chunks in the same order and
ends with the same weights. Chunk i starts at row i (one chunk per step, ``chunks``); its step j is row
min(i + j, last[i]) with ``last[i]`` the final row of row i's sequence.

The arrays live in files without a name (``O_TMPFILE``) inside the dataset folder, on the dataset's own
file system and never in ``/tmp`` (which may be memory): nothing is left behind, even by a kill. Whoever
reads them calls :meth:`Scratch.release` now and then, which hands the touched pages back to the page
cache (``madvise(MADV_DONTNEED)``), so the process holds a bounded window of them while the OS caches
the rest. What stays in memory grows by a few bytes per chunk (masks, the training order); decoded
camera frames (``--camera``) are the one exception, held whole.

Every check of the in-memory bank is kept, with the same one-line errors: steps numbered 0..T-1, the
same number of values in every episode, no NaN, a progress label on every step of a successful episode,
synthetic steps that exist in their source episode.
"""

from __future__ import annotations

import mmap
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from carf_data.core import frames as camera
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset
from carf_data.score import detection
from carf_data.score.config import IMAGE_SIZE

BATCH = 32768  # rows per record batch read from a part
READ_BUFFER = 1 << 20  # bytes Parquet reads at a time (a part is streamed, not read whole)


# ---- mapped arrays -------------------------------------------------------------------------------
@dataclass
class Scratch:
    """Arrays in unnamed files under ``folder``, and the means to hand their pages back."""

    folder: Any
    _maps: list[mmap.mmap] = field(default_factory=list)
    _files: list[Any] = field(default_factory=list)

    def array(self, shape: tuple[int, ...], dtype: Any, fill: Any = None) -> np.ndarray:
        n = int(np.prod(shape))
        nbytes = max(1, n * np.dtype(dtype).itemsize)
        f = tempfile.TemporaryFile(dir=self.folder)  # O_TMPFILE where the OS has it: no name, no leftover
        f.truncate(nbytes)
        m = mmap.mmap(f.fileno(), nbytes)
        self._files.append(f)
        self._maps.append(m)
        arr = np.frombuffer(m, dtype, count=n).reshape(shape)
        if fill is not None:
            for s in range(0, len(arr), 1 << 18):
                arr[s:s + (1 << 18)] = fill
            self.release()
        return arr

    def release(self) -> None:
        """Drop this process's mapping of every page (the data stay in the page cache and the files)."""
        dontneed = getattr(mmap, "MADV_DONTNEED", None)
        if dontneed is None:
            return
        for m in self._maps:
            m.madvise(dontneed)

    def close(self) -> None:
        for f in self._files:
            f.close()  # the mappings keep the data until the arrays are gone
        self._files.clear()


# ---- the bank ------------------------------------------------------------------------------------
@dataclass
class Bank:
    """Step arrays of every real episode followed by every synthetic variant, and the chunks over them."""

    obs: np.ndarray  # (N, D_o) float32
    actions: np.ndarray  # (N, D_a) float32
    progress: np.ndarray  # (N,) float32, NaN where unlabelled (failed episodes)
    perturbed: np.ndarray  # per row: flipped by a synthetic variant (False for real episodes)
    state_moved: np.ndarray  # per row: the perturbation is in the state (object_offset), not the action
    seqs: pl.DataFrame  # one row per sequence: seq, episode_id, task, success, len, kind, name, onset, onset_label, offset
    seq: np.ndarray  # per row (= per chunk): its sequence
    start: np.ndarray  # per row: its step within the sequence
    last: np.ndarray  # per row: the last row of its sequence
    horizon: int
    scratch: Scratch | None = None
    images: np.ndarray | None = None  # decoded camera frames (ScoreConfig.camera), (N_frames, 3, S, S)
    image_row: np.ndarray | None = None  # per row: the frame it sees

    def __len__(self) -> int:
        return len(self.seq)

    def release(self) -> None:
        if self.scratch is not None:
            self.scratch.release()

    def index_of(self, rows: np.ndarray) -> np.ndarray:
        """(n, H) rows of the chunks that start at ``rows``."""
        rows = np.asarray(rows, np.int64)
        return np.minimum(rows[:, None] + np.arange(self.horizon), np.asarray(self.last[rows], np.int64)[:, None])

    def per_row(self, per_seq: np.ndarray) -> np.ndarray:
        """A per-sequence array spread over the rows (block by block)."""
        out = np.empty(len(self), np.asarray(per_seq).dtype)
        for s in range(0, len(self), 1 << 18):
            out[s:s + (1 << 18)] = per_seq[self.seq[s:s + (1 << 18)]]
            self.release()
        return out

    def data(self, mask: np.ndarray | None = None, rows: np.ndarray | None = None) -> "scorer.ChunkData":  # noqa: F821,UP037
        """The chunks ``mask`` selects (or those starting at ``rows``), for the scorer."""
        from carf_data.score import scorer  # torch: imported only when the model is needed

        rows = np.flatnonzero(mask) if rows is None else rows
        return scorer.ChunkData(self.obs, self.actions, rows, self.last, self.horizon, self.progress, self.images,
                                self.image_row, release=self.release)


def unambiguous(bank: Bank) -> np.ndarray:
    """Per chunk: False for a synthetic chunk whose inputs are exactly its source episode's chunk's
    but whose labels are not (they drop at the onset): a contradiction an MLP can only average.

    The scorer sees the observation at the chunk's start and its H actions, so a synthetic chunk's
    inputs differ from its source's iff one of its actions is perturbed (flips and the action kinds
    perturb the action, flips the gripper too) or its start step's state is (object_offset). Kept:
    chunks of real episodes, chunks that end before the onset (the source's labels), and chunks with
    a perturbed input. Dropped: chunks after a flipped window ends, and object_offset chunks that start
    before the onset but reach past it."""
    syn = (bank.seqs["kind"] == "synthetic").to_numpy()
    onset = bank.seqs[detection.ONSET].fill_null(np.iinfo(np.int32).max).to_numpy()
    out = np.empty(len(bank), bool)
    for s in range(0, len(bank), 1 << 16):
        rows = np.arange(s, min(len(bank), s + (1 << 16)))
        idx = bank.index_of(rows)
        q = bank.seq[rows]
        action_moved = bank.perturbed[idx] & ~bank.state_moved[idx]
        changed = action_moved.any(1) | bank.state_moved[rows]
        out[rows] = ~syn[q] | (bank.start[rows] + bank.horizon - 1 < onset[q]) | changed
        bank.release()
    return out


# ---- reading -------------------------------------------------------------------------------------
def _batches(ds: Dataset, table: str, columns: list[str]) -> Iterator[pl.DataFrame]:
    """The table's rows in record batches of ``columns`` (a column a part lacks comes back null)."""
    for p in ds.checked_part_paths(table):
        f = pq.ParquetFile(p, buffer_size=READ_BUFFER)
        have = [c for c in columns if c in f.schema_arrow.names]
        for b in f.iter_batches(batch_size=BATCH, columns=have, use_threads=False):
            df = pl.from_arrow(b)
            yield df.with_columns(pl.lit(None).alias(c) for c in columns if c not in have) if len(have) < len(
                columns) else df


def _flat(series: pl.Series, what: str, frame: pl.DataFrame, ids: str, path: str, d: int | None) -> np.ndarray:
    """(n, D) float32 from a list column whose rows must all hold ``d`` values (``d`` None: the most common
    length in this batch, so that the odd episode out is the one named)."""
    lens = series.list.len().fill_null(0).to_numpy()
    d = int(np.bincount(lens).argmax()) if d is None and len(lens) else d
    bad = np.flatnonzero(lens != d)
    if len(bad):
        raise CarfError(f"{what} has {lens[bad[0]]} values here but {d} in the other episodes", path=path,
                        episode=str(frame[ids][int(bad[0])]),
                        hint="ingest every episode with the same mapping, or leave this one out")
    if d == 0:
        raise CarfError(f"{what} is empty", path=path, episode=str(frame[ids][0]), hint="check the mapping")
    # astype copies: polars hands out read-only buffers.
    return series.explode().to_numpy().astype(np.float32).reshape(-1, d)


def _check_finite(x: np.ndarray, frame: pl.DataFrame, ids: str, what: str, path: str) -> None:
    bad = ~np.isfinite(x).all(1) if x.ndim == 2 else ~np.isfinite(x)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise CarfError(f"{what} holds NaN or inf at step {frame[S.STEP][row]}", path=path,
                        episode=str(frame[ids][row]), hint="fix or drop the episode, then re-ingest")


def _gap(table: str, episode: str, step: int, path: str) -> CarfError:
    return CarfError(f"`{table}` steps are not numbered 0..T-1 (gap at step {step})", path=path, episode=episode,
                     hint="re-run the stage that wrote it")


def _place(batch: pl.DataFrame, lookup: pl.DataFrame, key: str, table: str, path: str,
           seen: np.ndarray) -> tuple[pl.DataFrame, np.ndarray]:
    """The rows of ``batch`` whose ``key`` is in ``lookup`` (key, _off, _len), and the bank row of each
    (``_off + step``); a step outside 0..len-1 or met twice is the gap error."""
    df = batch.join(lookup, on=key, how="inner", maintain_order="left")
    if not len(df):
        return df, np.zeros(0, np.int64)
    step = df[S.STEP].cast(pl.Int64).to_numpy()
    out = (step < 0) | (step >= df["_len"].to_numpy())
    rows = df["_off"].to_numpy() + step
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise _gap(table, str(df[key][i]), int(step[i]), path)
    if seen[rows].any():
        i = int(np.flatnonzero(seen[rows])[0])
        raise _gap(table, str(df[key][i]), int(step[i]), path)
    seen[rows] = True
    return df, rows


def _first_unseen(seen: np.ndarray, seqs: pl.DataFrame, lo: int, hi: int) -> tuple[int, int] | None:
    """(sequence position, step) of the first row in lo..hi-1 no batch wrote, else None."""
    for s in range(lo, hi, 1 << 20):
        e = min(hi, s + (1 << 20))
        miss = np.flatnonzero(~seen[s:e])
        if len(miss):
            row = s + int(miss[0])
            off = seqs["_off"].to_numpy()
            k = int(np.searchsorted(off, row, side="right") - 1)
            return k, row - int(off[k])
    return None


def _objects_features(state: np.ndarray, ee: np.ndarray, objects: tuple[int, ...]) -> np.ndarray:
    """(n, 3 * objects): each object's position minus the end effector's."""
    return np.concatenate([state[:, i:i + 3] - ee for i in objects], 1).astype(np.float32)


def gripper_signal(ds: Dataset, eps: pl.DataFrame) -> tuple[pl.DataFrame, int]:
    """(episode_id, _len) of every episode of ``eps`` in the order of ``eps`` (None length: no steps), and
    how many of their steps have a gripper value; streamed."""
    counts = ds.scan(S.STEPS).select(S.EPISODE_ID, S.GRIPPER).join(
        eps.lazy().select(S.EPISODE_ID), on=S.EPISODE_ID, how="semi").group_by(S.EPISODE_ID).agg(
        pl.len().alias("_len"), pl.col(S.GRIPPER).is_not_null().sum().alias("_grip")).collect(engine="streaming")
    lens = eps.select(S.EPISODE_ID).join(counts, on=S.EPISODE_ID, how="left", maintain_order="left")
    return lens, int(lens["_grip"].fill_null(0).sum())


def _frames(ds: Dataset, eps: pl.DataFrame, lens: pl.DataFrame, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(decoded frames, per real row the frame it sees) of camera ``name`` (held in memory)."""
    if name not in ds.cameras():
        raise CarfError(f"has no camera {name!r} (cameras: {', '.join(ds.cameras()) or 'none'})",
                        path=str(ds.path), hint="name a recorded camera with --camera, or leave it out")
    steps = lens.select(S.EPISODE_ID, pl.int_ranges(0, pl.col("_len")).alias(S.STEP)).explode(S.STEP)
    frames = ds.scan(S.frames_table(name)).select(S.EPISODE_ID, S.STEP, S.IMAGE).join(
        eps.lazy().select(S.EPISODE_ID), on=S.EPISODE_ID, how="semi").collect()
    row = camera.step_frames(steps, frames, path=str(ds.path))
    return camera.decode(frames[S.IMAGE].to_list(), IMAGE_SIZE), row


def build(ds: Dataset, episodes: pl.DataFrame, use_gripper: bool, horizon: int, objects: tuple[int, ...] = (),
          camera_name: str | None = None, synthetic: bool = True) -> tuple[Bank, list[str]]:
    """The bank of every episode of ``episodes`` with a known outcome and (``synthetic``) the synthetic
    variants of the successful ones. ``objects`` non-empty: append the object-aware features
    (ScoreConfig.object_state); ``camera_name``: decode its frames for the image encoder."""
    path, notices = str(ds.path), []
    eps = episodes.filter(pl.col(S.SUCCESS).is_not_null()).sort(S.EPISODE_ID)
    lens, n_grip = gripper_signal(ds, eps)
    no_steps = lens.filter(pl.col("_len").is_null())
    if len(no_steps):
        raise CarfError("episode has no steps", path=path, episode=str(no_steps[S.EPISODE_ID][0]),
                        hint="re-ingest it or drop it")
    n_real = int(lens["_len"].sum())
    if use_gripper and n_grip == 0:
        use_gripper = False
        notices.append("no gripper signal in `steps`: the scorer sees `state` only")
    ok_ids = eps.filter(pl.col(S.SUCCESS))[S.EPISODE_ID]
    lookup = lens.with_columns(pl.col("_len").cast(pl.Int64)).with_columns(
        (pl.col("_len").cum_sum() - pl.col("_len")).alias("_off"))

    has_syn = synthetic and ds.has(S.SYNTHETIC) and bool(ds.parts(S.SYNTHETIC))
    variants = (ds.scan(S.SYNTHETIC).select(S.VARIANT_ID, S.EPISODE_ID, S.STEP, S.PERTURBED).join(
        ok_ids.to_frame().lazy(), on=S.EPISODE_ID, how="semi").group_by(S.VARIANT_ID).agg(
        pl.col(S.EPISODE_ID).first(), pl.len().cast(pl.Int64).alias("_len"),
        pl.col(S.STEP).filter(pl.col(S.PERTURBED)).min().cast(pl.Int64).alias(detection.ONSET)).sort(
        S.VARIANT_ID).collect(engine="streaming") if has_syn else pl.DataFrame())
    n_syn = int(variants["_len"].sum()) if len(variants) else 0
    if not len(variants):
        if synthetic:
            notices.append("no synthetic failures in `synthetic`: the scorer learns from successful episodes only")
    else:
        variants = variants.with_columns((pl.col("_len").cum_sum() - pl.col("_len") + n_real).alias("_off"))
    n = n_real + n_syn

    scratch = Scratch(ds.path)
    seen = scratch.array((n,), bool, fill=False)
    obs = actions = ee = None
    d_state = d_action = None
    d_obs = 0

    # ---- steps: the real rows ----
    cols = [S.EPISODE_ID, S.STEP, S.STATE, S.ACTION, S.GRIPPER] + ([S.EE_POS] if objects else [])
    for batch in _batches(ds, S.STEPS, cols):
        df, rows = _place(batch, lookup.select(S.EPISODE_ID, "_off", "_len"), S.EPISODE_ID, S.STEPS, path, seen)
        if not len(df):
            continue
        state = _flat(df[S.STATE], "the observation (`state`)", df, S.EPISODE_ID, path, d_state)
        act = _flat(df[S.ACTION], "the action", df, S.EPISODE_ID, path, d_action)
        if obs is None:
            d_state, d_action = state.shape[1], act.shape[1]
            if objects and max(objects) + 3 > d_state:
                raise CarfError(f"`carf label --objects` names state index {max(objects)}, but the state has "
                                f"{d_state} values", path=path, hint="relabel with the right --objects")
            d_obs = d_state + int(use_gripper) + 3 * len(objects)
            obs = scratch.array((n, d_obs), np.float32)
            actions = scratch.array((n, d_action), np.float32)
            ee = scratch.array((n_real, 3), np.float32) if objects else None
        grip = df[S.GRIPPER]
        if use_gripper and grip.null_count():
            row = int(np.flatnonzero(grip.is_null().to_numpy())[0])
            raise CarfError("`gripper` is missing at some steps", path=path, episode=str(df[S.EPISODE_ID][row]),
                            hint="map the gripper for every episode, or pass --no-gripper")
        o = np.concatenate([state, grip.to_numpy().astype(np.float32)[:, None]], 1) if use_gripper else state
        if objects:
            if df[S.EE_POS].null_count():
                row = int(np.flatnonzero(df[S.EE_POS].is_null().to_numpy())[0])
                raise CarfError("--object-state needs the end-effector position, but `ee_pos` is missing",
                                path=path, episode=str(df[S.EPISODE_ID][row]),
                                hint="map ee_pos under [fields] and re-ingest, or leave out --object-state")
            e = _flat(df[S.EE_POS], "the end-effector position (`ee_pos`)", df, S.EPISODE_ID, path, 3)
            ee[rows] = e
            o = np.concatenate([o, _objects_features(state, e, objects)], 1)
        _check_finite(o, df, S.EPISODE_ID, "the observation", path)
        _check_finite(act, df, S.EPISODE_ID, "the action", path)
        obs[rows] = o
        actions[rows] = act
        scratch.release()
    gap = _first_unseen(seen, lookup, 0, n_real)
    if gap is not None:
        raise _gap(S.STEPS, str(lookup[S.EPISODE_ID][gap[0]]), gap[1], path)
    images, image_row = _frames(ds, eps, lens, camera_name) if camera_name else (None, None)

    # ---- labels: progress of the real rows ----
    progress = scratch.array((n,), np.float32, fill=np.nan)
    perturbed = scratch.array((n,), bool, fill=False)
    state_moved = scratch.array((n,), bool, fill=False)
    labelled = scratch.array((n_real,), bool, fill=False)
    for batch in _batches(ds, S.LABELS, [S.EPISODE_ID, S.STEP, S.PROGRESS]):
        df = batch.join(lookup.select(S.EPISODE_ID, "_off", "_len"), on=S.EPISODE_ID, how="inner")
        step = df[S.STEP].cast(pl.Int64).to_numpy()
        inside = (step >= 0) & (step < df["_len"].to_numpy())
        rows = (df["_off"].to_numpy() + step)[inside]
        progress[rows] = df[S.PROGRESS].fill_null(float("nan")).to_numpy().astype(np.float32)[inside]
        labelled[rows] = ~df[S.PROGRESS].is_null().to_numpy()[inside]
    ok = lookup.join(ok_ids.to_frame(), on=S.EPISODE_ID, how="semi", maintain_order="left")
    for eid, off, ln in ok.select(S.EPISODE_ID, "_off", "_len").iter_rows():
        miss = np.flatnonzero(~labelled[off:off + ln])
        if len(miss):
            raise CarfError(f"successful episode has no progress label at step {int(miss[0])}", path=path,
                            episode=str(eid), hint="run `carf label DS` again")
    scratch.release()

    # ---- synthetic: the variants' rows, built on their source episode's ----
    if n_syn:
        src = variants.join(lookup.select(S.EPISODE_ID, pl.col("_off").alias("_src"),
                                          pl.col("_len").alias("_src_len")), on=S.EPISODE_ID, how="left")
        for batch in _batches(ds, S.SYNTHETIC, [S.VARIANT_ID, S.EPISODE_ID, S.STEP, S.ACTION, S.GRIPPER,
                                                S.PROGRESS, S.PERTURBED, S.STATE]):
            df, rows = _place(batch.drop(S.EPISODE_ID), src.select(S.VARIANT_ID, S.EPISODE_ID, "_off", "_len",
                                                                   "_src", "_src_len"),
                              S.VARIANT_ID, S.SYNTHETIC, path, seen)
            if not len(df):
                continue
            step = df[S.STEP].cast(pl.Int64).to_numpy()
            lacks = step >= df["_src_len"].to_numpy()
            if lacks.any():
                raise CarfError("synthetic variant has steps its source episode lacks", path=path,
                                episode=str(df[S.EPISODE_ID][int(np.flatnonzero(lacks)[0])]),
                                hint="run `carf label DS` again")
            s_rows = df["_src"].to_numpy() + step
            s_act = _flat(df[S.ACTION], "the synthetic action", df, S.EPISODE_ID, path, None)
            if s_act.shape[1] != d_action:
                raise CarfError(f"synthetic actions have {s_act.shape[1]} values, `steps` {d_action}",
                                path=path, episode=str(df[S.EPISODE_ID][0]), hint="run `carf label DS` again")
            s_obs = obs[s_rows]  # a copy: fancy indexing
            if use_gripper:
                s_obs[:, d_state] = df[S.GRIPPER].to_numpy()
            has_state = ~df[S.STATE].is_null().to_numpy()
            if has_state.any():  # object_offset variants carry their perturbed state
                moved = _flat(df[S.STATE].filter(pl.Series(has_state)), "the synthetic state",
                              df.filter(pl.Series(has_state)), S.EPISODE_ID, path, None)
                if moved.shape[1] != d_state:
                    raise CarfError(f"synthetic states have {moved.shape[1]} values, `steps` {d_state}",
                                    path=path, episode=str(df[S.EPISODE_ID][0]), hint="run `carf label DS` again")
                s_obs[has_state, :d_state] = moved
            if objects:
                s_obs[:, d_obs - 3 * len(objects):] = _objects_features(s_obs[:, :d_state], ee[s_rows], objects)
            obs[rows] = s_obs
            actions[rows] = s_act
            progress[rows] = df[S.PROGRESS].to_numpy().astype(np.float32)
            perturbed[rows] = df[S.PERTURBED].to_numpy()
            state_moved[rows] = has_state
            scratch.release()
        gap = _first_unseen(seen, variants, n_real, n)
        if gap is not None:
            raise _gap(S.SYNTHETIC, str(variants[S.EPISODE_ID][gap[0]]), gap[1], path)
        # The label just before the onset says whether progress drops there (0 for an onset at step 0).
        has = variants[detection.ONSET].is_not_null().to_numpy()
        at = variants[detection.ONSET].fill_null(0).to_numpy().astype(np.int64)
        before = np.where(at > 0, progress[np.clip(variants["_off"].to_numpy() + at - 1, 0, max(n - 1, 0))], 0.0)
        variants = variants.with_columns(pl.Series(detection.ONSET_LABEL, [float(v) if h else None for v, h in zip(
            before, has, strict=True)], dtype=pl.Float32))
        if image_row is not None:  # a variant sees its source's frames
            v_src = np.repeat(src["_src"].to_numpy(), src["_len"].to_numpy())
            v_step = np.concatenate([np.arange(k) for k in src["_len"].to_numpy()])
            image_row = np.concatenate([image_row, image_row[v_src + v_step]])
    if obs is None:  # no steps at all
        obs, actions = scratch.array((n, 1), np.float32), scratch.array((n, 1), np.float32)

    seqs = eps.select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""), S.SUCCESS).join(
        lookup.select(S.EPISODE_ID, pl.col("_len").alias("len"), "_off"), on=S.EPISODE_ID,
        maintain_order="left").with_columns(
        pl.lit("episode").alias("kind"), pl.col(S.EPISODE_ID).alias("name"),
        pl.lit(None, pl.Int64).alias(detection.ONSET), pl.lit(None, pl.Float32).alias(detection.ONSET_LABEL))
    if n_syn:
        syn_seqs = variants.join(seqs.select(S.EPISODE_ID, S.TASK), on=S.EPISODE_ID, maintain_order="left").select(
            S.EPISODE_ID, S.TASK, pl.lit(False).alias(S.SUCCESS), pl.col("_len").alias("len"), "_off",
            pl.lit("synthetic").alias("kind"), pl.col(S.VARIANT_ID).alias("name"), detection.ONSET,
            detection.ONSET_LABEL)
        seqs = pl.concat([seqs.select(syn_seqs.columns), syn_seqs])
    seqs = seqs.with_row_index("seq").rename({"_off": "offset"})
    lengths, offsets = seqs["len"].to_numpy().astype(np.int64), seqs["offset"].to_numpy().astype(np.int64)
    seq = scratch.array((n,), np.int32)
    start = scratch.array((n,), np.int32)
    last = scratch.array((n,), np.int64)
    for k in range(0, len(seqs), 4096):  # per block of sequences, rows offset .. offset + len - 1
        ln, off = lengths[k:k + 4096], offsets[k:k + 4096]
        if not len(ln):
            break
        a, b = int(off[0]), int(off[-1] + ln[-1])
        seq[a:b] = np.repeat(np.arange(k, k + len(ln), dtype=np.int32), ln)
        start[a:b] = np.arange(b - a) - np.repeat(off - a, ln)
        last[a:b] = np.repeat(off + ln - 1, ln)
    scratch.release()
    scratch.close()
    return Bank(obs, actions, progress, perturbed, state_moved, seqs, seq, start, last, horizon, scratch, images,
                image_row), notices
