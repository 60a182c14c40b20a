"""A dataset on disk: Parquet tables made of parts, and the ``carf.json`` manifest.

Layout::

    DS/carf.json                   manifest: format version, sources, stages, parts of each table
    DS/<table>/<part>.parquet      one or more parts per table (zstd)
    DS/frames/<camera>/<part>.parquet

Atomicity: a part is written under a temporary name and renamed; the manifest, which lists the
parts that make up each table, is then replaced atomically. Readers go through the manifest, so a
crash at any point leaves the previous version readable. Parts no longer listed are deleted after
the manifest that drops them has landed (and swept on the next write after a crash).

Confinement: every path is built from a name that may come from outside (a camera name in the mapping, a
table or part name read back from ``carf.json``), so each name is checked against ``schema.NAME_PATTERN``
and the path it makes must resolve inside the dataset folder; anything else is a CarfError, never a write
or a delete elsewhere.

Stages (ingest, label, score, ...) record the config they ran with and a fingerprint of their
inputs; recording a stage whose outputs changed marks every downstream stage stale.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from carf_data.core import schema as S
from carf_data.core.confine import confined
from carf_data.core.errors import CarfError
from carf_data.core.outputs import output_above

if TYPE_CHECKING:  # imported where a table is read: ingest writes Arrow tables and needs no polars (~0.2 s)
    import polars as pl

# Which stages consume the outputs of which: recording a stage marks all its descendants stale.
STAGE_DEPENDS: dict[str, tuple[str, ...]] = {
    "ingest": (),
    "label": ("ingest",),
    "annotate": ("ingest",),
    "score": ("label", "annotate"),  # curated applies the annotations
    "audit": ("score",),
    "view": ("score",),
}


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def fingerprint(obj: Any) -> str:
    """sha256 of a JSON-serialisable object (sorted keys): the identity of a config or input set."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The sha256 of a file's bytes; of a folder (a Zarr store), of every file's relative path and sha256."""
    if os.path.isdir(path):
        h = hashlib.sha256()
        root = Path(path)
        for p in sorted(q for q in root.rglob("*") if q.is_file()):
            h.update(f"{p.relative_to(root).as_posix()}\0{file_sha256(p, chunk)}\n".encode())
        return h.hexdigest()
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


_NAME = re.compile(S.NAME_PATTERN)


def check_name(name: Any, what: str, path: str | os.PathLike | None = None, hint: str | None = None) -> str:
    """``name`` if it is safe as one folder or file name inside a dataset, else a CarfError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise CarfError(f"{what} {name!r} is not a safe name (letters, digits, _ . -; not starting with a dot)",
                        path=None if path is None else str(path), hint=hint)
    return name


def check_table_name(table: Any, path: str | os.PathLike | None = None, hint: str | None = None) -> str:
    """A table name is one or two safe names joined by ``/`` (``steps``, ``frames/front``)."""
    comps = table.split("/") if isinstance(table, str) else [table]
    if not 1 <= len(comps) <= 2:
        raise CarfError(f"table name {table!r} is not a safe name", path=None if path is None else str(path), hint=hint)
    for c in comps:
        check_name(c, "table name" if len(comps) == 1 else f"table name {table!r}: component", path, hint)
    return table


def _check_manifest(m: Any, path: Path) -> dict[str, Any]:
    """The manifest's shape and every name in it that becomes a path (a crafted carf.json must not steer writes)."""
    hint = "carf.json was edited or is corrupt; restore it or re-ingest into a new --out"
    if not isinstance(m, dict):
        raise CarfError(f"carf.json is not a JSON object (it holds a {type(m).__name__})", path=str(path), hint=hint)
    for key in ("sources", "tables", "stages", "metrics"):
        if key in m and not isinstance(m[key], dict):
            raise CarfError(f"carf.json: `{key}` is not an object", path=str(path), hint=hint)
    if "format_version" in m and (isinstance(m["format_version"], bool) or not isinstance(m["format_version"], int)):
        raise CarfError(f"carf.json: format_version {m['format_version']!r} is not an integer", path=str(path),
                        hint=hint)
    for table, entry in m.get("tables", {}).items():
        check_table_name(table, path, hint)
        parts = entry.get("parts") if isinstance(entry, dict) else None
        if not isinstance(parts, list):
            raise CarfError(f"carf.json: table {table!r} has no list of parts", path=str(path), hint=hint)
        for part in parts:
            check_name(part, f"table {table!r}: part", path, hint)
    for src, rec in m.get("sources", {}).items():
        if not isinstance(rec, dict) or not isinstance(rec.get("parts", {}), dict):
            raise CarfError(f"carf.json: source {src!r} is not a source record", path=str(path), hint=hint)
        for table, part in rec.get("parts", {}).items():
            check_table_name(table, path, hint)
            check_name(part, f"source {src!r}: table {table!r}: part", path, hint)
    return m


def check_location(path: Path) -> None:
    """Refuse a new dataset inside the output folder of a carf command (an export, a view, a run): replacing that
    output would delete the dataset. The demo's folder is the one output that holds a dataset."""
    above = output_above(path)
    if above is not None and above[1] != "demo":
        raise CarfError(f"is inside the output of `carf {above[1]}` ({above[0]}); a dataset there would be deleted "
                        "with it", path=str(path), hint="pass an --out outside that folder")


def _empty_manifest() -> dict[str, Any]:
    return {"format_version": S.FORMAT_VERSION, "created": _now(), "sources": {}, "tables": {}, "stages": {}, "metrics": {}}


class Dataset:
    """A carf dataset directory. Cheap to construct; reads the manifest lazily."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._manifest: dict[str, Any] | None = None
        self._checked: set[tuple[str, ...]] = set()  # part lists already found whole (checked once per instance)

    # ---- manifest ------------------------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.path / S.MANIFEST

    def exists(self) -> bool:
        return self.manifest_path.is_file()

    @classmethod
    def open(cls, path: str | os.PathLike) -> Dataset:
        """Open an existing dataset or raise a CarfError that says how to make one."""
        ds = cls(path)
        if not ds.exists():
            raise CarfError(
                "not a carf dataset (no carf.json)", path=str(path), hint="create one with `carf ingest SRC --out DS`"
            )
        ds.manifest  # noqa: B018  (validate now)
        return ds

    @classmethod
    def create(cls, path: str | os.PathLike) -> Dataset:
        """Open a dataset, creating an empty one (and its manifest) if none is there."""
        ds = cls(path)
        if not ds.exists():
            check_location(ds.path)
            ds.path.mkdir(parents=True, exist_ok=True)
            ds._manifest = _empty_manifest()
            ds.save_manifest()
        return ds

    @property
    def manifest(self) -> dict[str, Any]:
        if self._manifest is None:
            try:
                m = json.loads(self.manifest_path.read_text())
            except FileNotFoundError:
                m = _empty_manifest()
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise CarfError(f"carf.json is not valid JSON ({e})", path=str(self.manifest_path)) from None
            _check_manifest(m, self.manifest_path)
            if m.get("format_version", 0) > S.FORMAT_VERSION:
                raise CarfError(
                    f"dataset format {m.get('format_version')} is newer than this carf ({S.FORMAT_VERSION})",
                    path=str(self.path),
                    hint="upgrade carf",
                )
            for key, value in _empty_manifest().items():
                m.setdefault(key, value)
            self._manifest = m
        return self._manifest

    def save_manifest(self) -> None:
        self.manifest["updated"] = _now()
        atomic_write_bytes(self.manifest_path, json.dumps(self.manifest, indent=2, sort_keys=True).encode())

    def reload(self) -> None:
        self._manifest = None

    # ---- tables --------------------------------------------------------------------------------
    def tables(self) -> list[str]:
        return sorted(self.manifest["tables"])

    def has(self, table: str) -> bool:
        return table in self.manifest["tables"]

    def parts(self, table: str) -> list[str]:
        """The part names (file stems) that make up ``table`` now."""
        return list(self.manifest["tables"].get(table, {}).get("parts", []))

    def table_dir(self, table: str) -> Path:
        """The folder of ``table``'s parts: refused unless the name is safe and the folder lies inside the dataset
        (a symlinked folder that leads out is refused too)."""
        check_table_name(table, self.path)
        return confined(self.path, self.path / table, f"table {table!r}")

    def subpath(self, *names: str) -> Path:
        """DS/<name>/... for a folder or file a stage keeps beside the tables (``scorer``, ``views/<name>``,
        ``runs/<method>``, ``audit``): each name must be safe and the path must resolve inside the dataset, so a
        symlink that leads out is refused before anything is written (core/confine.py)."""
        for n in names:
            if not isinstance(n, str) or n in ("", ".", "..") or "/" in n or "\\" in n or "\0" in n:
                raise CarfError(f"{n!r} is not one folder or file name", path=str(self.path))
        return confined(self.path, self.path.joinpath(*names), "/".join(names) + "/")

    def part_path(self, table: str, part: str) -> Path:
        return self.table_dir(table) / f"{check_name(part, f'table {table!r}: part', self.path)}.parquet"

    def part_paths(self, table: str) -> list[Path]:
        return [self.part_path(table, p) for p in self.parts(table)]

    def cameras(self) -> list[str]:
        prefix = S.FRAMES + "/"
        return sorted(t[len(prefix):] for t in self.tables() if t.startswith(prefix))

    def checked_part_paths(self, table: str) -> list[Path]:
        """The part paths of ``table``, each checked to be there and to end in Parquet's footer magic: a part
        deleted or cut short outside carf is one CarfError naming it, not a reader's traceback later."""
        paths = self.part_paths(table)
        key = (table, *self.parts(table))
        if key in self._checked:
            return paths
        for p in paths:
            problem = part_problem(p)
            if problem:
                hint = ("run `carf ingest` again with the same sources: it re-reads those whose parts are gone"
                        if _WRITTEN_BY.get(table.split("/")[0], "ingest") == "ingest"
                        else f"{_which_stage_writes(table).replace(' first', '')} --force to rewrite it")
                raise CarfError(f"table `{table}`: part {p.name} {problem}", path=str(self.path), hint=hint)
        self._checked.add(key)
        return paths

    def scan(self, table: str) -> pl.LazyFrame:
        """A lazy polars scan of a table (empty, with the table's schema, if it has no parts)."""
        import polars as pl

        if not self.has(table):
            raise CarfError(f"has no `{table}` table", path=str(self.path), hint=_which_stage_writes(table))
        paths = self.checked_part_paths(table)
        if not paths:
            return pl.LazyFrame(pl.from_arrow(S.schema_for(table).empty_table()))
        return pl.scan_parquet([str(p) for p in paths], glob=False)  # a path may hold [ * ?

    def read(self, table: str, columns: list[str] | None = None) -> pl.DataFrame:
        lf = self.scan(table)
        if columns is not None:
            lf = lf.select(columns)
        return lf.collect()

    def read_arrow(self, table: str, columns: list[str] | None = None) -> pa.Table:
        if not self.has(table):
            raise CarfError(f"has no `{table}` table", path=str(self.path), hint=_which_stage_writes(table))
        paths = self.checked_part_paths(table)
        if not paths:
            t = S.schema_for(table).empty_table()
            return t.select(columns) if columns else t
        return pa.concat_tables([pq.read_table(p, columns=columns) for p in paths])

    def write_part(self, table: str, data: pa.Table | pl.DataFrame, part: str | None = None,
                   durable: bool = True) -> str:
        """Write one part file of ``table`` atomically and return its name. Does not list it in the
        manifest: pass the names to :meth:`set_parts` (then :meth:`save_manifest`) to publish them.
        ``durable=False`` skips the per-file fsync; the caller must ``os.sync()`` before publishing."""
        arrow = _to_arrow(table, data)
        part = part or uuid.uuid4().hex[:16]
        path = self.part_path(table, part)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        pq.write_table(arrow, tmp, compression="zstd")
        if durable:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
        return part

    def set_parts(self, table: str, parts: Iterable[str], meta: Mapping[str, Any] | None = None) -> None:
        """List ``parts`` as the whole of ``table`` in the (unsaved) manifest."""
        entry = {"parts": list(parts), "updated": _now()}
        if meta:
            entry.update(meta)
        self.manifest["tables"][table] = entry

    def write(self, table: str, data: pa.Table | pl.DataFrame, meta: Mapping[str, Any] | None = None) -> None:
        """Replace ``table`` with ``data`` atomically (one part), then delete the parts it replaced."""
        part = self.write_part(table, data)
        self.set_parts(table, [part], meta)
        self.save_manifest()
        self.sweep(table, keep=[part])

    def drop(self, table: str) -> None:
        self.manifest["tables"].pop(table, None)
        self.save_manifest()
        self.sweep(table, keep=[])

    def sweep(self, table: str, keep: Iterable[str]) -> None:
        """Delete part files of ``table`` that are not in ``keep`` (orphans of a crash, replaced parts)."""
        keep = set(keep)
        folder = self.table_dir(table)
        if not folder.is_dir():
            return
        for f in folder.iterdir():
            # A temporary file is always an orphan here, even one named after a kept part: part names are
            # deterministic, so a run killed mid-write leaves "<part>.parquet.tmp-..." of a part the next run keeps.
            if f.is_file() and (".tmp-" in f.name or (f.suffix == ".parquet" and f.stem not in keep)):
                f.unlink(missing_ok=True)

    # ---- stages --------------------------------------------------------------------------------
    def stage(self, name: str) -> dict[str, Any] | None:
        return self.manifest["stages"].get(name)

    def is_stale(self, name: str) -> bool:
        """True if stage ``name`` ran but something upstream changed since (its outputs are out of date)."""
        return (self.stage(name) or {}).get("status") == "stale"

    def require_stage(self, name: str, table: str, missing: str, stale: str) -> dict[str, Any]:
        """Stage ``name``'s record, for a command that reads its ``table``: one CarfError when the stage has not
        run (``missing``: what the command needs it for) or is stale (``stale``: what changed since)."""
        st = self.stage(name)
        if st is None or not self.has(table):
            raise CarfError(f"is not {missing}", path=str(self.path), hint=f"run `carf {name} DS` first")
        if self.is_stale(name):
            raise CarfError(stale, path=str(self.path), hint=f"run `carf {name} DS` again")
        return st

    def is_current(self, name: str, fp: str) -> bool:
        """True if stage ``name`` last ran with fingerprint ``fp`` and nothing upstream changed since."""
        st = self.stage(name)
        return bool(st and st.get("status") == "current" and st.get("fingerprint") == fp)

    def record_stage(self, name: str, config: Mapping[str, Any], fp: str, outputs_changed: bool = True,
                     save: bool = True, **extra: Any) -> None:
        """Record that stage ``name`` ran with ``config``; if its outputs changed, mark descendants stale."""
        self.manifest["stages"][name] = {"config": dict(config), "fingerprint": fp, "status": "current",
                                         "updated": _now(), **extra}
        if outputs_changed:
            for d in descendants(name):
                if d in self.manifest["stages"]:
                    self.manifest["stages"][d]["status"] = "stale"
        if save:
            self.save_manifest()

    def table_fingerprint(self, *tables: str) -> str:
        """Identity of the current content of ``tables`` (their part names change with every write)."""
        return fingerprint({t: self.parts(t) for t in tables})


_PARQUET_MAGIC = b"PAR1"


def part_problem(path: Path) -> str | None:
    """Why the part file at ``path`` cannot be read (missing, or cut short), or None. Reads 4 bytes."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            if size < 12:
                return f"is truncated ({size} bytes)"
            f.seek(size - 4)
            if f.read(4) != _PARQUET_MAGIC:
                return "is truncated or corrupt (no Parquet footer)"
    except FileNotFoundError:
        return "is missing (deleted outside carf?)"
    except IsADirectoryError:
        return "is a folder, not a file"
    return None


def descendants(stage: str) -> list[str]:
    out: list[str] = []
    frontier = [stage]
    while frontier:
        cur = frontier.pop()
        for s, deps in STAGE_DEPENDS.items():
            if cur in deps and s not in out:
                out.append(s)
                frontier.append(s)
    return out


_WRITTEN_BY = {
    S.EPISODES: "ingest", S.STEPS: "ingest", S.FRAMES: "ingest", S.SUBTASKS: "label", S.LABELS: "label",
    S.SYNTHETIC: "label", S.SCORES: "score", S.SEGMENTS: "score", S.CURATED: "score",
    S.ANNOTATIONS: "annotate", S.REVIEWS: "annotate",
}


def _which_stage_writes(table: str) -> str:
    stage = _WRITTEN_BY.get(table.split("/")[0], "ingest")
    return f"run `carf {stage} DS` first"


def _to_arrow(table: str, data: pa.Table | pl.DataFrame) -> pa.Table:
    arrow = data if isinstance(data, pa.Table) else data.to_arrow()  # a polars DataFrame
    schema = S.schema_for(table) if table.split("/")[0] in S.SCHEMAS else None
    if schema is None:
        return arrow
    missing = [f.name for f in schema if f.name not in arrow.column_names]
    if missing:
        raise ValueError(f"table {table} is missing columns {missing}")
    # Cast to the declared schema (extra columns are kept after the declared ones).
    # Only the columns whose type differs (a cast imports pyarrow.compute, ~0.3 s a process, which ingest's
    # tables of the declared types never need).
    cols = [c if (c := arrow.column(f.name)).type == f.type else c.cast(f.type) for f in schema]
    extra = [n for n in arrow.column_names if n not in schema.names]
    out = pa.Table.from_arrays(cols + [arrow.column(n) for n in extra],
                               schema=pa.schema(list(schema) + [arrow.schema.field(n) for n in extra]))
    return out
