"""Integrity of an MCAP file before carf trusts its bytes: every CRC the file carries, and its index.

An MCAP file may carry three CRC-32s (https://mcap.dev/spec):
- each Chunk's ``uncompressed_crc``, over its records: checked by the mcap reader (``validate_crcs=True``)
  as each chunk is read;
- the Footer's ``summary_crc``, over the summary section (the channels, schemas and chunk indexes the reader
  goes by) up to the Footer's own ``summary_crc`` field: checked here;
- the DataEnd record's ``data_section_crc``, over every byte before it (Metadata and Attachment records
  included): checked here, when the writer computed it.

A CRC of 0 means the writer did not compute it (mcap's and rosbag2's writers leave ``data_section_crc`` at 0
by default), so bytes outside chunks and summary (a Metadata record's values) are then covered by nothing:
docs/reliability.md says so.

The summary's chunk index must also list each chunk once, with a compression MCAP defines: a duplicated
ChunkIndex record made the reader yield every message twice.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import IO, Any

from carf_data.core.errors import CarfError

MAGIC_SIZE = 8
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, record length, summary_start, summary_offset_start, summary_crc
DATA_END_SIZE = 1 + 8 + 4  # opcode, record length, data_section_crc
OP_DATA_END = 0x0F
OP_FOOTER = 0x02
COMPRESSIONS = ("", "zstd", "lz4")
_BLOCK = 1 << 22

HINT = "the file is truncated or corrupt; re-record or re-copy it, or pass --skip-bad to go on without it"


def _crc(f: IO[bytes], start: int, end: int) -> int:
    f.seek(start)
    crc, left = 0, end - start
    while left > 0:
        block = f.read(min(_BLOCK, left))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc


def check_crcs(f: IO[bytes], path: Path) -> None:
    """Raise a CarfError naming ``path`` unless the summary and data-section CRCs match (where the file has them)."""
    size = f.seek(0, 2)
    footer_at = size - MAGIC_SIZE - FOOTER_SIZE
    if footer_at < MAGIC_SIZE:
        raise CarfError("not a readable MCAP file (too short for a footer)", path=str(path), hint=HINT)
    f.seek(footer_at)
    op, _length, summary_start, _offset_start, summary_crc = struct.unpack("<BQQQI", f.read(FOOTER_SIZE))
    if op != OP_FOOTER:
        raise CarfError("not a readable MCAP file (no footer record at the end)", path=str(path), hint=HINT)
    if summary_start and summary_crc:
        actual = _crc(f, summary_start, footer_at + FOOTER_SIZE - 4)
        if actual != summary_crc:
            raise CarfError(f"the summary section fails its CRC (stored {summary_crc:#010x}, computed {actual:#010x})",
                            path=str(path), hint=HINT)
    data_end_at = (summary_start or footer_at) - DATA_END_SIZE
    if data_end_at >= MAGIC_SIZE:
        f.seek(data_end_at)
        op, length, data_crc = struct.unpack("<BQI", f.read(DATA_END_SIZE))
        if op == OP_DATA_END and length == 4 and data_crc:
            actual = _crc(f, 0, data_end_at)
            if actual != data_crc:
                raise CarfError(f"the data section fails its CRC (stored {data_crc:#010x}, computed {actual:#010x})",
                                path=str(path), hint=HINT)


def check_chunk_index(summary: Any, path: Path) -> None:
    """Each chunk listed once, with a known compression (else every message of a duplicated chunk lands twice)."""
    seen: set[int] = set()
    for ci in summary.chunk_indexes:
        if ci.chunk_start_offset in seen:
            raise CarfError(f"the chunk index lists the chunk at byte {ci.chunk_start_offset} twice", path=str(path),
                            hint=HINT)
        seen.add(ci.chunk_start_offset)
        if ci.compression not in COMPRESSIONS:
            raise CarfError(f"a chunk has compression {ci.compression!r}, not one MCAP defines "
                            f"({', '.join(repr(c) for c in COMPRESSIONS)})", path=str(path), hint=HINT)


CHUNK_CRC_AT = 1 + 8 + 8 + 8 + 8  # opcode, record length, message start / end time, uncompressed size


def unchecked(f: IO[bytes], summary: Any) -> str | None:
    """What of this file no CRC covers, as one warning (None when every message is covered): chunks whose writer
    left ``uncompressed_crc`` at 0 (rosbag2's MCAP writer does), or messages outside any chunk with no data-section
    CRC. (Metadata records outside the data-section CRC are the usual case of mcap's writer; docs/reliability.md.)"""
    chunks = summary.chunk_indexes
    if not chunks:
        size = f.seek(0, 2)
        data_end_at = (_summary_start(f, size) or size - MAGIC_SIZE - FOOTER_SIZE) - DATA_END_SIZE
        f.seek(data_end_at)
        op, _length, data_crc = struct.unpack("<BQI", f.read(DATA_END_SIZE))
        if op == OP_DATA_END and data_crc:
            return None
        return ("cannot be checked for corruption: its messages are in no chunk and the file has no data-section CRC, "
                "so a flipped byte in a message goes undetected")
    missing = 0
    for ci in chunks:
        f.seek(ci.chunk_start_offset + CHUNK_CRC_AT)
        raw = f.read(4)
        if len(raw) == 4 and struct.unpack("<I", raw)[0] == 0:
            missing += 1
    if not missing:
        return None
    return (f"cannot be checked for corruption: {missing} of its {len(chunks)} chunks carry no CRC (written without "
            "chunk CRCs, as rosbag2's MCAP writer does), so a flipped byte in them goes undetected")


def _summary_start(f: IO[bytes], size: int) -> int:
    f.seek(size - MAGIC_SIZE - FOOTER_SIZE)
    _op, _length, summary_start, _offset_start, _crc = struct.unpack("<BQQQI", f.read(FOOTER_SIZE))
    return summary_start
