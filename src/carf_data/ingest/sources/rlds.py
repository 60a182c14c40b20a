"""RLDS datasets in a TFDS builder folder (Open X-Embodiment, DROID), read without TensorFlow.

::

    droid/1.0.0/                               the builder folder (the SRC, or a folder above it)
      dataset_info.json                        name, version, splits and the episodes in each shard
      features.json                            every feature's class, dtype and shape
      droid-train.tfrecord-00000-of-02048      TFRecord shards: one record = one episode

A record is a ``tf.train.Example`` holding the episode's features flattened: ``steps/observation/state`` (every
step's values one after another), ``steps/observation/<camera>`` (one JPEG/PNG per step), ``steps/action``,
``steps/language_instruction`` (one text per step), ``steps/reward``, ``steps/is_first`` ..., and
``episode_metadata/...`` (one value per episode). The shapes come from ``features.json``; TFDS stores float64
tensors as float32 values. The framing, its CRC-32C and the Example messages are ``rlds_records``.

The mapping names step features by their path with the usual selectors: ``state = "steps/observation/state"``,
``action = "steps/action"``, ``gripper = "steps/observation/state[7]"``; a camera is an Image feature
(``[cameras] wrist = "steps/observation/wrist_image"``, bytes kept as they are) or a uint8 (H, W, 3) tensor
(encoded to JPEG). The task is the episode's first ``steps/language_instruction`` (else ``[source] task``).
No timestamps: step i is at i / fps, ``[source] fps`` (required; DROID records at 15 Hz).

Success, as ``[labels] success`` says:

- ``"path"``: ``episode_metadata/file_path`` against ``success_pattern`` / ``failure_pattern`` (DROID keeps its
  failed episodes under ``.../failure/...``); without that feature, the shard's own path;
- ``"metadata"``: the flag ``episode_metadata/<metadata_key>`` (``metadata_key = "is_episode_successful"``,
  or the whole feature path);
- ``"reward"``: the last step's ``steps/reward`` > 0.

Each shard is one unit (hashed and written as one part). TFDS shuffles episodes into shards, so the shard and
the position in it mean nothing: an episode's id is "<dataset name>/episode_<12 hex digits>", a hash of its
``episode_metadata/file_path`` when it has one, else of its record's features in key order (protobuf writes a
map in any order); it does not change when the same episodes are written into other shards. A shard holding fewer records than ``dataset_info.json``'s
``shardLengths`` says is truncated (an error, as a CRC that does not match is). ``crc32c`` comes with the
``formats`` extra; protobuf is a main dependency.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import JPEG_QUALITY, EpisodeData, Frames, Unit
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources import rlds_records as R

FEATURES = "features.json"
INFO = "dataset_info.json"
STEPS = "steps/"
META = "episode_metadata/"
FILE_PATH = "episode_metadata/file_path"  # the `path` rule reads it (DROID: .../success/... or .../failure/...)
LANGUAGE = "steps/language_instruction"
REWARD = "steps/reward"
SHARD = re.compile(r"^(?P<name>.+)-(?P<split>[^-]+)\.tfrecord-(?P<index>\d{5})-of-(?P<count>\d{5})$")
INSPECT_EPISODES = 16  # `carf inspect` reads at most this many episodes (of the first shards)


@dataclass(frozen=True)
class Feature:
    """One leaf of features.json: its flattened path, kind ("tensor", "image", "text"), dtype and shape."""

    path: str
    kind: str
    dtype: str
    shape: tuple[int, ...]
    encoding: str = "none"  # tensor: none | bytes | zlib; image: jpeg | png

    @property
    def per_step(self) -> bool:
        return self.path.startswith(STEPS)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def describe(self) -> str:
        shape = list(self.shape) if self.shape else ""
        if self.kind == "image":
            what = f"image {self.encoding} {self.dtype}{shape}"
        elif self.kind == "text":
            what = "text"
        else:
            what = f"{self.dtype}{shape}" + (f" ({self.encoding})" if self.encoding != "none" else "")
        return what + (" per step" if self.per_step else " per episode")


def _walk(node: Any, prefix: str, out: dict[str, Feature], path: str) -> None:
    if not isinstance(node, dict):
        raise CarfError(f"features.json: {prefix or 'the root'} is not a feature", path=path)
    def table(key: str) -> dict[str, Any]:
        v = node[key]
        if not isinstance(v, dict):
            raise CarfError(f"features.json: {prefix or 'the root'}'s {key} is a {type(v).__name__}, not an object",
                            path=path, hint="restore the builder's features.json")
        return v

    if "featuresDict" in node:
        children = table("featuresDict").get("features") or {}
        if not isinstance(children, dict):
            raise CarfError(f"features.json: {prefix or 'the root'} lists no features", path=path)
        for name, child in children.items():
            _walk(child, f"{prefix}/{name}" if prefix else name, out, path)
    elif "sequence" in node:
        _walk(table("sequence").get("feature"), prefix, out, path)
    elif "tensor" in node or "image" in node:
        kind = "tensor" if "tensor" in node else "image"
        t = table(kind)
        try:
            shape = tuple(int(d) for d in (t.get("shape") or {}).get("dimensions", []))
        except (TypeError, ValueError, AttributeError):
            raise CarfError(f"features.json: {prefix} has shape {t.get('shape')!r}", path=path) from None
        enc = str(t.get("encoding", "none")) if kind == "tensor" else str(t.get("encodingFormat") or "png")
        out[prefix] = Feature(prefix, kind, str(t.get("dtype", "?")), shape, enc)
    elif "text" in node:
        out[prefix] = Feature(prefix, "text", "string", ())
    else:
        cls = node.get("pythonClassName", "?")
        out[prefix] = Feature(prefix, "other", str(cls).rsplit(".", 1)[-1], ())


def builder_dir(path: Path) -> Path | None:
    """The TFDS builder folder of a folder or shard, or None."""
    d = path if path.is_dir() else path.parent
    if (d / FEATURES).is_file() and (d / INFO).is_file() and (path.is_dir() or SHARD.match(path.name)):
        return d
    return None


def shards(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and SHARD.match(p.name))


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CarfError(f"{path.name} is not valid JSON ({e})", path=str(path), hint="restore the builder's file") from None


class Builder:
    """A builder folder's features.json and dataset_info.json, read once."""

    def __init__(self, folder: Path):
        self.folder = folder
        feats = _json(folder / FEATURES)
        self.features: dict[str, Feature] = {}
        _walk(feats, "", self.features, str(folder / FEATURES))
        info = _json(folder / INFO)
        if not isinstance(info, dict):
            raise CarfError(f"{INFO} is not a JSON object", path=str(folder / INFO))
        self.info = info
        self.name = str(info.get("name") or folder.parent.name)
        self.version = str(info.get("version", "?"))
        self.lengths: dict[str, list[int]] = {}
        splits = info.get("splits") or []
        for split in splits if isinstance(splits, list) else []:
            try:
                self.lengths[str(split["name"])] = [int(x) for x in split.get("shardLengths", [])]
            except (KeyError, TypeError, ValueError, AttributeError):
                raise CarfError(f"{INFO}: a split that is not {{\"name\", \"shardLengths\": [...]}} ({split!r:.80})",
                                path=str(folder / INFO), hint="restore the builder's dataset_info.json") from None

    def expected(self, shard: Path) -> int | None:
        """The records ``shard`` holds, as dataset_info.json's shardLengths say (None when it does not say)."""
        m = SHARD.match(shard.name)
        if m is None:
            return None
        lengths = self.lengths.get(m["split"], [])
        i = int(m["index"])
        return lengths[i] if i < len(lengths) and len(lengths) == int(m["count"]) else None


class Episode:
    """One decoded record: its features, the number of steps, and accessors that check them against features.json."""

    def __init__(self, builder: Builder, data: bytes, *, path: str, record: int):
        self.builder, self.path, self.record = builder, path, record
        self.raw, self.digest = R.parse_canonical(data, path=path, record=record)
        self.n = self._steps()

    def _steps(self) -> int:
        for name in ("steps/is_first", "steps/is_last"):
            if name in self.raw:
                return len(self.raw[name][1])
        for f in self.builder.features.values():
            if f.per_step and f.path in self.raw and f.kind == "tensor" and f.encoding == "none" and -1 not in f.shape:
                return len(self.raw[f.path][1]) // max(f.size, 1)
        for f in self.builder.features.values():
            if f.per_step and f.path in self.raw:
                return len(self.raw[f.path][1])
        return 0

    @property
    def id_source(self) -> str:
        fp = self.text(FILE_PATH)
        return f"file_path:{fp[0]}" if fp else f"record:{self.digest}"

    def feature(self, name: str, *, spec: str) -> Feature:
        f = self.builder.features.get(name)
        if f is None:
            raise CarfError(f"feature {name!r} (from {spec!r}) is not in features.json", path=self.path)
        return f

    def tensor(self, name: str, *, spec: str, episode: str) -> np.ndarray:
        """A numeric feature as (n, size) float64 (per step) or (1, size) (per episode)."""
        f = self.feature(name, spec=spec)
        if f.kind != "tensor":
            raise CarfError(f"feature {name!r} (from {spec!r}) is {f.describe()}, not a numeric tensor", path=self.path,
                            episode=episode, hint="map numeric tensors in [fields]; images go under [cameras]")
        if f.encoding != "none" or -1 in f.shape:
            raise CarfError(f"feature {name!r} is {f.describe()}: carf reads fixed-shape tensors stored as values",
                            path=self.path, episode=episode, hint="leave it out of the mapping")
        kind, values = self.raw.get(name, ("none", []))
        rows = self.n if f.per_step else 1
        if kind not in ("float", "int64") or len(values) != rows * f.size:
            raise CarfError(f"feature {name!r} holds {len(values)} {kind} values in record {self.record}; "
                            f"{f.describe()} over {rows} step(s) needs {rows * f.size}", path=self.path,
                            episode=episode, hint="the shard does not match its features.json")
        return np.asarray(values, np.float64).reshape(rows, f.size)

    def blobs(self, name: str, *, spec: str, episode: str) -> list[bytes]:
        f = self.feature(name, spec=spec)
        kind, values = self.raw.get(name, ("none", []))
        rows = self.n if f.per_step else 1
        if kind != "bytes" or len(values) != rows:
            raise CarfError(f"feature {name!r} holds {len(values)} {kind} value(s) in record {self.record}; "
                            f"{f.describe()} needs {rows}", path=self.path, episode=episode,
                            hint="the shard does not match its features.json")
        return list(values)

    def text(self, name: str) -> list[str] | None:
        kind, values = self.raw.get(name, ("none", None))
        if kind != "bytes" or not values:
            return None
        return [bytes(v).decode("utf-8", "replace") for v in values]


def _jpeg(px: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(px.astype(np.uint8)).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def _media_type(data: bytes) -> str:
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


def _flag(ep: Episode, key: str, cfg: Any) -> tuple[bool | None, str | None]:
    """(success, hint) from the flag feature ``episode_metadata/<key>`` (the ``metadata`` label source)."""
    from carf_data.ingest.labels_source import parse_label

    name = key if key.startswith(META) else META + key
    if name not in ep.raw:
        have = sorted(k for k in ep.raw if k.startswith(META))
        return None, (f"no feature {name!r} in the episode ({', '.join(have) or 'no episode_metadata'}): set [labels] "
                      "metadata_key to its outcome flag, or use success = [\"path\"] or [\"reward\"]")
    kind, values = ep.raw[name]
    if len(values) != 1:
        return None, f"{name} holds {len(values)} values, not one"
    v = values[0]
    v = bytes(v).decode("utf-8", "replace") if kind == "bytes" else (int(v) if kind == "int64" else float(v))
    return parse_label(v, path=ep.path, where=f"record {ep.record}", cfg=cfg, key=name), None


class RldsSource:
    name = "rlds"

    def detect(self, path: Path) -> bool:
        return builder_dir(path) is not None

    def units(self, root: Path) -> list[Path]:
        if builder_dir(root) is not None:
            return shards(root) if root.is_dir() else [root]
        out = []
        for feats in sorted(root.rglob(FEATURES)):
            if (feats.parent / INFO).is_file():
                out.extend(shards(feats.parent))
        return out

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        path = str(unit.path)
        fps = mapping.source.fps
        if fps is None:
            raise CarfError("an RLDS dataset has no timestamps: set [source] fps (its control rate)", path=path,
                            hint="e.g. fps = 15 for DROID")
        folder = builder_dir(unit.path)
        if folder is None:
            raise CarfError(f"not a shard of a TFDS builder folder (it needs {FEATURES} and {INFO} beside it)",
                            path=path)
        builder = Builder(folder)
        expected = builder.expected(unit.path)
        count = 0
        seen: set[str] = set()
        episodes = []  # the whole shard is checked (CRCs, record count) before any episode is handed on
        for _at, data in R.records(unit.path):
            ep = Episode(builder, data, path=path, record=count)
            episodes.append(self._episode(ep, builder, unit, mapping, float(fps), seen))
            count += 1
        if expected is not None and count != expected:
            raise CarfError(f"the shard holds {count} episode(s), {INFO} says {expected}: it is truncated or was "
                            "replaced", path=path, hint="restore the shard; pass --skip-bad to go on without it")
        yield from episodes

    def _episode(self, ep: Episode, builder: Builder, unit: Unit, mapping: Any, fps: float,
                 seen: set[str]) -> EpisodeData:
        from carf_data.ingest.labels_source import from_path

        path = str(unit.path)
        episode = f"{builder.name}/episode_{hashlib.sha256(ep.id_source.encode()).hexdigest()[:12]}"
        if episode in seen:  # two records with one file_path: tell them apart by their bytes
            episode = f"{episode}_{ep.digest[:8]}"
        seen.add(episode)
        if ep.n == 0:
            raise CarfError(f"record {ep.record} holds no steps", path=path, episode=episode,
                            hint="drop the episode from the dataset")
        step_keys = [k for k, f in builder.features.items() if f.per_step]
        fm = mapping.fields
        dims: dict[str, int] = {}

        def column(specs: tuple[str, ...], col: str) -> np.ndarray:
            parts = []
            for spec in specs:
                split = F.split_topic(spec, step_keys)
                if split is None:
                    raise CarfError(f"feature {F.guess_topic(spec)!r} (from {spec!r}) is not a step feature; step "
                                    f"features: {', '.join(step_keys)}", path=path, episode=episode,
                                    hint="fix the mapping (see `carf inspect FOLDER`)")
                key, rest = split
                arr = ep.tensor(key, spec=spec, episode=episode)
                part = F.select_columns(arr, F.parse_indices(rest, spec), spec=spec, path=path, episode=episode)
                if col in ("state", "action"):
                    dims[spec] = F.require_values(part, spec=spec, col=col, path=path, episode=episode).shape[1]
                parts.append(part)
            return np.concatenate(parts, axis=1) if parts else np.zeros((ep.n, 0))

        t = (np.arange(ep.n) * (1e9 / fps)).astype(np.int64)
        out = EpisodeData(episode_id=episode, source=path, timestamps_ns=t, state=column(fm.state, "state"),
                          action=column(fm.action, "action"), fps=fps, field_dims=dims)
        if fm.gripper:
            out.gripper_raw = F.gripper_values(column((fm.gripper,), "gripper"), spec=fm.gripper, path=path,
                                               episode=episode, hint='select one dimension, e.g. "steps/action[-1]"')
        if fm.ee_pos:
            out.ee_pos = column(fm.ee_pos, "ee_pos")
        for cam, spec in mapping.cameras.items():
            f = ep.feature(spec, spec=spec)
            if f.kind == "image" and f.per_step:
                images = ep.blobs(spec, spec=spec, episode=episode)
                out.frames[cam] = Frames(t, images, [_media_type(b) for b in images])
            elif f.kind == "tensor" and f.per_step and f.dtype == "uint8" and len(f.shape) == 3:
                px = np.asarray(ep.raw.get(spec, ("none", []))[1], np.uint8)
                if px.size != ep.n * f.size:
                    raise CarfError(f"camera {cam}: {spec!r} holds {px.size} values, {ep.n} steps of {list(f.shape)} "
                                    f"need {ep.n * f.size}", path=path, episode=episode)
                out.frames[cam] = Frames(t, [_jpeg(p) for p in px.reshape(ep.n, *f.shape)], "image/jpeg")
            else:
                raise CarfError(f"camera {cam}: {spec!r} is {f.describe()}, not an image per step", path=path,
                                episode=episode, hint="map an Image feature of steps/observation under [cameras]")
        instructions = ep.text(LANGUAGE)
        out.task = next((s for s in instructions if s.strip()), None) if instructions else None
        cfg = mapping.labels
        fp = ep.text(FILE_PATH)
        if fp:
            label = from_path(fp[0], cfg)
            if label is not None:
                out.labels["path"] = label
        if "metadata" in cfg.success:
            flag, hint = _flag(ep, cfg.metadata_key, cfg)
            if flag is not None:
                out.labels["metadata"] = flag
            out.label_hint = hint
        if REWARD in ep.raw and REWARD in builder.features:
            reward = ep.tensor(REWARD, spec=REWARD, episode=episode)
            out.labels["reward"] = bool(reward[-1, 0] > 0)
        return out

    def inspect(self, path: Path) -> dict[str, Any]:
        """Every feature of features.json (kind, dtype, shape), ranges of the numeric step features over the
        first episodes, and what the dataset says about outcomes."""
        from carf_data.ingest.labels_source import from_path
        from carf_data.ingest.mapping import LabelsSection
        from carf_data.ingest.sources import field_stats as FS

        folder = builder_dir(path)
        if folder is None:
            raise CarfError(f"not a TFDS builder folder (it needs {FEATURES}, {INFO} and tfrecord shards)", path=str(path))
        builder = Builder(folder)
        files = shards(folder) if path.is_dir() else [path]
        sample: list[Episode] = []
        for shard in files:
            for _at, data in R.records(shard):
                sample.append(Episode(builder, data, path=str(shard), record=len(sample)))
                if len(sample) >= INSPECT_EPISODES:
                    break
            if len(sample) >= INSPECT_EPISODES:
                break
        fields = [(k, f.describe()) for k, f in builder.features.items()]
        stats = []
        at = [FS.spread(ep.n, FS.SERIES_STEPS) for ep in sample[:FS.SERIES_EPISODES]]
        columns: list[dict[str, np.ndarray]] = [{} for _ in at]  # per sampled episode: feature -> its series
        for k, f in builder.features.items():
            if f.kind != "tensor" or f.encoding != "none" or -1 in f.shape or f.size > FS.MAX_ELEMENTS:
                continue
            tensors = [ep.tensor(k, spec=k, episode="") if k in ep.raw else None for ep in sample]
            rows = [r for t in tensors if t is not None for r in t]
            if not rows:
                continue
            for t, a, cols in zip(tensors, at, columns, strict=False):
                if f.per_step and t is not None:
                    cols[k] = t[a, 0] if not f.shape else t[a]
            pick = FS.spread(len(rows), 256)
            values = [float(rows[i][0]) if not f.shape else rows[i] for i in pick]
            stat = FS.field_stat(k, f.describe(), values)
            stat.pop("values", None)
            stats.append(stat)
        lengths = [ep.n for ep in sample]
        total = {s: sum(v) for s, v in builder.lengths.items()}
        notes: dict[str, Any] = {
            "layout": "TFDS builder folder (RLDS): one episode per record of the tfrecord shards",
            "dataset": f"{builder.name} {builder.version}",
            "episodes": ", ".join(f"{s} {n}" for s, n in total.items()) or "?",
            "shards": len(shards(folder)),
            "steps per episode": f"{min(lengths)} .. {max(lengths)} (first {len(sample)} episodes)" if lengths else "?",
            "timestamps": "none: set [source] fps",
        }
        cfg = LabelsSection()
        paths = [fp[0] for ep in sample if (fp := ep.text(FILE_PATH))]
        if paths:
            got = [from_path(p, cfg) for p in paths]
            notes["outcome"] = (f"{FILE_PATH}: {got.count(True)} success/, {got.count(False)} failure/, "
                                f"{got.count(None)} neither (first {len(sample)} episodes)")
        instructions = sorted({t for ep in sample if (ts := ep.text(LANGUAGE)) for t in ts[:1]})
        if instructions:
            notes["language_instruction"] = "; ".join(repr(t) for t in instructions[:4]) + (
                f" and {len(instructions) - 4} more" if len(instructions) > 4 else "")
        notes["integrity"] = "every record carries CRC-32C of its length and bytes (checked)"
        series = [FS.episode_series(f"record {ep.record}", a, cols) for ep, a, cols in zip(sample, at, columns,
                                                                                          strict=False)]
        return {"format": "rlds", "path": str(path), "fields": fields, "stats": stats, "notes": notes, "series": series}


SOURCE = RldsSource()
