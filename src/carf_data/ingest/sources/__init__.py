"""Source formats, one module each, and the registry that picks one for a path.

A source turns one *unit* (a file, or for LeRobot one data Parquet file) into :class:`EpisodeData`
records: numpy arrays per column, already aligned to the step clock. Ingest does everything else
(labels, gripper normalisation, validation, Arrow tables), so a new format is one module with
``detect``, ``units``, ``read`` and ``inspect`` registered in :data:`REGISTRY`.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from carf_data.core.errors import CarfError

JPEG_QUALITY = 90  # raw images (ROS 2 Image, HDF5 arrays) are encoded to JPEG at this quality


@dataclass
class Frames:
    """One camera's images in one episode, kept encoded."""

    timestamps_ns: np.ndarray  # int64 (m,)
    images: list[bytes]
    media_type: str | list[str] = "image/jpeg"


@dataclass
class EpisodeData:
    """What a source reads for one episode (n steps), before labels and normalisation."""

    episode_id: str
    source: str  # the unit's path
    timestamps_ns: np.ndarray  # int64 (n,): the step clock
    state: np.ndarray  # (n, ds)
    action: np.ndarray  # (n, da)
    gripper_raw: np.ndarray | None = None  # (n,), in the rig's units
    ee_pos: np.ndarray | None = None  # (n, 3)
    frames: dict[str, Frames] = field(default_factory=dict)
    # Labels the recording itself carries, by label source name ("metadata", "next.success", "mask").
    labels: dict[str, bool] = field(default_factory=dict)
    task: str | None = None
    failure_mode: str | None = None
    failure_step: int | None = None
    fps: float | None = None
    field_dims: dict[str, int] = field(default_factory=dict)  # values per step of each mapped state/action spec
    label_hint: str | None = None  # why a label source found nothing (shown when the episode stays unlabeled)
    warnings: list[str] = field(default_factory=list)  # what the reader did that the user should hear about
    episode_index: int | None = None  # its position in a many-episode unit (a Zarr store), for CSV rows keyed by it


@dataclass(frozen=True)
class Unit:
    """One thing ingest hashes, reads and writes as one part: a file, relative to its SRC root."""

    path: Path
    root: Path
    format: str

    @property
    def rel(self) -> str:
        try:
            return self.path.relative_to(self.root).as_posix()
        except ValueError:
            return self.path.name


class SourceFormat(Protocol):
    name: str

    def detect(self, path: Path) -> bool: ...

    def units(self, root: Path) -> list[Path]: ...

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]: ...

    def inspect(self, path: Path) -> dict[str, Any]: ...


_MODULES = {"mcap": "carf_data.ingest.sources.mcap", "hdf5": "carf_data.ingest.sources.hdf5",
            "lerobot": "carf_data.ingest.sources.lerobot", "rosbag": "carf_data.ingest.sources.rosbag",
            "zarr": "carf_data.ingest.sources.zarr_buffer", "rlds": "carf_data.ingest.sources.rlds"}
READS = ".mcap, .hdf5/.h5, .bag/.db3, .zarr/.zarr.zip and LeRobot v2.1/v3 or RLDS (TFDS builder) folders"
REGISTRY: dict[str, SourceFormat] = {}


def get(name: str) -> SourceFormat:
    """The source format called ``name`` (its module is imported on first use)."""
    if name not in REGISTRY:
        if name not in _MODULES:
            raise CarfError(f"unknown source format `{name}`", hint=f"use one of {', '.join(_MODULES)}")
        REGISTRY[name] = importlib.import_module(_MODULES[name]).SOURCE
    return REGISTRY[name]


def names() -> tuple[str, ...]:
    return tuple(_MODULES)


def detect(path: Path) -> str | None:
    """The format of a file or folder, or None."""
    for name in _MODULES:
        if get(name).detect(path):
            return name
    return None


def discover(srcs: list[str | Path], forced: str | None = None, skipped: list[str] | None = None) -> list[Unit]:
    """All units under the SRC paths (files or folders, searched recursively), in a stable order.

    A file of an unknown format given explicitly is an error; inside folders, unknown files are ignored, and a
    dangling symlink (a recording that is not there) is appended to ``skipped`` as a warning line."""
    units: list[Unit] = []
    for src in srcs:
        p = Path(src)
        if not p.exists():
            raise CarfError("no such file or folder", path=str(p))
        p = p.resolve()
        if p.is_file():
            fmt = forced or detect(p)
            if fmt is None:
                raise CarfError(
                    "unknown format", path=str(p),
                    hint=f"carf reads {READS}; set [source] format in the mapping",
                )
            units.append(Unit(p, p.parent, fmt))
            continue
        if skipped is not None:
            skipped.extend(f"{q}: a symlink to {os.readlink(q)}, which does not exist; skipped"
                           for q in sorted(p.rglob("*")) if q.is_symlink() and not q.exists())
        found = 0
        for name in ((forced,) if forced else names()):
            fmt = get(name)
            for u in fmt.units(p):
                units.append(Unit(u, p.parent if u == p else p, name))  # a folder that is itself a unit (Zarr)
                found += 1
        if not found:
            raise CarfError(f"no recordings found (carf reads {READS})", path=str(p),
                            hint="check the path, or set [source] format in the mapping")
    seen: set[Path] = set()
    unique = []
    for u in units:
        if u.path not in seen:
            seen.add(u.path)
            unique.append(u)
    return unique


@contextmanager
def unreadable(path: str | os.PathLike, episode: str, errors: Callable[[], tuple[type[BaseException], ...]],
               what: str, hint: str = "the file is truncated or corrupt; pass --skip-bad to go on without it"
               ) -> Iterator[None]:
    """Turn what a truncated or corrupt file raises inside a reader library (one of ``errors()``, asked only
    when something is raised: it may import the library) into one CarfError naming the file: "not a
    readable <what> (<type>: <message>)"."""
    try:
        yield
    except CarfError:
        raise
    except errors() as e:
        raise CarfError(f"not a readable {what} ({type(e).__name__}: {e})", path=str(path), episode=episode,
                        hint=hint) from None


def episode_stem(rel: str) -> str:
    """Episode id part from a path relative to the SRC root: "success/ep_0003.mcap" -> "success/ep_0003"."""
    return rel.rsplit(".", 1)[0] if "." in rel.rsplit("/", 1)[-1] else rel


def inspect_paths(paths: list[str | Path]) -> dict[str, Any]:
    """`carf inspect FILE...`: each file's :func:`inspect_path`, the fields whose array length varies
    within a file's sample or between the files (with the files of each length), and the data-quality
    flags of ``inspect_summary`` (constant fields, absurd time spans)."""
    from carf_data.ingest.sources.field_stats import across_files
    from carf_data.ingest.sources.inspect_summary import flags

    infos = [inspect_path(p) for p in paths]
    return {"files": infos, "varying": across_files(infos), "flags": flags(infos)}


def inspect_path(path: str | Path) -> dict[str, Any]:
    """What `carf inspect` shows for a file or folder: topics / keys / columns and their field paths."""
    p = Path(path)
    if not p.exists():
        raise CarfError("no such file or folder", path=str(p))
    fmt = detect(p)
    if fmt is None:
        hint = ("give one recording in it, e.g. `carf inspect FOLDER/ep_0001.mcap`" if p.is_dir()
                else f"carf reads {READS}")
        builder = next((f.parent for f in sorted(p.rglob("features.json")) if get("rlds").detect(f.parent)),
                       None) if p.is_dir() else None
        if builder is not None:  # a folder above an RLDS dataset's builder folder
            hint = f"give one recording in it, or the TFDS builder folder: `carf inspect {builder}`"
        raise CarfError("a folder that is not a LeRobot dataset or a Zarr store" if p.is_dir() else "unknown format",
                        path=str(p),
                        hint=hint)
    return get(fmt).inspect(p)
