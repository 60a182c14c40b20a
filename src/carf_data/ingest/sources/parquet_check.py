"""Does a Parquet file carry page CRCs? (issue 25 item 7, for LeRobot's data files.)

A Parquet page header may hold a CRC-32 of the page's bytes (``PageHeader.crc``, field 4, optional); writers
leave it out unless asked (pyarrow's ``write_page_checksum``, off by default, as in the LeRobot datasets the
Hub holds). Where the CRCs are there, ingest reads with ``page_checksum_verification`` and a flipped byte
is refused; where they are not, it warns once per file (:data:`NO_CHECKSUM`).

The header is Thrift's compact protocol; the first three fields are required i32s (type, uncompressed and
compressed size), so the fourth field header says whether the CRC follows. A writer writes CRCs for every page
or for none, so the first page of the first column chunk stands for the file.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

NO_CHECKSUM = ("cannot be checked for corruption: its Parquet pages carry no CRC (written without "
               "write_page_checksum), so a flipped byte in its data goes undetected")
_I32 = 5  # compact protocol type id of an i32
_CRC_FIELD = 4


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated varint")
        b = buf[i]
        out |= (b & 0x7F) << shift
        i += 1
        shift += 7
        if not b & 0x80:
            return out, i


def header_has_crc(buf: bytes) -> bool | None:
    """From the first bytes of a page header: True if it holds the CRC field, False if not, None if the bytes
    are not the header Parquet's format defines (no verdict)."""
    i, field = 0, 0
    try:
        while True:
            if i >= len(buf):
                return None
            b = buf[i]
            i += 1
            if b == 0:  # the struct ends: no CRC after the three required fields, else not a header
                return False if field == _CRC_FIELD - 1 else None
            delta, kind = b >> 4, b & 0x0F
            if delta:
                nxt = field + delta
            else:
                z, i = _varint(buf, i)
                nxt = (z >> 1) ^ -(z & 1)
            if field < _CRC_FIELD - 1:  # fields 1, 2, 3: required i32s, in order
                if nxt != field + 1 or kind != _I32:
                    return None
            elif nxt == _CRC_FIELD:
                return kind == _I32 or None
            else:
                return False if nxt > _CRC_FIELD else None
            field = nxt
            _, i = _varint(buf, i)
    except ValueError:
        return None


def has_page_crcs(path: Path, meta: pq.FileMetaData | None = None) -> bool | None:
    """Whether the file's pages carry CRCs (judged on the first page of its first column chunk); None when it
    has no page or its first header cannot be read."""
    meta = meta if meta is not None else pq.ParquetFile(path).metadata
    if meta.num_row_groups == 0 or meta.num_columns == 0:
        return None
    col = meta.row_group(0).column(0)
    offset = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
    if offset is None or offset < 0:
        return None
    with open(path, "rb") as f:
        f.seek(offset)
        return header_has_crc(f.read(64))
