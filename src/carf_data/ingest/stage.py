"""The ingest stage: recordings (MCAP / HDF5 / LeRobot / ROS bags / Zarr) -> the `episodes`, `steps`,
`frames/<camera>` tables.

Incremental and crash-safe:
- every unit (a file) is hashed (sha256); a unit whose content, mapping and labels CSV are unchanged is skipped, and
  a run where nothing changed does not touch the dataset at all (not even ``carf.json``);
- the changed units are read and validated in batches of a few files (``batches``: at most ``BATCH_FILES`` and
  ``BATCH_BYTES``, and at least ``MIN_BATCHES`` batches while there are that many files), and each batch is
  written as one part per table (``Dataset.write_part``, atomic rename): the fixed cost of a Parquet file is paid
  once per batch, not three times per file, and memory is bounded by one batch; with ``--workers`` processes in
  parallel (carf_data.executor.local) or one Ray task per batch on a cluster (``--ray``,
  carf_data.executor.cluster);
- each source's record lists the parts that hold its rows (shared with the other files of its batch); when a
  source is re-read or pruned, the files that shared its parts keep their rows in new parts filtered from the old
  ones (``_split_shared``), and a file rejected after its batch was written (an episode id clash, other
  dimensions) is filtered out the same way;
- the manifest, which lists the parts, is replaced once at the end; a crash before that leaves the previous
  version readable and the orphan parts are swept by the next run.

Episode ids come from the path relative to the SRC root ("success/ep_0003"; HDF5 "<file>/demo_3";
LeRobot "<folder>/episode_000012"), so they are stable across re-ingests.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from carf_data.core import schema as S
from carf_data.core.errors import CarfError, MappingMismatch
from carf_data.core.store import Dataset, check_location, file_sha256, fingerprint, part_problem
from carf_data.executor import cluster
from carf_data.executor.local import run_tasks
from carf_data.ingest import labels_source, remote, sources
from carf_data.ingest.config import IngestConfig
from carf_data.ingest.mapping import Mapping
from carf_data.ingest.remote import RemoteUnit
from carf_data.ingest.sources import EpisodeData, Unit
from carf_data.ingest.sources import fields as F

STAGE = "ingest"


@dataclass
class IngestReport:
    units: int = 0  # units found under SRC
    ingested: list[str] = field(default_factory=list)  # units read this run
    unchanged: int = 0  # units skipped (same sha256 and mapping)
    bad: list[tuple[str, str]] = field(default_factory=list)  # (path, cause)
    episodes_added: int = 0
    steps_added: int = 0
    unlabeled: list[str] = field(default_factory=list)  # episode ids with success null
    unlabeled_hint: str | None = None  # what the label sources found instead, for the first such file
    removed: list[str] = field(default_factory=list)  # sources dropped by prune
    warnings: list[str] = field(default_factory=list)  # probably-wrong input that was ingested (one line each)
    changed: bool = False  # the dataset was rewritten

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- arrays -> Arrow (vectorised: one buffer per column, no per-step objects) ----------------------
def f32_list_array(a: np.ndarray) -> pa.Array:
    """(n, d) array -> list<float32> column of n rows, built from one flat buffer and an offsets array."""
    a = np.ascontiguousarray(a, np.float32)
    n, d = a.shape
    offsets = pa.array(np.arange(n + 1, dtype=np.int32) * d)
    return pa.ListArray.from_arrays(offsets, pa.array(a.reshape(-1)))


MIN_STEPS_CONSTANT = 10  # a shorter episode may hold still; a longer one with every value fixed is not recorded


def _first_values(row: np.ndarray) -> str:
    shown = ", ".join(f"{v:.4g}" for v in row[:4])
    return f"[{shown}{', ...' if len(row) > 4 else ''}]"


def _check_finite(a: np.ndarray, col: str, ep: EpisodeData) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        step, dim = (np.argwhere(bad)[0].tolist() + [0])[:2] if a.ndim == 2 else (int(np.argmax(bad)), 0)
        raise CarfError(f"{col} has {a[bad][0]} at step {step} (dimension {dim})", path=ep.source,
                        episode=ep.episode_id, hint="fix the recording or drop it (--skip-bad)")


def normalise_gripper(raw: np.ndarray, open_: float, closed: float) -> np.ndarray:
    """steps.gripper = clip((raw - open) / (closed - open), 0, 1): 0 fully open .. 1 fully closed."""
    return (np.clip((raw - open_) / (closed - open_), 0.0, 1.0) + 0.0).astype(np.float32)  # +0.0: no -0.0


def episode_tables(ep: EpisodeData, mapping: Mapping) -> tuple[dict[str, Any], pa.Table, dict[str, pa.Table]]:
    """Validate one episode's arrays and build its steps table and frames tables (and its row of episodes)."""
    n = len(ep.timestamps_ns)
    if n == 0:
        raise CarfError("empty episode (no steps)", path=ep.source, episode=ep.episode_id, hint="drop the recording")
    if len(ep.state) != n or len(ep.action) != n:
        raise CarfError(f"state has {len(ep.state)} rows and action {len(ep.action)}, but there are {n} steps",
                        path=ep.source, episode=ep.episode_id)
    if ep.state.shape[1] == 0:
        raise CarfError("state has no dimensions", path=ep.source, episode=ep.episode_id)
    _check_finite(ep.state, "state", ep)
    _check_finite(ep.action, "action", ep)
    dt = np.diff(ep.timestamps_ns)
    if np.any(dt < 0):
        raise CarfError("step times go backwards", path=ep.source, episode=ep.episode_id)
    if n > 1 and not np.any(dt):
        raise CarfError(f"all {n} steps have the same time ({int(ep.timestamps_ns[0])} ns)", path=ep.source,
                        episode=ep.episode_id, hint="the clock is broken: map another [clock] topic or time")
    if n == 1:
        ep.warnings.append("1 step only (one message on the clock topic?)")
    elif dup := int(np.count_nonzero(dt == 0)):
        ep.warnings.append(f"{dup} of {n} steps have the same time as the step before (duplicate timestamps)")
    for name, values in (("action", ep.action), ("state", ep.state)):
        if n >= MIN_STEPS_CONSTANT and values.shape[1] and np.all(values == values[:1]):
            ep.warnings.append(f"{name} is constant over all {n} steps ({_first_values(values[0])}): "
                               f"{'the command was not recorded?' if name == 'action' else 'a sensor not streamed?'}"
                               " a scorer or policy learns nothing from it; check the mapping's "
                               f"{name} fields (`carf inspect` flags constant fields)")
    cols: dict[str, Any] = {
        S.EPISODE_ID: pa.repeat(pa.scalar(ep.episode_id, pa.string()), n),
        S.STEP: pa.array(np.arange(n, dtype=np.int32)),
        S.TIMESTAMP_NS: pa.array(np.asarray(ep.timestamps_ns, np.int64)),
        S.STATE: f32_list_array(ep.state),
        S.ACTION: f32_list_array(ep.action),
    }
    if ep.gripper_raw is not None:
        _check_finite(ep.gripper_raw, "gripper", ep)
        g = mapping.gripper
        cols[S.GRIPPER] = pa.array(normalise_gripper(ep.gripper_raw, g.open, g.closed))
    else:
        cols[S.GRIPPER] = pa.nulls(n, pa.float32())
    if ep.ee_pos is not None:
        if ep.ee_pos.shape[1] != 3:
            raise CarfError(f"ee_pos has {ep.ee_pos.shape[1]} dimensions, not 3", path=ep.source,
                            episode=ep.episode_id, hint="map x, y, z (e.g. a list of three field paths)")
        _check_finite(ep.ee_pos, "ee_pos", ep)
        cols[S.EE_POS] = f32_list_array(ep.ee_pos)
    else:
        cols[S.EE_POS] = pa.nulls(n, pa.list_(pa.float32()))
    steps = pa.table(cols, schema=S.SCHEMAS[S.STEPS])

    frames: dict[str, pa.Table] = {}
    for cam, fr in ep.frames.items():
        st = F.frame_steps(ep.timestamps_ns, fr.timestamps_ns)
        keep = st >= 0  # frames before the first step belong to no step
        idx = np.flatnonzero(keep)
        m = len(idx)
        media = fr.media_type if isinstance(fr.media_type, str) else None
        frames[cam] = pa.table({
            S.EPISODE_ID: pa.repeat(pa.scalar(ep.episode_id, pa.string()), m),
            S.STEP: pa.array(st[idx].astype(np.int32)),
            S.TIMESTAMP_NS: pa.array(np.asarray(fr.timestamps_ns, np.int64)[idx]),
            S.MEDIA_TYPE: (pa.repeat(pa.scalar(media, pa.string()), m) if media
                           else pa.array(np.asarray(fr.media_type, object)[idx], pa.string())),
            S.IMAGE: pa.array([fr.images[i] for i in idx] if m != len(fr.images) else fr.images, pa.binary()),
        }, schema=S.SCHEMAS[S.FRAMES])
    row = {
        S.EPISODE_ID: ep.episode_id, S.SOURCE: ep.source, S.SOURCE_SHA256: "", S.TASK: ep.task or mapping.source.task,
        S.SUCCESS: None, S.NUM_STEPS: n, S.FPS: ep.fps, S.FAILURE_MODE: ep.failure_mode,
        S.FAILURE_STEP: ep.failure_step, S.CAMERAS: sorted(frames), S.NUM_SUBTASKS: None,
    }
    return row, steps, frames


# ---- a batch of units, in a worker or in-process -------------------------------------------------
BATCH_FILES = 16  # at most this many units are written as one part per table
BATCH_BYTES = 64 << 20  # and at most this many bytes of recordings (a batch's tables are held in memory)
MIN_BATCHES = 16  # while there are this many units, at least this many batches (progress, and --workers' balance)


def batches(sizes: list[int]) -> list[list[int]]:
    """The units (by index, in order) of each batch, from their sizes in bytes. Depends on nothing else (not on
    --workers): the same units always make the same parts."""
    per = max(1, min(BATCH_FILES, -(-len(sizes) // MIN_BATCHES)))
    out: list[list[int]] = []
    size = 0
    for i, s in enumerate(sizes):
        if not out or len(out[-1]) >= per or size + s > BATCH_BYTES:
            out.append([])
            size = 0
        out[-1].append(i)
        size += s
    return out


def ingest_units(units: list[tuple[Unit | RemoteUnit, str]], mapping: Mapping, out: str,
                 part: str) -> list[dict[str, Any]]:
    """Read each (unit, sha256) and write the good ones' rows as one part per table named ``part``; returns per unit
    its source record, or {"error": message} for a bad unit (whose rows are in no part).

    A unit on object storage is fetched here, by the worker that reads it, into a temporary folder (remote.py),
    read, and the folder removed before the batch is written."""
    ds = Dataset(out)
    results: list[dict[str, Any]] = []
    good: list[tuple[int, Unit, str, tuple, remote.LocalCopy | None]] = []
    refused: dict[str, str | None] = {}  # camera -> why the store refuses its table's folder (None: it does not)
    for unit, sha in units:
        copy: remote.LocalCopy | None = None
        try:
            if isinstance(unit, RemoteUnit):
                with remote.local_copy(unit) as copy:  # a CarfError naming the URL if an object cannot be fetched
                    got = read_unit(copy.unit, copy.sha256, mapping)
                unit, sha = copy.unit, copy.sha256
                for r in got[0]:  # the rows name the URLs, not the temporary folder
                    r[S.SOURCE] = copy.name(r[S.SOURCE])
                    r["_warnings"] = [copy.name(w) for w in r["_warnings"]]
            else:
                got = read_unit(unit, sha, mapping)
        except MappingMismatch as e:
            results.append({"error": _named(copy, str(e)), "mismatch": _named(copy, e.message)})
            continue
        except CarfError as e:
            results.append({"error": _named(copy, str(e))})
            continue
        for cam in got[2]:
            if cam not in refused:
                try:
                    ds.table_dir(S.frames_table(cam))
                    refused[cam] = None
                except CarfError as e:  # a name the store refuses (a camera that would leave the dataset)
                    refused[cam] = str(e)
        why = next((refused[c] for c in got[2] if refused[c]), None)
        results.append({"error": _named(copy, why)} if why else {})
        if not why:
            good.append((len(results) - 1, unit, sha, got, copy))
    if good:
        parts = _write_batch(ds, part, [g[3] for g in good])
        fps = {u.root: read_fingerprint(mapping, u.root) for _i, u, _sha, _got, c in good if c is None}  # once per root
        for i, unit, sha, (rows, steps, frames, dims), copy in good:
            if copy is None:
                results[i] = _record(unit, sha, fps[unit.root], rows, steps, frames, dims, parts)
            else:
                rec = _record(unit, sha, "", rows, steps, frames, dims, parts, size=copy.remote.size)
                results[i] = copy.record(rec, mapping.fingerprint())
    return results


def _named(copy: remote.LocalCopy | None, text: str) -> str:
    """``text`` with a fetched copy's temporary folder named by its URL again."""
    return copy.name(text) if copy else text


def read_unit(unit: Unit, sha: str, mapping: Mapping) -> tuple[list[dict[str, Any]], list[pa.Table],
                                                                dict[str, list[pa.Table]], tuple[int, int]]:
    """One unit's episode rows, steps tables and frames tables, validated; CarfError for a bad unit.

    Whatever the file makes a reader library raise becomes a CarfError naming the file, so one corrupt file
    among thousands is reported and skipped like any other bad file instead of aborting the run."""
    try:
        return _read_unit(unit, sha, mapping)
    except CarfError:
        raise
    except Exception as e:  # noqa: BLE001 - the boundary of untrusted bytes: report the file, never abort the run
        raise CarfError(f"carf could not read this file ({type(e).__name__}: {e})", path=str(unit.path),
                        hint="it is probably corrupt; pass --skip-bad to go on without it, and report it if the "
                             "file is sound") from None


def _read_unit(unit: Unit, sha: str, mapping: Mapping) -> tuple[list[dict[str, Any]], list[pa.Table],
                                                                 dict[str, list[pa.Table]], tuple[int, int]]:
    fmt = sources.get(unit.format)
    csv = labels_source.load_csv(unit.root, mapping.labels)
    rows, steps, frames = [], [], {}
    dims: tuple[int, int] | None = None
    for ep in fmt.read(unit, mapping):
        row, st, fr = episode_tables(ep, mapping)
        ep_dims = (ep.state.shape[1], ep.action.shape[1])
        if dims is not None and ep_dims != dims:
            raise CarfError(f"state/action have {ep_dims[0]}/{ep_dims[1]} dimensions, other episodes of the "
                            f"file {dims[0]}/{dims[1]}{dims_clash(ep.field_dims, rows[-1]['_field_dims'], 'in them')}",
                            path=str(unit.path), episode=ep.episode_id)
        dims = ep_dims
        row["_field_dims"] = ep.field_dims
        success, origin = labels_source.resolve(ep.episode_id, unit.rel, ep.labels, mapping.labels, csv,
                                                 ep.episode_index)
        row[S.SUCCESS] = success
        row[S.SOURCE_SHA256] = sha
        row["_label_source"] = origin
        row["_warnings"] = [f"{ep.source}: episode {ep.episode_id}: {w}" for w in ep.warnings]
        if success is None and ep.label_hint and "metadata" in mapping.labels.success:
            row["_label_hint"] = f"{ep.episode_id}: {ep.label_hint}"
        rows.append(row)
        steps.append(st)
        for cam, t in fr.items():
            frames.setdefault(cam, []).append(t)
    if not rows or dims is None:
        raise CarfError("no episodes in this file", path=str(unit.path), hint="drop it or check the format")
    return rows, steps, frames, dims


def _write_batch(ds: Dataset, part: str, units: list[tuple]) -> dict[str, str]:
    """Write the rows of ``units`` (what ``read_unit`` returned for each) as one part per table; {table: part}."""
    ep_rows = [{k: v for k, v in r.items() if not k.startswith("_")} for rows, *_ in units for r in rows]
    steps = [t for _rows, st, *_ in units for t in st]
    frames: dict[str, list[pa.Table]] = {}
    for _rows, _st, fr, _dims in units:
        for cam, ts in fr.items():
            frames.setdefault(cam, []).extend(ts)
    # No fsync per part (three per batch would dominate small files): _publish syncs once before
    # the manifest lists them, so a listed part is always on disk.
    parts = {S.EPISODES: ds.write_part(S.EPISODES, pa.Table.from_pylist(ep_rows, schema=S.SCHEMAS[S.EPISODES]),
                                       part, durable=False),
             S.STEPS: ds.write_part(S.STEPS, pa.concat_tables(steps), part, durable=False)}
    for cam, ts in frames.items():
        parts[S.frames_table(cam)] = ds.write_part(S.frames_table(cam), pa.concat_tables(ts), part, durable=False)
    return parts


def _record(unit: Unit, sha: str, read_fp: str, rows: list[dict[str, Any]], steps: list[pa.Table],
            frames: dict[str, list[pa.Table]], dims: tuple[int, int], parts: dict[str, str],
            size: int | None = None) -> dict[str, Any]:
    """The source record of one unit read as ``read_fp`` says (``read_fingerprint``) whose rows are in ``parts``
    (the tables it has rows in); ``size`` for a fetched copy, whose file is gone by now."""
    return {
        "size": unit.path.stat().st_size if size is None else size, "sha256": sha, "format": unit.format, "root": str(unit.root),
        "rel": unit.rel, "mapping": read_fp, "episodes": [r[S.EPISODE_ID] for r in rows],
        "unlabeled": [r[S.EPISODE_ID] for r in rows if r[S.SUCCESS] is None],
        "label_sources": sorted({r["_label_source"] for r in rows if r["_label_source"]}),
        "num_steps": int(sum(len(t) for t in steps)), "state_dim": dims[0], "action_dim": dims[1],
        "parts": {t: p for t, p in parts.items() if t in (S.EPISODES, S.STEPS)
                  or t[len(S.FRAMES) + 1:] in frames},
        "field_dims": rows[-1]["_field_dims"],
        "warnings": [w for r in rows for w in r["_warnings"]],  # for the report; not kept in carf.json
        **({"label_hint": hint} if (hint := next((r["_label_hint"] for r in rows if r.get("_label_hint")), None))
           else {}),
    }


def dims_clash(here: dict[str, int], there: dict[str, int], where: str) -> str:
    """``: field 'x' has 6 values here and 0 <where>`` for the mapped fields whose lengths differ ('' if unknown)."""
    diff = [f"{spec!r} has {here[spec]} values here and {there[spec]} {where}" for spec in here
            if spec in there and here[spec] != there[spec]]
    return f": field {'; field '.join(diff)}" if diff else ""


def read_fingerprint(mapping: Mapping, root: Path) -> str:
    """Identity of how a unit under ``root`` is read: the mapping and, with ``[labels] csv``, that CSV's content
    (an edited CSV changes labels while the recordings' own sha256 stay the same)."""
    mfp = mapping.fingerprint()
    csv = labels_source.csv_path(root, mapping.labels)
    return fingerprint([mfp, file_sha256(csv)]) if csv is not None else mfp


def _part_name(members: list[tuple[Unit, str, str]]) -> str:
    """A batch's part name from its (unit, sha256, read fingerprint) members. Deterministic: the same files with
    the same mapping always write the same part names (one file: the name it had before batches)."""
    keys = [[u.rel, sha, fp] for u, sha, fp in members]
    return fingerprint(keys[0] if len(keys) == 1 else ["batch", keys])[:20]


# ---- the stage -----------------------------------------------------------------------------------
def ingest(srcs: list[str | os.PathLike], out: str | os.PathLike, mapping: Mapping, config: IngestConfig = IngestConfig(),
           on_start: Callable[[int], None] | None = None, on_unit: Callable[[str], None] | None = None) -> IngestReport:
    """Ingest every recording under ``srcs`` into the dataset at ``out`` (created if absent).

    ``on_start(n)`` is called once with the number of units found, ``on_unit(path)`` once per unit
    (skipped or read), for a progress bar.

    Bad units are reported in the returned report, never half-written; the caller decides the exit status."""
    skipped: list[str] = []
    local = [s for s in srcs if not remote.is_url(s)]
    units: list[Unit | RemoteUnit] = list(sources.discover(local, mapping.source.format, skipped)) if local else []
    seen: set[str] = set()
    for url in (s for s in srcs if remote.is_url(s)):  # listed here; each object is fetched by its worker
        for u in remote.discover(str(url), mapping.source.format, config.storage_options, mapping.labels.csv,
                                 tuple(mapping.cameras.values())):
            if u.url not in seen:
                seen.add(u.url)
                units.append(u)
    ds = Dataset(out)
    if ds.path.exists() and not ds.path.is_dir():
        raise CarfError("the output is a file, not a dataset folder", path=str(ds.path),
                        hint="pass --out a folder; it is created if absent")
    if not ds.exists():
        check_location(ds.path)  # never a dataset inside an export (or another output carf replaces whole)
    created = _missing_dirs(ds.path)  # removed again if this run leaves no dataset behind
    ds.path.mkdir(parents=True, exist_ok=True)
    existed = ds.exists()
    recorded: dict[str, dict[str, Any]] = dict(ds.manifest["sources"])
    root_fps: dict[Path, str] = {}

    def mfp(root: Path) -> str:
        if root not in root_fps:
            root_fps[root] = read_fingerprint(mapping, root)
        return root_fps[root]

    def unit_fp(u: Unit | RemoteUnit) -> str:
        return remote.mapping_fingerprint(mapping.fingerprint(), u) if isinstance(u, RemoteUnit) else mfp(u.root)

    # Sources ingested earlier under another mapping are re-read with this one (one mapping per dataset).
    listed = {_src(u) for u in units}
    if config.prune:
        report_removed = sorted(p for p in recorded if p not in listed)
        for p in report_removed:
            recorded.pop(p)
    else:
        report_removed = []
    for p, rec in recorded.items():
        root = Path(rec.get("root", Path(p).parent))
        if (p not in listed and not remote.is_url(p) and Path(p).exists()  # a file, or a Zarr folder
                and rec.get("mapping") != mfp(root)):
            units.append(Unit(Path(p), root, rec.get("format", "mcap")))
    report = IngestReport(units=len(units), removed=report_removed, warnings=skipped)
    if mapping.fields.gripper is None:
        report.warnings.append("the mapping names no gripper: `carf label` gives every episode one subtask (K = 1) "
                               "and makes no synthetic failures; map one under [fields] gripper if the robot has one")

    # One progress step per unit: unchanged ones advance as soon as their hash matches.
    if on_start:
        on_start(len(units))
    todo: list[tuple[Unit | RemoteUnit, str]] = []
    listed_parts = {t: set(ds.parts(t)) for t in ds.tables()}
    for u in units:
        # A local file by its content's sha256; an object by its listed ETag / size / mtime (nothing fetched).
        sha = u.stamp if isinstance(u, RemoteUnit) else file_sha256(u.path)
        rec = recorded.get(_src(u))
        if (rec and rec.get("object" if isinstance(u, RemoteUnit) else "sha256") == sha
                and rec.get("mapping") == unit_fp(u) and _parts_present(ds, listed_parts, rec)):
            report.unchanged += 1
            if on_unit:
                on_unit(_src(u))
        else:
            todo.append((u, sha))

    sizes = [_size(u) for u, _sha in todo]
    groups = batches(sizes)
    args = [([todo[i] for i in g], mapping, str(ds.path), _part_name([(*todo[i], unit_fp(todo[i][0])) for i in g]))
            for g in groups]
    written = [a[3] for a in args]  # the parts this run's batches write
    done = (lambda k: [on_unit(_src(todo[i][0])) for i in groups[k]]) if on_unit else None
    try:
        if config.ray is not None and args:
            with cluster.connected(config.ray, num_cpus=config.workers if config.workers > 1 else None) as ray:
                out = cluster.run_tasks(ray, ingest_units, args, done, retries=config.ray_retries)
        else:
            out = run_tasks(ingest_units, args, config.workers, done, cost=[sum(sizes[i] for i in g) for g in groups])
    except CarfError:  # a worker died: nothing is published; the parts this run wrote go now
        _discard(ds, written, keep={part for rec in recorded.values() for part in rec.get("parts", {}).values()})
        if not existed:
            _remove_empty(ds, created)
        raise
    results = {_src(todo[i][0]): r for g, rs in zip(groups, out, strict=True) for i, r in zip(g, rs, strict=True)}
    before = dict(ds.manifest["sources"])  # the records as published, to find the parts a re-read source shared

    # Merge in a stable order; a duplicate episode id (same relative path under two roots) is a bad unit.
    owner = {eid: p for p, rec in recorded.items() for eid in rec.get("episodes", [])}
    # The dimensions to match are those of the sources this run keeps as they are: a source being re-read
    # (changed, or under a new mapping that may change the dimensions) does not hold the others to its old ones.
    rereading = {_src(u) for u, _sha in todo}
    dims = next(((r["state_dim"], r["action_dim"]) for p, r in recorded.items()
                 if p not in rereading and "state_dim" in r), None)
    same_dims = [p for p, r in recorded.items() if p not in rereading and (r.get("state_dim"), r.get("action_dim")) == dims]
    for u, _sha in todo:
        p = _src(u)
        res = results[p]
        if "error" not in res:
            clash = [e for e in res["episodes"] if owner.get(e, p) != p]
            if clash:
                res = {"error": f"{p}: episode id {clash[0]} is already taken by {owner[clash[0]]} "
                                f"(rename the file or ingest the folders into separate datasets)"}
            elif dims is not None and (res["state_dim"], res["action_dim"]) != dims:
                ref = (recorded.get(same_dims[0]) or results.get(same_dims[0]) or {}) if same_dims else {}
                files = ", ".join(same_dims[:3]) + (f" and {len(same_dims) - 3} more" if len(same_dims) > 3 else "")
                clash = dims_clash(res.get("field_dims", {}), ref.get("field_dims", {}), f"in {files}")
                res = {"error": f"{p}: state/action have {res['state_dim']}/{res['action_dim']} dimensions but the "
                                f"dataset has {dims[0]}/{dims[1]} ({files}){clash} (same rig, same mapping: one "
                                "dataset; fix or drop the files on the wrong side, or map a fixed slice field[0:N])"}
        if "error" in res:
            report.bad.append((p, res["error"]))
            continue
        report.warnings.extend(res.pop("warnings", []))
        if dims is None or (res["state_dim"], res["action_dim"]) == dims:
            same_dims.append(p)
        dims = dims or (res["state_dim"], res["action_dim"])
        old = recorded.get(p)
        for e in (old or {}).get("episodes", []):
            owner.pop(e, None)
        for e in res["episodes"]:
            owner[e] = p
        recorded[p] = res
        report.ingested.append(p)
        report.episodes_added += len(res["episodes"])
        report.steps_added += res["num_steps"]
    report.unlabeled = sorted(e for r in recorded.values() for e in r.get("unlabeled", []))
    report.unlabeled_hint = next((r["label_hint"] for _p, r in sorted(recorded.items())
                                  if r.get("unlabeled") and r.get("label_hint")), None)

    # Parts this run wrote that will not be listed (bad units, clashes, dimension mismatches) go now, not on the
    # next success; so do the folders of a new --out that ends up holding no dataset.
    _discard(ds, written, keep={part for rec in recorded.values() for part in rec.get("parts", {}).values()})
    if not report.ingested and not existed:
        _remove_empty(ds, created)
    causes = {results[_src(u)].get("mismatch") for u, _sha in todo}
    if len(todo) > 1 and not report.ingested and len(report.bad) == len(todo) and len(causes) == 1 and None not in causes:
        # Every file lacks the same mapped topic or field: the mapping is wrong, say so once (not once per file).
        raise CarfError(f"the mapping fits none of the {len(todo)} files: {causes.pop()}", path=mapping.path,
                        hint="fix the mapping; `carf inspect FILE` lists the topics and field paths")
    if not report.ingested and not existed:
        return report
    if not report.ingested and not report.removed and existed and ds.has(S.EPISODES):
        return report  # nothing changed: leave the dataset exactly as it was
    # A batch part holds the rows of files rejected above (clash, dimensions): the accepted ones get a part
    # without them. And files whose old parts held a re-read or pruned source's rows get parts without those.
    accepted = set(report.ingested)
    for g in groups:
        wrote = [p for p in (_src(todo[i][0]) for i in g) if "error" not in results[p]]
        if any(p in accepted for p in wrote) and not all(p in accepted for p in wrote):
            _filter_parts(ds, [recorded[p] for p in wrote if p in accepted])
    _split_shared(ds, recorded, before, [*report.ingested, *report.removed])
    _publish(ds, recorded, mapping)
    report.changed = True
    return report


def _filter_parts(ds: Dataset, recs: list[dict[str, Any]]) -> None:
    """Give the source records ``recs``, which share their parts with others, parts of their own rows: each table's
    part filtered to their episodes, under a new name (the old part is swept once the manifest no longer lists
    it). A part that is missing or cut short is left as it is (``carf ingest`` re-reads its sources next time)."""
    keep = sorted(e for rec in recs for e in rec["episodes"])
    renamed: dict[tuple[str, str], str] = {}
    for rec in recs:
        for table, part in rec["parts"].items():
            key = (table, part)
            if key not in renamed:
                path = ds.part_path(table, part)
                if part_problem(path) is not None:
                    renamed[key] = part
                    continue
                import pyarrow.compute as pc
                import pyarrow.parquet as pq

                t = pq.read_table(path)
                t = t.filter(pc.is_in(t[S.EPISODE_ID], value_set=pa.array(keep, pa.string())))
                renamed[key] = ds.write_part(table, t, fingerprint(["filtered", part, keep])[:20], durable=False)
            rec["parts"][table] = renamed[key]


def _split_shared(ds: Dataset, recorded: dict[str, dict[str, Any]], before: dict[str, dict[str, Any]],
                  replaced: list[str]) -> None:
    """The sources kept as they were whose parts also hold rows of the ``replaced`` sources (re-read or pruned) get
    parts of their own rows (``_filter_parts``, per group of sources that shared them); their records in
    ``recorded`` are replaced by copies (the published manifest's records stay as they are)."""
    stale = {(t, part) for p in replaced if p in before for t, part in before[p].get("parts", {}).items()}
    groups: dict[str, list[dict[str, Any]]] = {}
    for p, rec in recorded.items():
        if rec is before.get(p) and any((t, part) in stale for t, part in rec.get("parts", {}).items()):
            recorded[p] = rec = {**rec, "parts": dict(rec["parts"])}
            groups.setdefault(rec["parts"].get(S.EPISODES, ""), []).append(rec)
    for recs in groups.values():
        _filter_parts(ds, recs)


def _src(u: Unit | RemoteUnit) -> str:
    """A unit's key in the manifest's sources: its path, or its URL."""
    return u.url if isinstance(u, RemoteUnit) else str(u.path)


def _size(u: Unit | RemoteUnit) -> int:
    return u.size if isinstance(u, RemoteUnit) else u.path.stat().st_size


def _missing_dirs(path: Path) -> list[Path]:
    """``path`` and those of its parents that do not exist yet, deepest first."""
    out = []
    p = path.absolute()
    while not p.exists():
        out.append(p)
        p = p.parent
    return out


def _table_dirs(ds: Dataset) -> list[Path]:
    """The folders that may hold ingest's parts: episodes, steps and every frames/<camera>."""
    dirs = [ds.table_dir(S.EPISODES), ds.table_dir(S.STEPS)]
    frames = ds.subpath(S.FRAMES)
    if frames.is_dir() and not frames.is_symlink():
        dirs += sorted(p for p in frames.iterdir() if p.is_dir() and not p.is_symlink())
    return [d for d in dirs if d.is_dir() and not d.is_symlink()]


def _discard(ds: Dataset, parts: list[str], keep: set[str]) -> None:
    """Delete the part files (and their temporaries) of ``parts`` that no source record lists."""
    drop = set(parts) - keep
    if not drop:
        return
    for folder in _table_dirs(ds):
        for f in folder.iterdir():
            if f.is_file() and f.name.split(".", 1)[0] in drop:
                f.unlink(missing_ok=True)


def _remove_empty(ds: Dataset, created: list[Path]) -> None:
    """Remove the empty table folders of a failed first ingest, and the folders this run created for it."""
    frames = ds.subpath(S.FRAMES)
    for d in [*(p for p in _table_dirs(ds) if p.parent == frames), frames, ds.table_dir(S.EPISODES), ds.table_dir(S.STEPS),
              *created]:
        try:
            d.rmdir()  # only ever an empty folder
        except OSError:
            pass


def _parts_present(ds: Dataset, listed: dict[str, set[str]], rec: dict[str, Any]) -> bool:
    """The source's parts are listed and whole on disk (a part deleted or cut short outside carf is re-read)."""
    return all(part in listed.get(table, ()) and part_problem(ds.part_path(table, part)) is None
               for table, part in rec.get("parts", {}).items())


def _publish(ds: Dataset, recorded: dict[str, dict[str, Any]], mapping: Mapping) -> None:
    """List every source's parts as the tables, replace the manifest, then sweep parts no longer listed."""
    os.sync()  # the parts were written without fsync: make them durable before the manifest names them
    old_tables = {t: ds.parts(t) for t in ds.tables() if t in (S.EPISODES, S.STEPS) or t.startswith(S.FRAMES + "/")}
    tables: dict[str, dict[str, None]] = {S.EPISODES: {}, S.STEPS: {}}
    for p in sorted(recorded):
        for table, part in recorded[p]["parts"].items():
            tables.setdefault(table, {})[part] = None  # a batch's part is listed once, where its first source is
    for t in old_tables:
        if t not in tables:
            ds.manifest["tables"].pop(t, None)
    for t, parts in tables.items():
        ds.set_parts(t, list(parts))
    ds.manifest["sources"] = recorded
    gripper = asdict(mapping.gripper) if mapping.gripper is not None else None
    config = {"mapping": mapping.to_config(), "gripper": gripper}
    fp = ds.table_fingerprint(*sorted(tables))
    prev = ds.stage(STAGE)
    ds.record_stage(STAGE, config, fp, outputs_changed=not prev or prev.get("fingerprint") != fp)
    for t in set(old_tables) | set(tables):
        ds.sweep(t, keep=list(tables.get(t, {})))
