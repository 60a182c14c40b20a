"""LeRobot dataset folders, v3 and v2.x, told apart by ``meta/info.json``'s ``codebase_version``:

- v3: ``data/chunk-*/file-*.parquet`` (many episodes per file), tasks in ``meta/tasks.parquet``;
- v2.0 / v2.1 (LeRobot up to 0.3.x): ``data/chunk-*/episode_*.parquet`` (one episode per file), tasks in
  ``meta/tasks.jsonl`` (``{"task_index", "task"}`` per line), episodes in ``meta/episodes.jsonl``.

Both keep the same columns in their data files, so one reader does both. Each data file is one unit (hashed
and written as one part; an episode never spans two files). Rows
carry ``episode_index``, ``frame_index``, ``timestamp`` (seconds), ``observation.state``, ``action``, and
optionally ``next.success`` (the episode succeeded if any of its frames says so) and ``task_index``
(resolved through the tasks file). Field paths are column names with optional selectors
(``action[-1]``); the default mapping is ``state = "observation.state"``, ``action = "action"``.
Cameras: ``[cameras] name = "observation.images.name"`` maps a LeRobot ``image`` feature (a column of
``{bytes, path}`` structs, the encoded images embedded in the data Parquet, as ``carf export --format lerobot``
writes them) to ``frames/<name>``, one image per frame at the frame's time, bytes kept as they are; a ``video``
feature (``videos/``, most Hub datasets' cameras) is decoded from its MP4 at each frame's time and stored as JPEG
(``lerobot_video``). Episode ids: "<folder name>/episode_000012".
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import EpisodeData, Frames, Unit
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources.lerobot_video import NO_CHECKSUM as VIDEO_UNCHECKED
from carf_data.ingest.sources.lerobot_video import VideoFrames
from carf_data.ingest.sources.parquet_check import NO_CHECKSUM, has_page_crcs

INFO = Path("meta") / "info.json"
# The data files of each major version (v1.x, before the chunked layout, is refused).
DATA_GLOB = {"v3": "chunk-*/file-*.parquet", "v2": "chunk-*/episode_*.parquet"}
TASKS = {"v3": "meta/tasks.parquet", "v2": "meta/tasks.jsonl"}
# What the reader of one data file reads besides it (a copy from object storage fetches these with it).
META_READ = {v: (INFO.as_posix(), t) for v, t in TASKS.items()}
FPS_WITHOUT_INFO = 30.0  # the frame rate taken when info.json names none and the rows have no timestamp


def version(info: dict[str, Any], root: str | Path) -> str:
    """"v3" or "v2" from ``codebase_version``; any other version is a CarfError saying what to do."""
    v = str(info.get("codebase_version", ""))
    major = v.split(".", 1)[0]
    if major not in DATA_GLOB:
        raise CarfError(f"LeRobot dataset version {v or '?'} is not supported (carf reads v2.0, v2.1 and v3.x)",
                        path=str(root), hint="convert it to v2.1 or v3 with LeRobot's conversion scripts")
    return major


def _info(root: Path) -> dict[str, Any]:
    return parse_info((root / INFO).read_bytes(), root)


def parse_info(data: bytes, root: str | Path) -> dict[str, Any]:
    """``meta/info.json``'s bytes as a dict; CarfError naming the dataset ``root`` (a path or a URL)."""
    try:
        info = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CarfError(f"meta/info.json is not valid JSON ({e})", path=str(root)) from None
    if not isinstance(info, dict):
        raise CarfError(f"meta/info.json is not a JSON object (it holds a {type(info).__name__})", path=str(root),
                        hint="restore the dataset's meta/info.json")
    return info


def _fps(info: dict[str, Any], root: Path) -> float | None:
    fps = info.get("fps")
    if fps is None:
        return None
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < float("inf"):
        raise CarfError(f"meta/info.json: fps {fps!r} is not a positive number", path=str(root),
                        hint='write e.g. "fps": 30')
    return float(fps)


def _is_root(path: Path) -> bool:
    return path.is_dir() and (path / INFO).is_file()


def _root_of(data_file: Path) -> Path:
    return data_file.parents[2]  # <root>/data/chunk-000/file-000.parquet


def _tasks_jsonl(root: Path) -> dict[int, str]:
    """v2.x ``meta/tasks.jsonl``: one ``{"task_index": i, "task": "..."}`` per line."""
    p = root / TASKS["v2"]
    if not p.is_file():
        return {}
    out: dict[int, str] = {}
    try:
        lines = p.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise CarfError(f"meta/tasks.jsonl is not text ({e})", path=str(root), hint="restore it") from None
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise CarfError(f"meta/tasks.jsonl line {i + 1} is not JSON ({e})", path=str(root),
                            hint="restore it, or delete it to ingest without task names") from None
        if not isinstance(row, dict) or not isinstance(row.get("task_index"), int) or not isinstance(row.get("task"), str):
            raise CarfError(f"meta/tasks.jsonl line {i + 1} is not {{\"task_index\": int, \"task\": str}}",
                            path=str(root), hint="restore it, or delete it to ingest without task names")
        out[row["task_index"]] = row["task"]
    return out


def _tasks(root: Path, major: str = "v3") -> dict[int, str]:
    if major == "v2":
        return _tasks_jsonl(root)
    p = root / TASKS["v3"]
    if not p.is_file():
        return {}
    try:
        t = pq.read_table(p)
    except (pa.ArrowException, OSError) as e:
        raise CarfError(f"meta/tasks.parquet is not a readable Parquet file ({e})", path=str(root),
                        hint="restore it, or delete it to ingest without task names") from None
    names = t.column_names
    text = "task" if "task" in names else next((c for c in names if c != "task_index"), None)
    if "task_index" not in names or text is None:
        return {}
    return dict(zip(t["task_index"].to_pylist(), t[text].to_pylist(), strict=True))


def _is_video(info: dict[str, Any], spec: str) -> bool:
    return info.get("features", {}).get(spec, {}).get("dtype") == "video"


def _image_column(table: pa.Table, spec: str, info: dict[str, Any], path: str) -> pa.Array:
    """The encoded images of an ``image`` feature column (struct ``{bytes, path}``)."""
    if spec not in table.column_names:
        raise CarfError(f"camera column {spec!r} is not in the data; columns: {', '.join(table.column_names)}",
                        path=path, hint="fix [cameras] in the mapping")
    arr = table[spec].combine_chunks()
    if not pa.types.is_struct(arr.type) or arr.type.get_field_index("bytes") < 0:
        raise CarfError(f"camera column {spec!r} is not a LeRobot image feature ({arr.type})", path=path,
                        hint="map an `image` feature in [cameras]")
    images = arr.field("bytes")
    if images.null_count or arr.null_count:
        row = int(np.flatnonzero(images.is_null().to_numpy(zero_copy_only=False) |
                                 arr.is_null().to_numpy(zero_copy_only=False))[0])
        raise CarfError(f"camera column {spec!r} has no image bytes at row {row} (an image stored by path only)",
                        path=path, hint="embed the images in the Parquet, or leave the camera out of [cameras]")
    return images


def _media_type(data: bytes) -> str:
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


def _matrix(col: pa.ChunkedArray, spec: str, path: str) -> np.ndarray:
    """A (fixed-size) list column as an (n, d) array, or a scalar column as (n,)."""
    arr = col.combine_chunks()
    if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        n = len(arr)
        if arr.null_count:
            row = int(np.flatnonzero(arr.is_null().to_numpy(zero_copy_only=False))[0])
            raise CarfError(f"column {spec!r} is null at row {row}", path=path)
        # Every row must have the same length: a total that merely divides by n would reshape into shifted rows.
        import pyarrow.compute as pc  # here, not at the top: detecting a format imports this module (~0.3 s)

        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        if n and (lengths != lengths[0]).any():
            row = int(np.argmax(lengths != lengths[0]))
            raise CarfError(f"column {spec!r} changes length between frames: {lengths[0]} at row 0, "
                            f"{lengths[row]} at row {row}", path=path, hint="map a fixed slice, e.g. column[0:N]")
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return arr.to_numpy(zero_copy_only=False)


class LeRobotSource:
    name = "lerobot"

    def detect(self, path: Path) -> bool:
        if not _is_root(path):
            return False
        version(_info(path), path)
        return True

    def units(self, root: Path) -> list[Path]:
        roots = [root] if _is_root(root) else sorted(p.parent.parent for p in root.rglob("meta/info.json"))
        out = []
        for r in roots:
            if self.detect(r):
                out.extend(sorted((r / "data").glob(DATA_GLOB[version(_info(r), r)])))
        return out

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        path = str(unit.path)
        root = _root_of(unit.path)
        info = _info(root)
        major = version(info, root)
        fps = _fps(info, root)
        try:
            crcs = has_page_crcs(unit.path)  # where the pages carry CRCs they are checked as the file is read
            table = pq.read_table(unit.path, page_checksum_verification=bool(crcs))
        except (pa.ArrowException, OSError) as e:
            raise CarfError(f"not a readable Parquet file ({e})", path=path) from None
        unchecked = NO_CHECKSUM if crcs is False else None
        cols = table.column_names
        for need in ("episode_index", "frame_index"):
            if need not in cols:
                raise CarfError(f"column {need} missing; columns: {', '.join(cols)}", path=path)
        fm = mapping.fields
        specs = {"state": fm.state or ("observation.state",), "action": fm.action or ("action",)}
        if fm.gripper:
            specs["gripper"] = (fm.gripper,)
        if fm.ee_pos:
            specs["ee_pos"] = fm.ee_pos

        ep_idx = table["episode_index"].to_numpy()
        order = np.lexsort((table["frame_index"].to_numpy(), ep_idx))
        table = table.take(pa.array(order))
        ep_idx = ep_idx[order]
        matrices: dict[str, np.ndarray] = {}

        def column(col: str) -> np.ndarray:
            parts = []
            for spec in specs[col]:
                split = F.split_topic(spec, cols)
                if split is None:
                    raise CarfError(f"column {spec!r} is not in the data; columns: {', '.join(cols)}", path=path,
                                    hint="fix the mapping (see `carf inspect FOLDER`)")
                key, rest = split
                if key not in matrices:
                    matrices[key] = _matrix(table[key], key, path)
                m = matrices[key]
                m = m.reshape(len(m), -1)
                parts.append(F.select_columns(m, F.parse_indices(rest, spec), spec=spec, path=path, episode=""))
            return np.concatenate(parts, axis=1)

        data = {c: column(c) for c in specs}
        if "gripper" in data:
            data["gripper"] = F.gripper_values(data["gripper"], spec=fm.gripper, path=path, episode="",
                                               hint='select one dimension, e.g. "action[-1]"')
        videos = {name: spec for name, spec in mapping.cameras.items() if _is_video(info, spec)}
        cams = {name: _image_column(table, spec, info, path) for name, spec in mapping.cameras.items()
                if name not in videos}
        video = VideoFrames(root, info, major) if videos else None
        ts = table["timestamp"].to_numpy() if "timestamp" in cols else None
        succ = table["next.success"].to_numpy(zero_copy_only=False) if "next.success" in cols else None
        task_idx = table["task_index"].to_numpy() if "task_index" in cols else None
        tasks = _tasks(root, major) if task_idx is not None else {}
        # Episode boundaries in the sorted rows: one slice per episode, no per-row Python.
        starts = np.flatnonzero(np.r_[True, ep_idx[1:] != ep_idx[:-1]])
        ends = np.r_[starts[1:], len(ep_idx)]
        for a, b in zip(starts, ends, strict=True):
            e = int(ep_idx[a])
            episode = f"{root.name}/episode_{e:06d}"
            if ts is not None:
                t = np.round(ts[a:b].astype(np.float64) * 1e9).astype(np.int64)
            else:
                t = (np.arange(b - a) * (1e9 / (fps or FPS_WITHOUT_INFO))).astype(np.int64)
            ep = EpisodeData(
                episode_id=episode, source=path, timestamps_ns=t, state=data["state"][a:b], action=data["action"][a:b],
                gripper_raw=data["gripper"][a:b] if "gripper" in data else None,
                ee_pos=data["ee_pos"][a:b] if "ee_pos" in data else None, fps=fps,
            )
            for name, images in cams.items():
                blobs = images.slice(a, b - a).to_pylist()
                ep.frames[name] = Frames(timestamps_ns=t, images=blobs, media_type=[_media_type(x) for x in blobs])
            for name, spec in videos.items():  # a video feature: the frame at each row's time, from its MP4
                blobs = video.frames(spec, e, t / 1e9, fps or FPS_WITHOUT_INFO)
                ep.frames[name] = Frames(timestamps_ns=t, images=blobs, media_type=["image/jpeg"] * len(blobs))
            if succ is not None:
                ep.labels["next.success"] = bool(np.asarray(succ[a:b], bool).any())
            if task_idx is not None:
                ep.task = tasks.get(int(task_idx[a]))
            if unchecked:  # once per file, on its first episode
                ep.warnings.append(unchecked)
                unchecked = None
            if videos and a == starts[0]:
                ep.warnings.append(VIDEO_UNCHECKED)
            yield ep

    def inspect(self, path: Path) -> dict[str, Any]:
        info = _info(path)
        feats = info.get("features", {})
        fields = [(k, f"{v.get('dtype')}{v.get('shape', [])}") for k, v in feats.items()]
        files = self.units(path)
        notes = {"codebase_version": info.get("codebase_version"), "episodes": info.get("total_episodes"),
                 "frames": info.get("total_frames"), "fps": info.get("fps"), "data files": len(files)}
        stats = _sample_stats(files[0], feats) if files else []
        if stats:
            notes["ranges"] = f"over the rows of {files[0].relative_to(path).as_posix()}"
        names = {k: n for k, v in feats.items() if isinstance(v, dict) and (n := _element_names(v.get("names")))}
        return {"format": "lerobot", "path": str(path), "fields": fields, "stats": stats, "notes": notes,
                "names": names, "series": _sample_series(files, feats)}


def _element_names(names: Any) -> list[str] | None:
    """A feature's per-element names from info.json: a list of strings, or a dict holding one (``{"motors": [...]}``)."""
    if isinstance(names, dict):
        names = next((v for v in names.values() if isinstance(v, list)), None)
    return [str(x) for x in names] if isinstance(names, list) and all(isinstance(x, str) for x in names) else None


def _sample_series(files: list[Path], feats: dict[str, Any]) -> list[dict[str, Any]]:
    """``field_stats.episode_series`` of at most SERIES_EPISODES episodes spread over the data files (only the numeric
    columns are read)."""
    from carf_data.ingest.sources import field_stats as FS

    picked = [files[int(i)] for i in FS.spread(len(files), FS.SERIES_EPISODES)]
    quota = -(-FS.SERIES_EPISODES // max(len(picked), 1))  # episodes per file (v3: a file holds many)
    out = []
    for data_file in picked:
        try:
            schema = pq.read_schema(data_file)
            numeric = [f.name for f in schema if feats.get(f.name, {}).get("dtype") not in ("image", "video", "string")
                       and (pa.types.is_integer(f.type) or pa.types.is_floating(f.type) or pa.types.is_boolean(f.type)
                            or pa.types.is_list(f.type) or pa.types.is_fixed_size_list(f.type))]
            if "episode_index" not in numeric or "frame_index" not in numeric:
                continue
            table = pq.read_table(data_file, columns=numeric)
        except (pa.ArrowException, OSError) as e:
            raise CarfError(f"not a readable Parquet file ({e})", path=str(data_file)) from None
        ep = table["episode_index"].to_numpy()
        order = np.lexsort((table["frame_index"].to_numpy(), ep))
        ep = ep[order]
        cols = {}
        for name in numeric:
            if name not in ("index", "episode_index", "frame_index", "task_index"):
                try:
                    cols[name] = _matrix(table[name], name, str(data_file))[order]
                except CarfError:
                    continue  # a column whose length varies: no series
        starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
        ends = np.r_[starts[1:], len(ep)]
        for i in FS.spread(len(starts), quota):
            a, b = int(starts[i]), int(ends[i])
            at = FS.spread(b - a, FS.SERIES_STEPS)
            out.append(FS.episode_series(f"episode_{int(ep[a]):06d}", at, {k: v[a + at] for k, v in cols.items()}))
    return out[:FS.SERIES_EPISODES]


def _sample_stats(data_file: Path, feats: dict[str, Any]) -> list[dict[str, Any]]:
    """min .. max (and lengths) of the numeric features over at most 256 rows of one data file."""
    from carf_data.ingest.sources import field_stats as FS

    try:
        table = pq.read_table(data_file)
    except (pa.ArrowException, OSError) as e:
        raise CarfError(f"not a readable Parquet file ({e})", path=str(data_file)) from None
    rows = np.unique(np.linspace(0, table.num_rows - 1, min(256, table.num_rows)).round().astype(np.int64))
    out = []
    for name in table.column_names:
        kind = feats.get(name, {}).get("dtype")
        if kind in ("image", "video", "string") or name in ("index", "episode_index", "frame_index", "task_index"):
            continue
        col = table[name].take(pa.array(rows))
        if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type)
                or pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type)):
            continue
        values = col.to_pylist()
        stat = FS.field_stat(name, f"{kind}{feats.get(name, {}).get('shape', [])}", values)
        stat.pop("values", None)
        out.append(stat)
    return out


SOURCE = LeRobotSource()
