"""Byte-level mutants of real MCAP files, read the way ingest reads them; every outcome is classified.

Outcomes of one mutant:
- ``same``: it reads to exactly the original's tables (the byte was one carf does not use: an index time,
  a message index, the header's library string);
- ``refused``: carf's own CarfError (a CRC, the chunk index, a truncated record ...);
- ``unprotected``: it reads to other tables, and the mutated byte lies where no CRC of the file reaches
  (docs/reliability.md): inside a Metadata record when the writer left ``data_section_crc`` at 0 (then only
  the columns taken from it may differ: task, success, failure_mode, failure_step), or inside a chunk whose
  writer left its ``uncompressed_crc`` at 0;
- ``wrong``: other tables than the original's, anything else: a bug;
- ``crash``: an exception that is not a CarfError: a bug (the fuzz reads below ingest's catch-all, so every
  failure a reader library can raise must already be turned into a CarfError on its own).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.ingest.sources import Unit
from carf_data.ingest.stage import _read_unit

METADATA_COLUMNS = (S.TASK, S.SUCCESS, S.FAILURE_MODE, S.FAILURE_STEP)
OPERATIONS = ("set_byte", "flip_bit", "truncate", "duplicate", "zero_run")


@dataclass
class FuzzResult:
    outcomes: collections.Counter = field(default_factory=collections.Counter)
    by_operation: dict[str, collections.Counter] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)  # what went wrong, one line per wrong / crash mutant

    def add(self, op: str, outcome: str, note: str | None = None) -> None:
        self.outcomes[outcome] += 1
        self.by_operation.setdefault(op, collections.Counter())[outcome] += 1
        if note:
            self.failures.append(note)


def _tables(unit: Unit, mapping: Any) -> tuple[list[dict[str, Any]], list[Any], dict[str, list[Any]]]:
    rows, steps, frames, _dims = _read_unit(unit, "", mapping)
    rows = [{k: v for k, v in r.items() if k not in (S.SOURCE, S.SOURCE_SHA256) and not k.startswith("_")}
            for r in rows]
    return rows, steps, frames


def _equal(a: tuple, b: tuple) -> tuple[bool, bool]:
    """(everything equal, equal but for the metadata-derived episode columns)."""
    rows_a, steps_a, frames_a = a
    rows_b, steps_b, frames_b = b
    same_data = (len(steps_a) == len(steps_b) and all(x.equals(y) for x, y in zip(steps_a, steps_b, strict=True))
                 and frames_a.keys() == frames_b.keys()
                 and all(len(frames_a[k]) == len(frames_b[k]) and all(x.equals(y) for x, y in
                         zip(frames_a[k], frames_b[k], strict=True)) for k in frames_a))
    strip = [[{k: v for k, v in r.items() if k not in METADATA_COLUMNS} for r in rows] for rows in (rows_a, rows_b)]
    return same_data and rows_a == rows_b, same_data and strip[0] == strip[1]


def unprotected_ranges(path: Path) -> list[tuple[int, int, str]]:
    """Byte ranges [start, end) that no CRC of the file covers: its Metadata records (when it has no data-section
    CRC) and its chunks without a CRC, as ("metadata" | "chunk")."""
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk

    data = path.read_bytes()
    footer_at = len(data) - 8 - 29
    summary_start = struct.unpack("<Q", data[footer_at + 9:footer_at + 17])[0]
    data_crc = struct.unpack("<I", data[(summary_start or footer_at) - 4:(summary_start or footer_at)])[0]
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        if not data_crc:
            out += [(m.offset, m.offset + m.length, "metadata") for m in summary.metadata_indexes]
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 9)
            if Chunk.read(ReadDataStream(f)).uncompressed_crc == 0:
                out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, "chunk"))
    return out


def mutate(data: bytes, rng: np.random.Generator) -> tuple[str, int, bytes]:
    """One random mutant: (operation, byte position, mutated bytes)."""
    op = OPERATIONS[int(rng.integers(len(OPERATIONS)))]
    buf = bytearray(data)
    at = int(rng.integers(len(data)))
    if op == "set_byte":
        buf[at] = (buf[at] + int(rng.integers(1, 256))) % 256
    elif op == "flip_bit":
        buf[at] ^= 1 << int(rng.integers(8))
    elif op == "truncate":
        del buf[at:]
    elif op == "duplicate":
        n = int(rng.integers(1, 65))
        buf[at:at] = data[at:at + n]
    else:
        buf[at:at + 8] = bytes(min(8, len(data) - at))
    return op, at, bytes(buf)


def fuzz(path: Path, mapping: Any, mutants: int, seed: int, work: Path) -> FuzzResult:
    """Read ``mutants`` mutants of ``path`` (seeded) and classify each against the original's tables."""
    work.mkdir(parents=True, exist_ok=True)
    data = path.read_bytes()
    original = _tables(Unit(path, path.parent, "mcap"), mapping)
    unprotected = unprotected_ranges(path)
    rng = np.random.default_rng(seed)
    result = FuzzResult()
    target = work / path.name
    for i in range(mutants):
        op, at, mutant = mutate(data, rng)
        if mutant == data:
            result.add(op, "same")
            continue
        target.write_bytes(mutant)
        try:
            got = _tables(Unit(target, work, "mcap"), mapping)
        except CarfError:
            result.add(op, "refused")
            continue
        except Exception as e:  # noqa: BLE001 - the point: record whatever escapes
            result.add(op, "crash", f"{path.name} mutant {i} ({op} at byte {at}): {type(e).__name__}: {e}")
            continue
        same, same_but_metadata = _equal(original, got)
        where = next((what for a, b, what in unprotected if a <= at < b), None)
        if same:
            result.add(op, "same")
        elif where == "chunk" or (where == "metadata" and same_but_metadata):
            result.add(op, "unprotected")
        else:
            result.add(op, "wrong", f"{path.name} mutant {i} ({op} at byte {at}): tables differ from the original's")
    return result


def mutant_outcomes(target: Path, data: bytes, unit: Unit, mapping: Any, mutants: int, seed: int = 25,
                    label: str = "") -> dict[str, int]:
    """Write ``mutants`` byte-level mutants of ``data`` (``mutate``, fixed seed) to ``target`` in turn and read
    ``unit`` (which names ``target``) with ``mapping`` after each: "refused" (carf's own error), "same" (the
    tables of the original ``data``) or "unprotected" (other tables). Any other exception fails the test."""
    import pytest

    target.write_bytes(data)
    original = _tables(unit, mapping)
    rng = np.random.default_rng(seed)
    outcomes = {"same": 0, "refused": 0, "unprotected": 0}
    for i in range(mutants):
        op, at, mutant = mutate(data, rng)
        target.write_bytes(mutant)
        try:
            got = _tables(unit, mapping)
        except CarfError:
            outcomes["refused"] += 1
            continue
        except Exception as e:  # noqa: BLE001 - the point: nothing else may escape
            pytest.fail(f"{label} mutant {i} ({op} at byte {at}): {type(e).__name__}: {e}")
        outcomes["same" if _equal(original, got)[0] else "unprotected"] += 1
    print(f"\nfuzz {label}: {outcomes}")
    return outcomes

