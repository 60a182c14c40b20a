"""`carf inspect FILE.mcap`: what a mapping needs to know about a file, without decoding all of it.

Per topic: schema, encoding, message count, rate (Hz) and duration, from the log times of *every*
message; per field of a sample of messages: type, min / max, array length (flagged when it varies).

Cost stays small on big files:
- the times come from the MessageIndex records after each chunk (16 bytes per message, read as one
  numpy buffer per chunk: no chunk is decompressed for them); an unindexed file is scanned once,
  records only, nothing decoded;
- values come from at most ``MAX_CHUNKS`` chunks spread over the file (the ones holding non-image
  topics), and in them from at most ``SAMPLE`` messages per topic, evenly strided; an image topic
  has one message decoded, for its field list.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from carf_data.errors import CarfError
from carf_data.sources import field_stats as FS
from carf_data.sources import fields as F

SAMPLE = 64  # messages decoded per topic
MAX_CHUNKS = 16  # chunks decompressed for the sample


def _is_image(schema: str) -> bool:
    return schema.endswith("Image") or "CompressedImage" in schema or schema.endswith("CompressedVideo")


def _index_times(file: Any) -> dict[int, list[np.ndarray]] | None:
    """Log times per channel id from the MessageIndex records, or None when the file has none."""
    summary = file.summary
    if not summary.chunk_indexes or any(not ci.message_index_offsets for ci in summary.chunk_indexes):
        return None
    out: dict[int, list[np.ndarray]] = {}
    f = file._f
    for ci in summary.chunk_indexes:
        start = ci.chunk_start_offset + ci.chunk_length
        f.seek(start)
        buf = f.read(ci.message_index_length)
        for channel_id, offset in ci.message_index_offsets.items():
            pos = offset - start  # opcode (1), record length (8), channel id (2), entries length (4), entries
            if pos < 0 or pos + 15 > len(buf):
                return None
            n = int.from_bytes(buf[pos + 11:pos + 15], "little")
            entries = np.frombuffer(buf, "<u8", count=n // 8, offset=pos + 15).reshape(-1, 2)
            out.setdefault(channel_id, []).append(entries[:, 0].astype(np.int64))
    return out


def _scan_times(file: Any) -> dict[int, list[np.ndarray]]:
    times: dict[int, list[int]] = {}
    for _s, channel, message in file.reader.iter_messages(log_time_order=False):
        times.setdefault(channel.id, []).append(message.log_time)
    return {c: [np.asarray(t, np.int64)] for c, t in times.items()}


def _sample_records(file: Any, wanted: set[int]):
    """(channel, message) records of up to MAX_CHUNKS chunks spread over the file, or of the whole file
    when it has no chunk index."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    summary = file.summary
    chunks = [ci for ci in summary.chunk_indexes
              if not ci.message_index_offsets or wanted & set(ci.message_index_offsets)]
    if not summary.chunk_indexes:
        for _s, channel, message in file.reader.iter_messages(log_time_order=False):
            yield channel, message
        return
    pick = np.unique(np.linspace(0, len(chunks) - 1, min(MAX_CHUNKS, len(chunks))).round().astype(int)) \
        if chunks else []
    for i in pick:
        ci = chunks[int(i)]
        file._f.seek(ci.chunk_start_offset + 1 + 8)
        chunk = Chunk.read(ReadDataStream(file._f))
        for record in breakup_chunk(chunk):
            if isinstance(record, Message) and record.channel_id in summary.channels:
                yield summary.channels[record.channel_id], record


def inspect_file(path: Path) -> dict[str, Any]:
    """Topics with counts, rates, durations, field paths and value ranges; metadata records and their keys."""
    from carf_data.sources.mcap import _File, _read_errors

    try:
        file = _File(path)
    except _read_errors() as e:
        raise CarfError(f"not a readable MCAP file ({type(e).__name__}: {e})", path=str(path)) from None
    try:
        try:
            return _inspect_open(file, path)
        except CarfError:
            raise
        except Exception as e:  # noqa: BLE001 - the boundary of untrusted bytes (as in ingest.read_unit)
            raise CarfError(f"not a readable MCAP file ({type(e).__name__}: {e})", path=str(path),
                            hint="the file is probably corrupt") from None
    finally:
        file.close()


def _inspect_open(file: Any, path: Path) -> dict[str, Any]:
    summary = file.summary
    per_channel = _index_times(file)
    if per_channel is None:
        per_channel = _scan_times(file)
    times = {cid: np.sort(np.concatenate(parts)) for cid, parts in per_channel.items()}
    schema_of = {t: file.schema_name(t) for t in file.topics}
    images = {file.topics[t].id for t in file.topics if _is_image(schema_of[t])}

    # Per channel: how many messages the picked chunks hold, so the stride spreads SAMPLE over them.
    decoded: dict[int, list[tuple[int, Any]]] = {}
    errors: dict[int, str] = {}
    seen: dict[int, int] = {}
    stride: dict[int, int] = {}
    wanted = {c.id for c in summary.channels.values() if c.id not in images}
    in_sample: dict[int, int] = {}
    records = list(_sample_records(file, wanted | images))
    for channel, _m in records:
        in_sample[channel.id] = in_sample.get(channel.id, 0) + 1
    for cid, n in in_sample.items():
        stride[cid] = max(1, -(-n // SAMPLE))
    for channel, message in records:
        cid = channel.id
        k = seen.get(cid, 0)
        seen[cid] = k + 1
        limit = 1 if cid in images else SAMPLE
        if cid in errors or k % stride[cid] or len(decoded.get(cid, ())) >= limit:
            continue
        try:
            msg = file.decoder(cid)(message.data)
        except CarfError as e:
            errors[cid] = str(e)
            continue
        decoded.setdefault(cid, []).append((message.log_time, msg))

    topics = []
    for t in sorted(file.topics):
        ch = file.topics[t]
        tt = times.get(ch.id, np.zeros(0, np.int64))
        samples = decoded.get(ch.id, [])
        entry: dict[str, Any] = {"topic": t, "schema": schema_of[t], "encoding": ch.message_encoding,
                                 "messages": int(len(tt)) if len(tt) or file.count(t) is None else file.count(t),
                                 "rate_hz": F.rate_hz(tt), "duration_s": float((tt[-1] - tt[0]) / 1e9) if len(tt) else None,
                                 "sampled": len(samples), "image": ch.id in images, "fields": [], "stats": [],
                                 "note": errors.get(ch.id)}
        if samples:
            first = samples[0][1]
            entry["fields"] = [(f"{t}.{p}" if p else t, d) for p, d in F.field_paths(first)]
            if ch.id not in images:
                entry["sample_times"] = [int(ts) for ts, _ in samples]
                entry["stats"] = _stats(t, first, [m for _, m in samples])
        elif entry["note"] is None:
            entry["note"] = "no messages"
        topics.append(entry)
    meta = {}
    for rec in file.reader.iter_metadata():
        meta.setdefault(rec.name, dict(rec.metadata))
    return {"format": "mcap", "path": str(path), "topics": topics, "metadata": meta}


def _stats(topic: str, first: Any, msgs: list[Any]) -> list[dict[str, Any]]:
    out = []
    for p, kind in F.field_paths(first):
        if not p or kind in ("string",) or kind.startswith("bytes"):
            continue
        try:
            get = F.make_getter(F.parse_path(p))
        except CarfError:
            continue
        values = []
        for m in msgs:
            try:
                values.append(get(m))
            except (AttributeError, KeyError, IndexError, TypeError):
                continue
        stat = FS.field_stat(f"{topic}.{p}", kind, values)
        if "min" in stat or "len" in stat:
            out.append(stat)
    return out
