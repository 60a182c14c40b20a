"""The message records of an MCAP file's chunks, read without building a record object per message (issue 30).

``mcap``'s reader (``iter_messages(log_time_order=False)``) parses every record of a chunk through its stream
classes, about 2 µs of Python per message, as much as carf's vectorised decoding then needs for the whole topic.
Here each chunk the summary indexes is read with the library (``Chunk.read``), decompressed and CRC-checked as the
library does (``validate_crcs``), and its records are walked with one ``struct.unpack_from`` each: the same
messages, in the same order (chunk indexes as the summary lists them, records in chunk order), as
``(channel_id, sequence, log_time, publish_time, data)``. A file without chunk indexes goes through the library's
reader. What a corrupt chunk raises is what ``mcap_file.read_errors`` lists, so ``mcap_file.corrupt`` turns it
into one line as before.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

_MESSAGE = 0x05
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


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
    return data


@dataclass
class Messages:
    """The messages of some topics, in file order, as columns."""

    channel: np.ndarray  # uint16 channel ids
    sequence: np.ndarray  # uint32
    log_time: np.ndarray  # uint64 ns
    publish_time: np.ndarray
    data: list[bytes]

    @classmethod
    def from_rows(cls, heads: list[tuple[int, int, int, int]], datas: list[bytes]) -> Messages:
        """From (channel, sequence, log_time, publish_time) per message and the messages' bytes."""
        cols = np.array(heads, np.uint64).reshape(-1, 4)
        return cls(cols[:, 0].astype(np.uint16), cols[:, 1].astype(np.uint32), cols[:, 2], cols[:, 3], datas)


def read_messages(f: Any, reader: Any, summary: Any, topics: set[str]) -> Messages:
    """Every message of ``topics`` in file ``f`` (open, seekable; ``reader`` its ``mcap`` reader), as columns."""
    heads: list[tuple[int, int, int, int]] = []
    datas: list[bytes] = []
    for cid, seq, log_time, publish_time, data in iter_messages(f, reader, summary, topics):
        heads.append((cid, seq, log_time, publish_time))
        datas.append(data)
    return Messages.from_rows(heads, datas)


def iter_messages(f: Any, reader: Any, summary: Any, topics: set[str]) -> Iterator[tuple[int, int, int, int, bytes]]:
    """Every message of ``topics`` in file ``f`` (open, seekable; ``reader`` its ``mcap`` reader)."""
    channels = summary.channels
    wanted = {cid for cid, ch in channels.items() if ch.topic in topics}
    if not summary.chunk_indexes:
        for _schema, channel, m in reader.iter_messages(topics=list(topics), log_time_order=False):
            yield channel.id, m.sequence, m.log_time, m.publish_time, m.data
        return
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    head, msg = _HEAD.unpack_from, _MSG.unpack_from
    for index in summary.chunk_indexes:
        offsets = index.message_index_offsets
        if offsets and not any(cid in wanted for cid in offsets):
            continue
        f.seek(index.chunk_start_offset + 1 + 8)
        data = _chunk_data(Chunk.read(ReadDataStream(f)))
        i, n = 0, len(data)
        while i < n:
            op, length = head(data, i)
            body = i + 9
            end = body + length
            if end > n:
                raise EOFError(f"a record of {length} bytes runs past the end of its chunk")
            if op == _MESSAGE:
                if length < 22:
                    raise EOFError(f"a message record of {length} bytes")
                cid, seq, log_time, publish_time = msg(data, body)
                if channels[cid].topic in topics:  # KeyError for a channel the summary lacks, as the library
                    yield cid, seq, log_time, publish_time, data[body + 22:end]
            i = end
