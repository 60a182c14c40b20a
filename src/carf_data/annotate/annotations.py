"""A person's corrections: the `annotations` table (`carf annotate`), and how they override the scorer.

An annotation gives a step range ``[start_step, end_step)`` of a failed episode a class (progressive,
failure_critical or indeterminate), with an author, a note and the time it was added. It labels the
chunks that *start* in its range (a chunk starts at every step, so a step's class is that of the
chunk starting at it, as in the viewer). Where annotations overlap, the latest wins: the one added
last (the highest ``annotation_id``; the rows of one import in file order) decides.

Who reads them:
- `carf score` writes `curated` with a person's class in place of the scorer's for the annotated
  chunks (``label_source = annotation``; an annotated indeterminate chunk is left out), every other
  chunk keeping the scorer's (``scorer``) or its episode's (``episode``). `scores` and `segments`
  stay the scorer's own decision, so the thresholds can still be audited against the annotations.
- `carf train` reads `curated`, so it trains on the corrected classes; an annotation added after
  `carf score` marks the score stage stale, and train refuses stale chunks until `carf score` has
  re-classified (no scorer run).
- `carf audit` measures each threshold pair's agreement with them (``agreement.py``), `carf view`
  shows them in a lane of their own.

Writes go through the store: ``add`` and ``import_rows`` append one part to the table and publish it
with the manifest (atomic); ``remove`` rewrites this table only. Nothing else is rewritten, and
invalid input (unknown episode, a range outside it, an unknown class, a successful episode) raises
one ``CarfError`` before anything is written.

One writer at a time (``writing``): every write holds a lock, across the threads of one process (the
review server's, two browser tabs saving at once) and across processes (``carf annotate`` beside a
running ``carf review``: an ``flock`` on the dataset folder), and re-reads the manifest inside it, so
concurrent saves never lose a row (each reads the parts the other just published).
"""

from __future__ import annotations

import datetime as _dt
import difflib
import getpass
import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import polars as pl

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset

STAGE = "annotate"
NEXT_ID = "next_id"  # key of the table's manifest entry: the id the next annotation gets
IMPORT_COLUMNS = {  # accepted column names of an imported CSV / Parquet file -> the table's
    S.EPISODE_ID: S.EPISODE_ID, "episode": S.EPISODE_ID,
    S.START_STEP: S.START_STEP, "start": S.START_STEP,
    S.END_STEP: S.END_STEP, "end": S.END_STEP,
    S.CLASS: S.CLASS, S.SEGMENT_CLASS: S.CLASS,
    S.NOTE: S.NOTE, S.AUTHOR: S.AUTHOR,
}
_CLASS_HINT = f"the class is one of {', '.join(S.ANNOTATION_CLASSES)}"
_THREADS = threading.Lock()  # the writers' lock between the threads of this process


@contextmanager
def writing(ds: Dataset) -> Iterator[None]:
    """Hold the writers' lock (threads, and processes: an ``flock`` on the dataset folder itself, so a
    refused write leaves no file behind) and re-read the manifest: whatever is read and written inside
    sees every write published before it."""
    with _THREADS:
        try:
            import fcntl
        except ImportError:  # not POSIX: the thread lock alone
            fcntl = None
        fd = os.open(ds.path, os.O_RDONLY) if fcntl is not None else None
        try:
            if fd is not None:
                fcntl.flock(fd, fcntl.LOCK_EX)
            ds.reload()
            yield
        finally:
            if fd is not None:
                os.close(fd)  # closing the last descriptor releases the lock


def default_author() -> str:
    """$CARF_AUTHOR, else the login name."""
    try:
        return os.environ.get("CARF_AUTHOR") or getpass.getuser() or "unknown"
    except (KeyError, OSError):  # no passwd entry (containers)
        return "unknown"


def read(ds: Dataset) -> pl.DataFrame:
    """The annotations (empty, with the table's schema, when there are none), sorted by id."""
    if not ds.has(S.ANNOTATIONS):
        return pl.from_arrow(S.SCHEMAS[S.ANNOTATIONS].empty_table())
    return ds.read(S.ANNOTATIONS).sort(S.ANNOTATION_ID)


def fingerprint(ds: Dataset) -> str:
    """Identity of the table's current content (what the score stage's fingerprint includes)."""
    return ds.table_fingerprint(S.ANNOTATIONS)


def class_name(text: str) -> str | None:
    """``failure-critical``, ``Failure Critical`` ... -> ``failure_critical``; None if not a class."""
    name = re.sub(r"[\s-]+", "_", str(text).strip().lower())
    return name if name in S.ANNOTATION_CLASSES else None


def parse_range(text: str) -> tuple[int, int | None]:
    """``"34:54"`` -> (34, 54), steps 34..53 (half-open, like a Python slice); ``"34:"`` -> (34, None),
    to the episode's end; ``"34"`` -> (34, 35), one step."""
    m = re.fullmatch(r"\s*(\d+)\s*(?::\s*(\d*)\s*)?", text)
    if m is None:
        raise CarfError(f"step range {text!r} is not START:END", hint="e.g. 34:54 for steps 34..53, 34: to the end")
    start = int(m.group(1))
    if m.group(2) is None:
        return start, start + 1
    return start, (int(m.group(2)) if m.group(2) else None)


def _plain(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def suggest_episode(name: str, ids: list[str], some: str) -> str:
    """The hint for an unknown episode id: the episode a viewer recording's name (``0000_lift_demo_1``,
    ``0000_lift_demo_1.rrd``) stands for, else the closest ids; and where the ids are listed."""
    listed = "`carf info DS --episodes` lists every id"
    stem = re.sub(r"\.rrd$", "", re.sub(r"^\d{4}_", "", name.strip()))
    same = [e for e in ids if _plain(e) == _plain(stem)]
    if len(same) == 1:
        return f"{name!r} is the viewer's name of the recording of episode {same[0]!r}: pass {same[0]!r} ({listed})"
    close = difflib.get_close_matches(name, ids, n=3, cutoff=0.5) or difflib.get_close_matches(stem, ids, n=3,
                                                                                                cutoff=0.5)
    if close:
        return f"did you mean {', '.join(repr(c) for c in close)}? ({listed})"
    return f"failed episodes look like {some} ({listed})"


def _check(rows: pl.DataFrame, episodes: pl.DataFrame, where: str, row_name=None) -> None:
    """Raise one CarfError for the first invalid row; ``row_name(i)`` names row i in the message."""
    meta = {r[S.EPISODE_ID]: r for r in episodes.select(S.EPISODE_ID, S.SUCCESS, S.NUM_STEPS).iter_rows(named=True)}
    some = ", ".join(sorted(e for e, r in meta.items() if r[S.SUCCESS] is False)[:3]) or "(none failed)"
    for i, r in enumerate(rows.iter_rows(named=True)):
        at = f"{row_name(i)}: " if row_name else ""
        eid, a, b, cls = r[S.EPISODE_ID], r[S.START_STEP], r[S.END_STEP], r[S.CLASS]
        if eid is None or eid not in meta:
            raise CarfError(f"{at}no episode {eid!r}", path=where, hint=suggest_episode(eid or "", list(meta), some))
        ep = meta[eid]
        if ep[S.SUCCESS] is None:
            raise CarfError(f"{at}the episode has no success label, so it is not scored", path=where, episode=eid,
                            hint="label it in the mapping, then re-ingest")
        if ep[S.SUCCESS]:
            raise CarfError(f"{at}is a successful episode: annotations correct the classes of failed episodes",
                            path=where, episode=eid, hint=f"failed episodes look like {some}")
        if class_name(cls or "") is None:
            raise CarfError(f"{at}unknown class {cls!r}", path=where, episode=eid, hint=_CLASS_HINT)
        n = int(ep[S.NUM_STEPS])
        if a is None or b is None or not 0 <= a < b <= n:
            raise CarfError(f"{at}steps {a}:{b} are not a range inside the episode (steps 0:{n})", path=where,
                            episode=eid, hint="give START:END with 0 <= START < END <= the episode's length")


def _next_id(ds: Dataset, current: pl.DataFrame) -> int:
    recorded = ds.manifest["tables"].get(S.ANNOTATIONS, {}).get(NEXT_ID)
    top = int(current[S.ANNOTATION_ID].max()) + 1 if len(current) else 1
    return max(int(recorded or 1), top)


def _publish(ds: Dataset, parts: list[str], next_id: int) -> None:
    """List ``parts`` as the table and record the stage (which marks score, audit and view stale) in
    one manifest save; then delete the parts no longer listed."""
    ds.set_parts(S.ANNOTATIONS, parts, {NEXT_ID: next_id})
    ds.record_stage(STAGE, {}, fingerprint(ds))
    ds.sweep(S.ANNOTATIONS, keep=parts)


def _append(ds: Dataset, rows: pl.DataFrame, where: str) -> pl.DataFrame:
    with writing(ds):
        return _append_locked(ds, rows, where)


def _append_locked(ds: Dataset, rows: pl.DataFrame, where: str) -> pl.DataFrame:
    episodes = ds.read(S.EPISODES)
    _check(rows, episodes, where)
    current = read(ds)
    first = _next_id(ds, current)
    now = _dt.datetime.now(_dt.timezone.utc)
    table = rows.with_columns(
        pl.Series(S.ANNOTATION_ID, range(first, first + len(rows)), dtype=pl.Int64),
        pl.col(S.CLASS).map_elements(class_name, return_dtype=pl.String),
        pl.lit(now).cast(pl.Datetime("us", "UTC")).alias(S.TIME),
    ).select(S.SCHEMAS[S.ANNOTATIONS].names)
    part = ds.write_part(S.ANNOTATIONS, table)
    _publish(ds, [*ds.parts(S.ANNOTATIONS), part], first + len(rows))
    return table


def add(ds: Dataset, episode: str, start: int, end: int | None, cls: str, note: str | None = None,
        author: str | None = None) -> pl.DataFrame:
    """Add one annotation (``end`` None: to the episode's end); returns its row."""
    if end is None:
        n = ds.read(S.EPISODES).filter(pl.col(S.EPISODE_ID) == episode)[S.NUM_STEPS]
        end = int(n[0]) if len(n) else start + 1
    row = pl.DataFrame({S.EPISODE_ID: [episode], S.START_STEP: [start], S.END_STEP: [end], S.CLASS: [cls],
                        S.AUTHOR: [author or default_author()], S.NOTE: [note]},
                       schema={S.EPISODE_ID: pl.String, S.START_STEP: pl.Int32, S.END_STEP: pl.Int32,
                               S.CLASS: pl.String, S.AUTHOR: pl.String, S.NOTE: pl.String})
    return _append(ds, row, str(ds.path))


def read_import(path: Path, author: str | None = None) -> pl.DataFrame:
    """Rows of a CSV or Parquet file of (episode_id, start_step, end_step, class[, note, author]);
    ``episode``, ``start``, ``end`` are accepted for the first three; ends are exclusive."""
    path = Path(path)
    if not path.is_file():
        raise CarfError("no such file", path=str(path), hint="pass a CSV or Parquet file of annotations")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            raw = pl.read_parquet(path)
        else:
            raw = pl.read_csv(path, infer_schema=False)  # all strings: checked below, row by row
    except (pl.exceptions.PolarsError, OSError) as e:
        raise CarfError(f"cannot be read as {'Parquet' if path.suffix.lower() in ('.parquet', '.pq') else 'CSV'} "
                        f"({str(e).splitlines()[0]})", path=str(path)) from None
    cols = {c: IMPORT_COLUMNS[c.strip().lower()] for c in raw.columns if c.strip().lower() in IMPORT_COLUMNS}
    missing = [c for c in (S.EPISODE_ID, S.START_STEP, S.END_STEP, S.CLASS) if c not in cols.values()]
    if missing:
        raise CarfError(f"has no column {missing[0]!r} (columns: {', '.join(raw.columns)})", path=str(path),
                        hint="columns: episode_id, start_step, end_step (exclusive), class, and optionally note, author")
    df = raw.select([pl.col(c).alias(t) for c, t in cols.items()])
    if S.NOTE not in df.columns:
        df = df.with_columns(pl.lit(None, pl.String).alias(S.NOTE))
    if S.AUTHOR not in df.columns:
        df = df.with_columns(pl.lit(None, pl.String).alias(S.AUTHOR))
    df = df.with_columns(pl.col(S.AUTHOR).cast(pl.String).fill_null(author or default_author()),
                         pl.col(S.EPISODE_ID).cast(pl.String), pl.col(S.CLASS).cast(pl.String),
                         pl.col(S.NOTE).cast(pl.String))
    for c in (S.START_STEP, S.END_STEP):
        as_int = df[c].cast(pl.String).str.strip_chars().cast(pl.Int32, strict=False)
        bad = as_int.is_null() & df[c].is_not_null() | df[c].is_null()
        if bad.any():
            i = int(bad.arg_max())
            raise CarfError(f"row {i + 1}: {c} {df[c][i]!r} is not a step number", path=str(path),
                            episode=df[S.EPISODE_ID][i])
        df = df.with_columns(as_int.alias(c))
    if df.is_empty():
        raise CarfError("holds no annotations", path=str(path))
    return df.select(S.EPISODE_ID, S.START_STEP, S.END_STEP, S.CLASS, S.AUTHOR, S.NOTE)


def import_rows(ds: Dataset, path: Path, author: str | None = None) -> pl.DataFrame:
    """Add every row of a CSV / Parquet file (all of them or none); returns the rows added."""
    rows = read_import(path, author)
    _check(rows, ds.read(S.EPISODES), str(path), row_name=lambda i: f"row {i + 1}")
    return _append(ds, rows, str(path))


def remove(ds: Dataset, ids: list[int]) -> pl.DataFrame:
    """Remove the annotations with these ids (all of them or none); returns the removed rows."""
    with writing(ds):
        return _remove_locked(ds, ids)


def _remove_locked(ds: Dataset, ids: list[int]) -> pl.DataFrame:
    current = read(ds)
    known = set(current[S.ANNOTATION_ID].to_list())
    unknown = [i for i in ids if i not in known]
    if unknown:
        have = ", ".join(map(str, sorted(known)[:10])) or "none"
        raise CarfError(f"no annotation #{unknown[0]}", path=str(ds.path), hint=f"ids: {have}; list them with "
                        "`carf annotate DS --list`")
    gone = current.filter(pl.col(S.ANNOTATION_ID).is_in(ids))
    keep = current.filter(~pl.col(S.ANNOTATION_ID).is_in(ids))
    parts = [ds.write_part(S.ANNOTATIONS, keep)] if len(keep) else []
    _publish(ds, parts, _next_id(ds, current))
    return gone


# ---- applying them ------------------------------------------------------------------------------
def resolve(chunks: pl.DataFrame, annotations: pl.DataFrame) -> pl.DataFrame:
    """``chunks`` (episode_id, start_step, ...) with two columns added: ``class`` (the person's class of
    the chunk, null where no annotation covers its start) and ``annotation_id`` (which one decided:
    the latest of those covering it)."""
    ann = annotations.select(S.EPISODE_ID, pl.col(S.START_STEP).alias("_a"), pl.col(S.END_STEP).alias("_b"),
                             S.CLASS, S.ANNOTATION_ID)
    keys = chunks.select(S.EPISODE_ID, pl.col(S.START_STEP).cast(pl.Int32))  # the group_by below makes hits unique
    hits = (keys.join(ann, on=S.EPISODE_ID)
            .filter((pl.col(S.START_STEP) >= pl.col("_a")) & (pl.col(S.START_STEP) < pl.col("_b")))
            .sort(S.ANNOTATION_ID)
            .group_by(S.EPISODE_ID, S.START_STEP).agg(pl.col(S.CLASS).last(), pl.col(S.ANNOTATION_ID).last()))
    out = chunks.drop(S.CLASS, S.ANNOTATION_ID, strict=False).with_columns(pl.col(S.START_STEP).cast(pl.Int32))
    return out.join(hits, on=[S.EPISODE_ID, S.START_STEP], how="left", maintain_order="left")


def overridden(scores: pl.DataFrame, annotations: pl.DataFrame) -> pl.DataFrame:
    """``scores`` with a person's class in ``segment_class`` where one annotates the chunk, and a
    ``label_source`` column (episode, scorer or annotation)."""
    df = resolve(scores, annotations)
    person = pl.col(S.CLASS).is_not_null() & (pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    return df.with_columns(
        pl.when(person).then(pl.col(S.CLASS)).otherwise(pl.col(S.SEGMENT_CLASS)).alias(S.SEGMENT_CLASS),
        pl.when(pl.col(S.SEGMENT_CLASS) == S.SUCCESS_CLASS).then(pl.lit(S.FROM_EPISODE))
        .when(person).then(pl.lit(S.FROM_ANNOTATION)).otherwise(pl.lit(S.FROM_SCORER)).alias(S.LABEL_SOURCE),
    ).drop(S.CLASS, S.ANNOTATION_ID)
