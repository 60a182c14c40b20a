"""The message records of an MCAP file's chunks, read without building a record object per message (issue 30).

``mcap``'s reader (``iter_messages(log_time_order=False)``) parses every record of a chunk through its stream
classes, about 2 µs of Python per message, as much as carf's vectorised decoding then needs for the whole topic.
Here each chunk the summary indexes is read with the library (``Chunk.read``), decompressed and CRC-checked as the
library does (``validate_crcs``), and its records are found with numpy: the chunk's message index records (written
after it, one per channel) say where each message record starts; those offsets are only a hint, checked to tile
the chunk record after record (each one a message record whose length ends where the next record starts, or in a
gap that is walked record by record with ``struct.unpack_from``: the schema and channel records, a message the
index left out). A hint that does not tile, or a chunk without message indexes, is walked record by record whole.
Either way: the same messages, in the same order (chunk indexes as the summary lists them, records in chunk
order), as the library's reader, as columns, each message's bytes a range of one buffer (no copy per message). A
file without chunk indexes goes through the library's reader. What a corrupt chunk raises is what
``mcap_file.read_errors`` lists, so ``mcap_file.corrupt`` turns it into one line as before.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

_MESSAGE = 0x05
_MESSAGE_INDEX = 0x07
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG_HEAD = 9 + 22  # opcode, length; channel id u16, sequence u32, log time u64, publish time u64


def _chunk_data(chunk: Any) -> bytes:
    from mcap.stream_reader import CRCValidationError

    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:  # "" (and, as the library reads it, any other name): stored as is
        data = chunk.data
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    return bytes(data)


@dataclass
class Messages:
    """The messages of some topics, in file order, as columns; message i's bytes are ``buf[start[i]:stop[i]]``."""

    channel: np.ndarray  # uint16 channel ids
    sequence: np.ndarray  # uint32
    log_time: np.ndarray  # uint64 ns
    publish_time: np.ndarray
    buf: bytes
    start: np.ndarray  # int64
    stop: np.ndarray  # int64

    def data(self, i: int) -> bytes:
        return self.buf[int(self.start[i]):int(self.stop[i])]

    def datas(self, idx: np.ndarray) -> list[bytes]:
        buf = self.buf
        return [buf[a:b] for a, b in zip(self.start[idx].tolist(), self.stop[idx].tolist(), strict=True)]

    @classmethod
    def from_rows(cls, heads: list[tuple[int, int, int, int]], datas: list[bytes]) -> Messages:
        """From (channel, sequence, log_time, publish_time) per message and the messages' bytes."""
        cols = np.array(heads, np.uint64).reshape(-1, 4)
        size = np.fromiter(map(len, datas), np.int64, len(datas))
        stop = np.cumsum(size)
        return cls(cols[:, 0].astype(np.uint16), cols[:, 1].astype(np.uint32), cols[:, 2], cols[:, 3],
                   b"".join(datas), stop - size, stop)


def _gather(u8: np.ndarray, pos: np.ndarray, dtype: str) -> np.ndarray:
    """The little-endian ``dtype`` value at each byte offset ``pos`` of ``u8``."""
    k = np.dtype(dtype).itemsize
    return u8[pos[:, None] + np.arange(k)].view(dtype)[:, 0]


def _walk(data: bytes, i: int, stop: int, found: list[int]) -> int:
    """Walk the records from offset ``i`` until ``stop`` (or past it), appending each message record's offset;
    returns where the walk ended. Raises as the library's record reader would for a record that runs past the
    chunk (struct.error / EOFError)."""
    head, n = _HEAD.unpack_from, len(data)
    while i < stop:
        op, length = head(data, i)
        end = i + 9 + length
        if end > n:
            raise EOFError(f"a record of {length} bytes runs past the end of its chunk")
        if op == _MESSAGE:
            found.append(i)
        i = end
    return i


def _index_hint(f: Any, index: Any) -> np.ndarray | None:
    """The chunk's message record offsets as its message index records list them (None: no usable index)."""
    offsets = index.message_index_offsets
    if not offsets or index.message_index_length <= 0:
        return None
    first = min(offsets.values())
    f.seek(first)
    raw = f.read(index.message_index_length)
    u8 = np.frombuffer(raw, np.uint8)
    out = []
    for at in offsets.values():
        r = at - first
        if r < 0 or r + 15 > len(raw) or raw[r] != _MESSAGE_INDEX:
            return None
        length, _channel, nbytes = struct.unpack_from("<QHI", raw, r + 1)
        if nbytes % 16 or 6 + nbytes > length or r + 15 + nbytes > len(raw):
            return None
        out.append(np.frombuffer(u8[r + 15:r + 15 + nbytes].tobytes(), "<u8").reshape(-1, 2)[:, 1])
    hint = np.sort(np.concatenate(out)) if out else np.zeros(0, np.uint64)
    if not hint.size or int(hint[-1]) >= 2**62:
        return None
    if (hint[1:] == hint[:-1]).any():  # one offset listed twice (a writer's bug): once is enough
        hint = np.unique(hint)
    return hint.astype(np.int64)


def _message_offsets(data: bytes, hint: np.ndarray | None) -> np.ndarray:
    """The offset of every message record in the chunk ``data``, in chunk order (``hint``: see the module doc)."""
    n = len(data)
    if hint is not None and len(hint) and int(hint[-1]) + _MSG_HEAD <= n:
        u8 = np.frombuffer(data, np.uint8)
        if (u8[hint] == _MESSAGE).all():
            length = _gather(u8, hint + 1, "<u8")
            if int(length.max()) <= n:
                end = hint + 9 + length.astype(np.int64)
                prev = np.concatenate([[0], end[:-1]])
                if int(end[-1]) <= n and not (hint < prev).any():
                    found: list[int] = []
                    gaps = np.flatnonzero(hint > prev)
                    tiled = all(_walk(data, int(prev[k]), int(hint[k]), found) == int(hint[k]) for k in gaps.tolist())
                    if tiled:
                        _walk(data, int(end[-1]), n, found)
                        return np.sort(np.concatenate([hint, np.asarray(found, np.int64)])) if found else hint
    found = []
    _walk(data, 0, n, found)
    return np.asarray(found, np.int64)


def read_messages(f: Any, reader: Any, summary: Any, topics: set[str]) -> Messages:
    """Every message of ``topics`` in file ``f`` (open, seekable; ``reader`` its ``mcap`` reader), as columns."""
    channels = summary.channels
    wanted = {cid for cid, ch in channels.items() if ch.topic in topics}
    if not summary.chunk_indexes:
        heads: list[tuple[int, int, int, int]] = []
        datas: list[bytes] = []
        for _schema, channel, m in reader.iter_messages(topics=list(topics), log_time_order=False):
            heads.append((channel.id, m.sequence, m.log_time, m.publish_time))
            datas.append(m.data)
        return Messages.from_rows(heads, datas)
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    known = np.zeros(1 << 16, bool)
    known[list(channels)] = True
    keep = np.zeros(1 << 16, bool)
    keep[list(wanted)] = True
    bufs: list[bytes] = []
    cols: list[tuple[np.ndarray, ...]] = []
    base = 0
    for index in summary.chunk_indexes:
        offsets = index.message_index_offsets
        if offsets and not any(cid in wanted for cid in offsets):
            continue
        f.seek(index.chunk_start_offset + 1 + 8)
        data = _chunk_data(Chunk.read(ReadDataStream(f)))
        at = _message_offsets(data, _index_hint(f, index))
        if not len(at):
            continue
        u8 = np.frombuffer(data, np.uint8)
        length = _gather(u8, at + 1, "<u8").astype(np.int64)
        if (length < 22).any():
            raise EOFError(f"a message record of {int(length[length < 22][0])} bytes")
        cid = _gather(u8, at + 9, "<u2")
        if not known[cid].all():  # a channel the summary lacks: KeyError, as the library
            raise KeyError(int(cid[~known[cid]][0]))
        sel = keep[cid]
        if not sel.any():
            continue
        at, length, cid = at[sel], length[sel], cid[sel]
        cols.append((cid, _gather(u8, at + 11, "<u4"), _gather(u8, at + 15, "<u8"), _gather(u8, at + 23, "<u8"),
                     base + at + _MSG_HEAD, base + at + 9 + length))
        bufs.append(data)
        base += len(data)
    if not cols:
        return Messages.from_rows([], [])
    c = [np.concatenate(x) for x in zip(*cols, strict=True)]
    return Messages(c[0], c[1], c[2], c[3], bufs[0] if len(bufs) == 1 else b"".join(bufs), c[4], c[5])


def iter_messages(f: Any, reader: Any, summary: Any, topics: set[str]) -> Iterator[tuple[int, int, int, int, bytes]]:
    """Every message of ``topics`` in file ``f`` as (channel id, sequence, log time, publish time, bytes)."""
    got = read_messages(f, reader, summary, topics)
    for i, (cid, seq, log_time, publish_time) in enumerate(zip(got.channel.tolist(), got.sequence.tolist(),
                                                            got.log_time.tolist(), got.publish_time.tolist(),
                                                            strict=True)):
        yield cid, seq, log_time, publish_time, got.data(i)
