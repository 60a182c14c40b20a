"""MCAP recordings, one episode per file: ROS 2 (CDR), JSON and protobuf channels.

The messages of the mapped topics are read out of the file's chunks (``mcap_chunks``), kept encoded per topic,
then decoded a topic at a time: ROS 2 topics by ``cdr_fast`` (only the mapped fields, every message at once with
numpy), everything else, and what ``cdr_fast`` hands back, message by message with the libraries' decoder
factories (``mcap_ros2``, ``mcap_protobuf``, and a JSON one here), each mapped field gathered into a list and
stacked into a numpy array in one call. Then every field is aligned to the clock topic (``fields.align_asof``).
Message times are ``log_time`` by default (``[clock] time = "publish_time"`` to change)."""

from __future__ import annotations

import base64
import io
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError, MappingMismatch
from carf_data.ingest import labels_source
from carf_data.ingest.labels_source import parse_label
from carf_data.ingest.sources import (
    JPEG_QUALITY,
    EpisodeData,
    Frames,
    Unit,
    cdr_fast,
    episode_stem,
    mcap_check,
    mcap_chunks,
)
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources.mcap_file import McapFile, corrupt

SUFFIXES = (".mcap",)


def _resolve(spec: str, file: McapFile, episode: str) -> tuple[str, tuple[F.Segment, ...]]:
    split = F.split_topic(spec, list(file.topics))
    if split is None:
        raise MappingMismatch(
            f"mapped topic {F.guess_topic(spec)} (from {spec!r}) is not in the file; topics: {file.topic_list()}",
            path=str(file.path), episode=episode, hint="fix the mapping (see `carf inspect FILE`)",
        )
    topic, rest = split
    return topic, F.parse_path(rest, spec)


def _media_type(fmt: str) -> str:
    f = fmt.lower()
    if "jpeg" in f or "jpg" in f:
        return "image/jpeg"
    if "png" in f:
        return "image/png"
    return f"image/{f or 'jpeg'}"


_RAW_CHANNELS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True), "mono8": (1, False),
                 "8uc1": (1, False), "8uc3": (3, False)}


def encode_raw_image(msg: Any, *, path: str, topic: str) -> bytes:
    """A raw image message (sensor_msgs/msg/Image or foxglove RawImage) encoded to JPEG with Pillow."""
    from PIL import Image

    enc = (msg["encoding"] if isinstance(msg, dict) else msg.encoding).lower()
    get = (lambda k: msg[k]) if isinstance(msg, dict) else (lambda k: getattr(msg, k))
    if enc not in _RAW_CHANNELS:
        raise CarfError(f"topic {topic}: raw image encoding {enc!r} is not supported", path=path,
                        hint=f"supported: {', '.join(_RAW_CHANNELS)}")
    c, bgr = _RAW_CHANNELS[enc]
    h, w = int(get("height")), int(get("width"))
    data = get("data")
    if isinstance(data, str):
        data = base64.b64decode(data)
    row = int(get("step")) or w * c
    px = np.frombuffer(bytes(data), np.uint8)[: h * row].reshape(h, row)[:, : w * c].reshape(h, w, c)
    if bgr:
        px = px[..., [2, 1, 0] + ([3] if c == 4 else [])]
    if c == 4:
        px = px[..., :3]
    img = Image.fromarray(px[..., 0] if c == 1 else px)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def _image_reader(schema_name: str, *, path: str, topic: str) -> Callable[[Any], tuple[bytes, str]]:
    """msg -> (encoded bytes, media type) for a camera topic, chosen by its schema name."""
    if "CompressedImage" in schema_name:
        def compressed(msg: Any) -> tuple[bytes, str]:
            data, fmt = (msg["data"], msg.get("format", "jpeg")) if isinstance(msg, dict) else (msg.data, msg.format)
            if isinstance(data, str):  # JSON carries bytes as base64
                data = base64.b64decode(data)
            return bytes(data), _media_type(fmt)
        return compressed
    if schema_name.endswith("Image"):  # sensor_msgs/msg/Image, foxglove.RawImage
        return lambda msg: (encode_raw_image(msg, path=path, topic=topic), "image/jpeg")
    raise CarfError(f"camera topic {topic} has schema {schema_name}, not an image", path=path,
                    hint="map a CompressedImage or Image topic under [cameras]")


def _sort_order(times: list[int]) -> np.ndarray | None:
    """The stable argsort of message times, or None when they are already in order (the usual case)."""
    t = np.asarray(times, np.int64)
    if len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):
        return None
    return np.argsort(t, kind="stable")


def _metadata(reader: Any) -> dict[str, dict[str, str]]:
    """Every metadata record of the file by name (the first of a repeated name)."""
    out: dict[str, dict[str, str]] = {}
    for rec in reader.iter_metadata():
        out.setdefault(rec.name, dict(rec.metadata))
    return out


def _decode_fast(file: McapFile, topic: str, channels: list[int], got: mcap_chunks.Messages, idx: np.ndarray,
                 specs: list[tuple[tuple[F.Segment, ...], str]] | None, values: dict[tuple[str, str], Any],
                 cam_data: list[bytes] | None, cam_media: list[str] | None) -> bool:
    """Decode a topic's messages (``got``'s at ``idx``) at once with ``cdr_fast`` (False: it cannot; decode them
    one by one)."""
    cid = channels[0]
    if channels.count(cid) != len(channels):
        return False
    schema = file.ros2_schema(cid)
    if schema is None:
        return False
    name, text = schema
    targets = [cdr_fast.Target((topic, spec), segs) for segs, spec in specs or []]
    if cam_data is not None:
        if specs or "CompressedImage" not in name:
            return False  # a raw image is encoded to JPEG message by message anyway
        targets += [cdr_fast.Target("data", (F.Segment("data"),), "raw"),
                    cdr_fast.Target("format", (F.Segment("format"),), "raw")]
    try:
        blob, out = cdr_fast.decode_at(name, text, got.buf, got.start[idx], got.stop[idx], targets)
    except cdr_fast.Unsupported:
        return False
    for t in targets:
        if t.kind == "num":
            values[t.key] = out[t.key]
    if cam_data is not None:
        (a, b), (fa, fb) = out["data"], out["format"]
        cam_data.extend(blob[i:j] for i, j in zip(a.tolist(), b.tolist(), strict=True))
        formats = {}
        for i, j in zip(fa.tolist(), fb.tolist(), strict=True):
            fmt = blob[i:j]
            media = formats.get(fmt)
            if media is None:
                media = formats[fmt] = _media_type(fmt.decode())
            cam_media.append(media)
    return True


def _no_copies(got: mcap_chunks.Messages, file: McapFile, *, path: str, episode: str) -> None:
    """A message record stored twice (same channel, times, sequence and bytes) is a copy, not a step: refused,
    naming the first copy in file order."""
    if len(got.channel) < 2:
        return
    # The usual case first: no two messages with the same channel and sequence, or the same times (one sort each).
    for key in ((got.channel.astype(np.uint64) << np.uint64(32)) | got.sequence, got.log_time):
        k = np.sort(key)
        if not (k[1:] == k[:-1]).any():
            return
    keys = np.stack([got.channel.astype(np.uint64), got.log_time, got.publish_time, got.sequence.astype(np.uint64)], 1)
    order = np.lexsort(keys.T[::-1])  # stable: equal keys stay in file order
    same = (keys[order[1:]] == keys[order[:-1]]).all(axis=1)
    copies = []
    k = 0
    while k < len(same):
        if not same[k]:
            k += 1
            continue
        run = [int(order[k])]
        while k < len(same) and same[k]:
            run.append(int(order[k + 1]))
            k += 1
        for n, j in enumerate(run[1:], 1):
            if any(got.data(j) == got.data(i) for i in run[:n]):
                copies.append(j)
    if copies:
        j = min(copies)
        raise CarfError(f"topic {file.topic_of(int(got.channel[j]))}: a message at log time "
                        f"{int(got.log_time[j])} is stored twice", path=path, episode=episode, hint=mcap_check.HINT)


def _decode_each(file: McapFile, topic: str, channels: list[int], datas: list[bytes],
                 specs: list[tuple[tuple[F.Segment, ...], str]] | None, values: dict[tuple[str, str], Any],
                 image_of: Callable[[Any], tuple[bytes, str]] | None, cam_data: list[bytes] | None,
                 cam_media: list[str] | None, *, path: str, episode: str) -> None:
    """Decode a topic's messages one by one with the library's decoder and pick the mapped fields."""
    pairs = None
    for i, (cid, data) in enumerate(zip(channels, datas, strict=True)):
        msg = file.decoder(cid)(data)
        if cam_data is not None:
            img, media = image_of(msg)
            cam_data.append(img)
            cam_media.append(media)
        if specs is None:
            continue
        if pairs is None:  # first message of this topic: check every path, with errors that list fields
            for segs, spec in specs:
                F.check_path(msg, segs, spec=spec, path=path, topic=topic)
            pairs = [(F.make_getter(segs), values[(topic, spec)]) for segs, spec in specs]
        try:
            for get, out in pairs:
                out.append(get(msg))
        except (AttributeError, KeyError, IndexError, TypeError) as e:
            raise CarfError(f"topic {topic}: message {i} lacks a mapped field ({e})", path=path,
                            episode=episode) from None


class McapSource:
    name = "mcap"

    def detect(self, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in SUFFIXES

    def units(self, root: Path) -> list[Path]:
        return sorted(p for p in root.rglob("*") if p.suffix.lower() in SUFFIXES and p.is_file())

    def read(self, unit: Unit, mapping: Any) -> Iterator[EpisodeData]:
        episode = episode_stem(unit.rel)
        with corrupt(unit.path, episode):
            file = McapFile(unit.path)
        try:
            ep = self._read_open(file, unit, mapping, episode)
            with corrupt(unit.path, episode):
                unchecked = mcap_check.unchecked(file._f, file.summary)
            if unchecked:
                ep.warnings.append(unchecked)
        finally:
            file.close()
        yield ep

    def _read_open(self, file: McapFile, unit: Unit, mapping: Any, episode: str) -> EpisodeData:
        path = str(unit.path)
        fm = mapping.fields
        specs: dict[str, tuple[str, ...]] = {"state": fm.state, "action": fm.action}
        if fm.gripper:
            specs["gripper"] = (fm.gripper,)
        if fm.ee_pos:
            specs["ee_pos"] = fm.ee_pos
        resolved = {col: [_resolve(s, file, episode) for s in ss] for col, ss in specs.items()}
        clock = mapping.clock.topic or resolved["state"][0][0]
        if clock not in file.topics:
            raise CarfError(f"clock topic {clock} is not in the file; topics: {file.topic_list()}", path=path,
                            episode=episode, hint="fix [clock] topic in the mapping")
        for cam, topic in mapping.cameras.items():
            if topic not in file.topics:
                raise CarfError(f"camera {cam}: topic {topic} is not in the file; topics: {file.topic_list()}",
                                path=path, episode=episode, hint="fix [cameras] in the mapping")

        # Per topic: the getters of the specs on it (one value list each).
        getters: dict[str, list[tuple[tuple[F.Segment, ...], str]]] = {clock: []}
        for col, rs in resolved.items():
            for (topic, segs), spec in zip(rs, specs[col], strict=True):
                getters.setdefault(topic, []).append((segs, spec))
        uniq = {t: list(dict.fromkeys(gs)) for t, gs in getters.items()}
        values: dict[tuple[str, str], list[Any]] = {(t, spec): [] for t, gs in uniq.items() for _, spec in gs}
        times: dict[str, list[int]] = {t: [] for t in uniq}
        cam_topics = {topic: cam for cam, topic in mapping.cameras.items()}
        cam_times: dict[str, list[int]] = {t: [] for t in cam_topics}
        cam_data: dict[str, list[bytes]] = {t: [] for t in cam_topics}
        cam_media: dict[str, list[str]] = {t: [] for t in cam_topics}
        image_of = {t: _image_reader(file.schema_name(t), path=path, topic=t) for t in cam_topics}
        use_publish = mapping.clock.time == "publish_time"

        with corrupt(unit.path, episode):
            # The one loop over messages: each mapped topic's raw messages and times. File order, not log-time
            # order: the reader's merge heap costs as much as decoding; topics are sorted by time afterwards with
            # one argsort each. Then each topic is decoded at once (cdr_fast), or message by message with the
            # library's decoder where cdr_fast cannot read it.
            wanted = [*uniq, *cam_topics]
            got = file.read_messages(set(wanted))
            _no_copies(got, file, path=path, episode=episode)
            at = got.publish_time if use_publish else got.log_time
            raw: dict[str, np.ndarray] = {}  # each topic's messages (indices into got)
            channel_of: dict[str, list[int]] = {}  # each message's channel
            by_topic: dict[str, list[int]] = {}
            for c in np.unique(got.channel).tolist():
                by_topic.setdefault(file.topic_of(c), []).append(c)
            for topic in wanted:
                cids = by_topic.get(topic, [])
                idx = (np.flatnonzero(got.channel == cids[0]) if len(cids) == 1
                       else np.flatnonzero(np.isin(got.channel, cids)))
                t = at[idx].astype(np.int64)
                if topic in cam_topics:
                    cam_times[topic] = t
                if topic in uniq:
                    times[topic] = t
                raw[topic] = idx
                channel_of[topic] = [cids[0]] * len(idx) if len(cids) == 1 else got.channel[idx].tolist()
            for topic, idx in raw.items():
                if len(idx) and not _decode_fast(file, topic, channel_of[topic], got, idx, uniq.get(topic), values,
                                                 cam_data.get(topic), cam_media.get(topic)):
                    _decode_each(file, topic, channel_of[topic], got.datas(idx), uniq.get(topic), values,
                                 image_of.get(topic), cam_data.get(topic), cam_media.get(topic), path=path,
                                 episode=episode)
            del got, raw
            records = _metadata(file.reader)
            meta = records.get(mapping.labels.metadata_name)

        step_t = np.asarray(times[clock], np.int64)
        if len(step_t) == 0:
            raise CarfError(f"empty episode: clock topic {clock} has no messages", path=path, episode=episode,
                            hint="drop the file or map another clock topic")
        order = {t: o for t, ts in times.items() if (o := _sort_order(ts)) is not None}
        warnings = [f"topic {t}: messages are out of time order in the file ({F.describe_jump(t, times[t], clock=t == clock)}); "
                    "sorted by time" for t in sorted(order)]
        if clock in order:
            step_t = step_t[order[clock]]
        staleness_ns = int(mapping.clock.max_staleness_ms * 1e6)
        index_of: dict[str, np.ndarray] = {}
        dims: dict[str, int] = {}

        def column(col: str) -> np.ndarray:
            if not resolved[col]:  # nothing mapped (action may be left out): zero dimensions
                return np.zeros((len(step_t), 0))
            parts = []
            for (topic, _), spec in zip(resolved[col], specs[col], strict=True):
                if topic not in index_of:
                    tt = np.asarray(times[topic], np.int64)
                    if topic in order:
                        tt = tt[order[topic]]
                    if topic == clock:
                        index_of[topic] = np.arange(len(step_t))
                    elif len(tt) == 0:
                        raise CarfError(f"topic {topic} has no messages (mapped by {spec!r})", path=path,
                                        episode=episode)
                    else:
                        try:
                            index_of[topic] = F.align_asof(step_t, tt, staleness_ns, topic=topic, path=path,
                                                           episode=episode)
                        except CarfError as e:  # a clock that jumped back is the cause, not a slow topic
                            jump = (F.describe_jump(clock, times[clock], clock=True)
                                    or F.describe_jump(topic, times[topic], clock=False))
                            if jump is None:
                                raise
                            raise CarfError(f"{jump}, so {e.message}", path=path, episode=episode,
                                            hint="the recorder's clock was set back during the recording: "
                                                 "re-record it, or drop the file") from None
                got = values[(topic, spec)]  # cdr_fast's (n, d) float64, or the library's values one per message
                arr = got if isinstance(got, np.ndarray) else F.stack_values(got, spec=spec, path=path, episode=episode)
                if col in ("state", "action"):
                    dims[spec] = F.require_values(arr, spec=spec, col=col, path=path, episode=episode).shape[1]
                if topic in order:
                    arr = arr[order[topic]]
                parts.append(arr[index_of[topic]])
            return np.concatenate(parts, axis=1)

        state = column("state")
        action = column("action")
        gripper = None
        if "gripper" in resolved:
            gripper = F.gripper_values(column("gripper"), spec=fm.gripper, path=path, episode=episode,
                                       hint="index one element, e.g. .position[0]")
        ee_pos = column("ee_pos") if "ee_pos" in resolved else None

        frames = {}
        for topic, cam in cam_topics.items():
            ft = np.asarray(cam_times[topic], np.int64)
            media = cam_media[topic]
            o = _sort_order(cam_times[topic])
            if o is not None:
                ft = ft[o]
                cam_data[topic] = [cam_data[topic][i] for i in o]
                media = [media[i] for i in o]
            frames[cam] = Frames(ft, cam_data[topic], media[0] if media and len(set(media)) == 1 else media)

        ep = EpisodeData(episode_id=episode, source=path, timestamps_ns=step_t, state=state, action=action,
                         gripper_raw=gripper, ee_pos=ee_pos, frames=frames, warnings=warnings,
                         field_dims=dims)
        if len(step_t) > 1 and step_t[-1] > step_t[0]:
            ep.fps = float((len(step_t) - 1) / ((step_t[-1] - step_t[0]) / 1e9))
        if resolved["action"]:
            faster = F.clock_faster(clock, resolved["action"][0][0], times)
            if faster:
                ep.warnings.append(faster)
        lab = mapping.labels
        if meta is None or lab.metadata_key not in meta:
            ep.label_hint = labels_source.metadata_hint(records, lab)
        if meta:
            key = f"metadata {lab.metadata_name!r}"
            if lab.metadata_key in meta:
                label = parse_label(meta[lab.metadata_key], path=path, where=key, cfg=lab, key=lab.metadata_key)
                if label is not None:
                    ep.labels["metadata"] = label
            ep.task = meta.get("task") or None
            ep.failure_mode = meta.get("failure_mode") or None
            fs = meta.get("failure_step", "")
            if fs not in ("", None):
                try:
                    ep.failure_step = int(float(fs))
                except ValueError:
                    raise CarfError(f"{key} failure_step = {fs!r} is not an integer", path=path,
                                    episode=episode) from None
        return ep

    def inspect(self, path: Path) -> dict[str, Any]:
        """Topics with counts, rates, durations, field paths and value ranges (see ``mcap_inspect``)."""
        from carf_data.ingest.sources.mcap_inspect import inspect_file

        return inspect_file(path)

SOURCE = McapSource()
