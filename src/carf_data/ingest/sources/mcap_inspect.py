"""`carf inspect FILE.mcap`: what a mapping needs to know about a file, without decoding all of it.

Per topic: schema, encoding, message count, rate (Hz) and duration, from the log times of *every*
message; per field of a sample of messages: type, min / max, array length (flagged when it varies).

Cost stays small on big files:
- the times come from the MessageIndex records after each chunk (16 bytes per message, read as one
  numpy buffer per chunk: no chunk is decompressed for them); an unindexed file is scanned once,
  records only, nothing decoded;
- values come from at most ``SAMPLE`` messages per topic, evenly spread over at most ``MAX_CHUNKS``
  chunks spread over the file (the ones holding non-image topics); the index gives each message's
  offset in its chunk, so only those messages are sliced out of the decompressed chunk and decoded
  (no record of the chunk is parsed in Python otherwise). An image topic has one message decoded,
  for its field list.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import field_stats as FS
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources.mcap_file import McapFile, read_errors

SAMPLE = 64  # messages decoded per topic
MAX_CHUNKS = 16  # chunks decompressed for the sample


def _is_image(schema: str) -> bool:
    return schema.endswith("Image") or "CompressedImage" in schema or schema.endswith("CompressedVideo")


def _message_index(file: Any) -> dict[int, np.ndarray] | None:
    """Per channel id, an (n, 3) int64 array of (log time, offset in the chunk's records, chunk number)
    from the MessageIndex records, or None when the file has none (then it is scanned)."""
    summary = file.summary
    if not summary.chunk_indexes or any(not ci.message_index_offsets for ci in summary.chunk_indexes):
        return None
    parts: dict[int, list[np.ndarray]] = {}
    f = file._f
    for k, ci in enumerate(summary.chunk_indexes):
        start = ci.chunk_start_offset + ci.chunk_length
        f.seek(start)
        buf = f.read(ci.message_index_length)
        for channel_id, offset in ci.message_index_offsets.items():
            pos = offset - start  # opcode (1), record length (8), channel id (2), entries length (4), entries
            if pos < 0 or pos + 15 > len(buf):
                return None
            n = int.from_bytes(buf[pos + 11:pos + 15], "little")
            if pos + 15 + n > len(buf):
                return None
            entries = np.frombuffer(buf, "<u8", count=n // 8, offset=pos + 15).reshape(-1, 2).astype(np.int64)
            parts.setdefault(channel_id, []).append(np.column_stack([entries, np.full(len(entries), k)]))
    out = {}
    for cid, ps in parts.items():
        a = np.concatenate(ps)
        out[cid] = a[np.argsort(a[:, 0], kind="stable")]
    return out


def _chunk_records(file: Any, k: int) -> bytes:
    """The uncompressed records of chunk number ``k``."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    ci = file.summary.chunk_indexes[k]
    file._f.seek(ci.chunk_start_offset + 1 + 8)
    chunk = Chunk.read(ReadDataStream(file._f))
    if chunk.compression == "zstd":
        import zstandard

        buf = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        buf = lz4.frame.decompress(chunk.data)
    else:
        buf = bytes(chunk.data)
    if chunk.uncompressed_crc and zlib.crc32(buf) != chunk.uncompressed_crc:  # what the reader checks in ingest
        raise CarfError(f"chunk {k} fails its CRC check", path=str(file.path), hint="the file is corrupt")
    return buf


def _sample_indexed(file: Any, index: dict[int, np.ndarray], images: set[int]) -> dict[int, list[tuple[int, bytes]]]:
    """(log time, message data) of up to SAMPLE messages per channel (one for an image channel), evenly
    spread over at most MAX_CHUNKS chunks spread over the file; only those messages are sliced out."""
    data_chunks = sorted({int(c) for cid, a in index.items() if cid not in images for c in np.unique(a[:, 2])})
    picked = {data_chunks[int(i)] for i in
              np.unique(np.linspace(0, len(data_chunks) - 1, min(MAX_CHUNKS, len(data_chunks))).round())} \
        if data_chunks else set()
    wanted: dict[int, list[tuple[int, int, int]]] = {}  # chunk -> (channel, time, offset)
    for cid, a in index.items():
        if cid in images:
            rows = a[:1]
        else:
            cand = a[np.isin(a[:, 2], list(picked))]
            rows = cand[np.unique(np.linspace(0, len(cand) - 1, min(SAMPLE, len(cand))).round().astype(int))] \
                if len(cand) else cand
        for t, off, k in rows:
            wanted.setdefault(int(k), []).append((cid, int(t), int(off)))
    out: dict[int, list[tuple[int, bytes]]] = {}
    for k in sorted(wanted):
        buf = _chunk_records(file, k)
        for cid, t, off in wanted[k]:
            # Message record: opcode (1), length (8), channel id (2), sequence (4), log time (8), publish time (8), data.
            length = int.from_bytes(buf[off + 1:off + 9], "little")
            out.setdefault(cid, []).append((t, buf[off + 9 + 22:off + 9 + length]))
    for v in out.values():
        v.sort(key=lambda r: r[0])
    return out


def _scan(file: Any, images: set[int]) -> tuple[dict[int, np.ndarray], dict[int, list[tuple[int, bytes]]]]:
    """An unindexed file: every record read once (nothing decoded); every stride-th message kept."""
    times: dict[int, list[int]] = {}
    kept: dict[int, list[tuple[int, bytes]]] = {}
    counts = file.summary.statistics.channel_message_counts if file.summary.statistics else {}
    for _s, channel, message in file.reader.iter_messages(log_time_order=False):
        cid = channel.id
        ts = times.setdefault(cid, [])
        limit = 1 if cid in images else SAMPLE
        stride = max(1, -(-counts.get(cid, 0) // limit))
        if len(ts) % stride == 0 and len(kept.get(cid, ())) < limit:
            kept.setdefault(cid, []).append((message.log_time, message.data))
        ts.append(message.log_time)
    return {c: np.sort(np.asarray(t, np.int64)) for c, t in times.items()}, kept


def inspect_file(path: Path) -> dict[str, Any]:
    """Topics with counts, rates, durations, field paths and value ranges; metadata records and their keys."""

    try:
        file = McapFile(path)
    except read_errors() as e:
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
    schema_of = {t: file.schema_name(t) for t in file.topics}
    images = {file.topics[t].id for t in file.topics if _is_image(schema_of[t])}
    index = _message_index(file)
    if index is not None:
        times = {cid: a[:, 0] for cid, a in index.items()}
        raw = _sample_indexed(file, index, images)
    else:
        times, raw = _scan(file, images)
    decoded: dict[int, list[tuple[int, Any]]] = {}
    errors: dict[int, str] = {}
    for cid, msgs in raw.items():
        try:
            dec = file.decoder(cid)
        except CarfError as e:
            errors[cid] = str(e)
            continue
        decoded[cid] = [(t, dec(data)) for t, data in msgs]

    topics = []
    for t in sorted(file.topics):
        ch = file.topics[t]
        tt = times.get(ch.id, np.zeros(0, np.int64))
        samples = decoded.get(ch.id, [])
        entry: dict[str, Any] = {"topic": t, "schema": schema_of[t], "encoding": ch.message_encoding,
                                 "messages": int(len(tt)), "rate_hz": F.rate_hz(tt),
                                 "duration_s": float((tt[-1] - tt[0]) / 1e9) if len(tt) else None,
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
