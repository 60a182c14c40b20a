"""Corrupt MCAP bytes never land silently: every CRC the file carries is checked, and a chunk or message
stored twice is refused (before, each of these ingested with exit 0 and wrong tables)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.ingest.mapping import parse_mapping
from carf_data.ingest.stage import ingest

MAPPING = parse_mapping({"fields": {"state": "/robot.joints", "action": "/robot.cmd"},
                         "labels": {"success": ["metadata", "path"]}})


def write(path: Path, n: int = 6, *, compression: str = "none", crcs: bool = True, data_crcs: bool = False,
          twice: int | None = None, task: str = "pick") -> Path:
    """A JSON MCAP (mcap's writer): /robot with joints [1.0, i] and cmd [0.0]; message ``twice`` written twice."""
    from mcap.writer import CompressionType, Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    comp = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD}[compression]
    with open(path, "wb") as f:
        w = Writer(f, compression=comp, enable_crcs=crcs, enable_data_crcs=data_crcs, use_summary_offsets=False)
        w.start(profile="", library="carf-tests")
        cid = w.register_channel("/robot", "json", w.register_schema("robot", "jsonschema", b"{}"))
        for i in range(n):
            t = 1_000_000_000 + i * 50_000_000
            data = json.dumps({"joints": [1.0, float(i)], "cmd": [0.0]}).encode()
            for _ in range(2 if i == twice else 1):
                w.add_message(cid, log_time=t, publish_time=t, data=data, sequence=i)
        w.add_metadata("carf", {"success": "true", "task": task})
        w.finish()
    return path


def flip(path: Path, old: bytes, new: bytes, nth: int = 0) -> None:
    """Replace the ``nth`` occurrence of ``old`` by ``new`` (same length) in the file."""
    data = bytearray(path.read_bytes())
    at = -1
    for _ in range(nth + 1):
        at = data.index(old, at + 1)
    data[at:at + len(old)] = new
    path.write_bytes(bytes(data))


def cause(tmp_path: Path, path: Path) -> str:
    r = ingest([path], tmp_path / "ds", MAPPING)
    assert not r.ingested, Dataset.open(tmp_path / "ds").read(S.STEPS)
    (_p, c), = r.bad
    return c


def test_a_clean_file_ingests(tmp_path):
    r = ingest([write(tmp_path / "a.mcap", data_crcs=True)], tmp_path / "ds", MAPPING)
    assert r.bad == [] and Dataset.open(tmp_path / "ds").read(S.STEPS).height == 6


def test_a_flipped_byte_in_an_uncompressed_chunk_fails_its_crc(tmp_path):
    p = write(tmp_path / "a.mcap")
    flip(p, b'[1.0, 3.0]', b'[1.5, 3.0]')  # stored 1.5 instead of 1.0, exit 0, before
    assert "crc" in cause(tmp_path, p).lower()


def test_a_flipped_byte_in_the_summary_fails_its_crc(tmp_path):
    p = write(tmp_path / "a.mcap")
    assert p.read_bytes().count(b"/robot") == 2  # the channel record in the chunk, and its copy in the summary
    flip(p, b"/robot", b"/robxt", nth=1)
    assert "summary section fails its CRC" in cause(tmp_path, p)


def test_a_flipped_byte_in_metadata_fails_the_data_section_crc(tmp_path):
    p = write(tmp_path / "a.mcap", data_crcs=True)
    flip(p, b"pick", b"pack")  # the task would change silently: no chunk covers metadata
    assert "data section fails its CRC" in cause(tmp_path, p)


def test_a_duplicated_chunk_index_record_is_refused(tmp_path):
    p = write(tmp_path / "a.mcap", crcs=False)
    data = p.read_bytes()
    footer_at = len(data) - 8 - 29
    _op, _len, summary_start, _offset_start, _crc = struct.unpack("<BQQQI", data[footer_at:footer_at + 29])
    at = summary_start
    while data[at] != 0x08:  # walk the summary's records to its ChunkIndex
        at += 9 + struct.unpack("<Q", data[at + 1:at + 9])[0]
    record = data[at:at + 9 + struct.unpack("<Q", data[at + 1:at + 9])[0]]
    p.write_bytes(data[:at] + record + data[at:])  # every step would land twice (12 steps, 6 times)
    assert "lists the chunk at byte" in cause(tmp_path, p)


def test_a_message_stored_twice_is_refused(tmp_path):
    p = write(tmp_path / "a.mcap", twice=2)
    assert "stored twice" in cause(tmp_path, p)


def test_an_unknown_compression_is_named_not_an_empty_episode(tmp_path):
    p = write(tmp_path / "a.mcap", compression="zstd", crcs=False)
    # Both the chunk and its index say "zxtd" (with CRCs off, nothing else would notice).
    p.write_bytes(p.read_bytes().replace(b"\x04\x00\x00\x00zstd", b"\x04\x00\x00\x00zxtd"))
    c = cause(tmp_path, p)
    assert "compression 'zxtd'" in c and "empty episode" not in c


def test_a_corrupt_zstd_chunk_is_named_not_an_empty_episode(tmp_path):
    p = write(tmp_path / "a.mcap", n=40, compression="zstd")
    data = bytearray(p.read_bytes())
    at = data.index(b"\x28\xb5\x2f\xfd")  # the zstd frame's magic, inside the chunk
    data[at + 12] ^= 0xFF
    p.write_bytes(bytes(data))
    c = cause(tmp_path, p)
    assert "empty episode" not in c and ("crc" in c.lower() or "zstd" in c.lower() or "readable" in c), c
