"""ROS 2 CDR messages of one topic decoded all at once with numpy: only the mapped fields, read the way
``mcap_ros2``'s decoder reads them (issue 30).

``mcap_ros2`` decodes message by message and field by field in Python (about 14 µs a message). Here the messages
of a topic lie in one buffer (the file's chunks, decompressed, as ``mcap_chunks`` reads them; or joined) and the
schema's message definition (parsed by ``mcap_ros2``'s own parser) is walked once for all of them: each field's offset is an array with one entry per message, advanced by the
field's size (strings and sequences by the lengths read from the data, arrays of messages element by element),
with the library's alignment rule (each primitive aligned to its size from the end of the 4-byte encapsulation
header). A mapped numeric field is then one gather from the buffer; a camera's image bytes are slices of it.

What this does not read, it hands back (``Unsupported``) and the caller decodes the topic with ``mcap_ros2`` as
before, so the library stays the reference for everything unusual: big-endian data, ``wstring``, a mapped path
that goes into an array of messages or ends at a string or a message, an index out of range or a vector whose
length changes (the library path raises the error that names them), a length or count that points past the end
of a message, a non-ASCII string (the library validates UTF-8). Every field of every message is walked and
bounds-checked, also those after the mapped ones, as the library reads them all. The values equal the library's
(``tests/test_cdr_fast.py`` compares both on every fixture, generated layouts and the fuzz corpus).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carf_data.ingest.sources.fields import Segment

MAX_REPEAT = 256  # elements of an array of strings or messages walked one at a time; more: the library


class Unsupported(Exception):
    """The layout or the data is not one this decoder reads: decode the topic with the library."""


_PRIMITIVES = {"bool": ("u1", 1), "byte": ("u1", 1), "char": ("i1", 1), "int8": ("i1", 1), "uint8": ("u1", 1),
               "int16": ("<i2", 2), "uint16": ("<u2", 2), "int32": ("<i4", 4), "uint32": ("<u4", 4),
               "int64": ("<i8", 8), "uint64": ("<u8", 8), "float32": ("<f4", 4), "float64": ("<f8", 8)}


@functools.lru_cache(maxsize=256)
def message_definitions(schema_name: str, schema_text: str) -> tuple[Any, dict[str, Any]]:
    """The root message definition and every definition by name, as ``mcap_ros2.generate_dynamic`` builds them
    (parsed once per schema text: the files of one rig share their schemas; nothing here changes them)."""
    try:
        from mcap_ros2._dynamic import TimeDefinition, _for_each_msgdef
    except ImportError as e:  # pragma: no cover - a future mcap_ros2 without these
        raise Unsupported(str(e)) from None
    defs: dict[str, Any] = {"builtin_interfaces/Time": TimeDefinition, "builtin_interfaces/Duration": TimeDefinition}

    def handle(name: str, short: str, msgdef: Any) -> None:
        defs[name] = defs[short] = msgdef

    try:
        _for_each_msgdef(schema_name, schema_text, handle)
    except Exception as e:  # noqa: BLE001 - the library's decoder factory reports a bad schema; leave it to it
        raise Unsupported(str(e)) from None
    if schema_name not in defs:
        raise Unsupported(f"no definition of {schema_name}")
    return defs[schema_name], defs


@dataclass(frozen=True)
class Target:
    """One value to take from each message: a numeric field with ``indices`` (``kind == "num"``: float64 (n, d),
    what ``fields.stack_values`` makes of the library's values), or the byte range of a string or a uint8 array
    (``kind == "raw"``: (start, stop) into the joined buffer)."""

    key: Any
    segments: tuple[Segment, ...]
    kind: str = "num"


class _Batch:
    """The messages: ``size`` bytes each from ``base`` in ``buf`` (one buffer for all of them)."""

    def __init__(self, blob: bytes, start: np.ndarray, stop: np.ndarray):
        self.n = len(start)
        self.blob = blob
        self.buf = np.frombuffer(self.blob, np.uint8)
        self.base = np.asarray(start, np.int64)
        self.size = np.asarray(stop, np.int64) - self.base

    @classmethod
    def joined(cls, datas: Sequence[bytes]) -> _Batch:
        size = np.fromiter(map(len, datas), np.int64, len(datas))
        base = np.zeros(len(datas), np.int64)
        np.cumsum(size[:-1], out=base[1:])
        return cls(b"".join(datas), base, base + size)

    def need(self, rows: np.ndarray, pos: np.ndarray, k: np.ndarray | int) -> None:
        if len(rows) and (pos + k > self.size[rows]).any():
            raise Unsupported("a field past the end of a message")

    def read(self, rows: np.ndarray, pos: np.ndarray, dtype: str, k: int) -> np.ndarray:
        self.need(rows, pos, k)
        idx = (self.base[rows] + pos)[:, None] + np.arange(k)
        return self.buf[idx].view(dtype)[:, 0]

    def gather(self, rows: np.ndarray, start: np.ndarray, count: int, dtype: str, k: int) -> np.ndarray:
        """(len(rows), count) elements of ``k`` bytes from ``start`` of each message (bounds checked before)."""
        idx = (self.base[rows] + start)[:, None] + np.arange(count * k)
        return self.buf[idx].view(dtype).reshape(len(rows), count)

    def ascii(self, rows: np.ndarray, start: np.ndarray, stop: np.ndarray) -> bool:
        """No byte >= 0x80 in ``[start, stop)`` of each message: only the strings' own bytes are looked at."""
        k = np.maximum(stop - start, 0)
        total = int(k.sum())
        if not total:
            return True
        first = self.base[rows] + start
        at = np.repeat(first - (np.cumsum(k) - k), k) + np.arange(total)
        return not (self.buf[at] >= 0x80).any()


def _align(pos: np.ndarray, k: int) -> np.ndarray:
    return pos if k == 1 else pos + (-(pos - 4)) % k


def _numeric(values: np.ndarray, type_name: str) -> np.ndarray:
    return (values != 0).astype(np.float64) if type_name == "bool" else values.astype(np.float64)


class _Walk:
    def __init__(self, batch: _Batch, defs: dict[str, Any]):
        self.b, self.defs, self.out = batch, defs, {}

    def nested(self, ftype: Any) -> Any:
        d = self.defs.get(f"{ftype.pkg_name}/{ftype.type}")
        if d is None:
            raise Unsupported(f"no definition of {ftype.pkg_name}/{ftype.type}")
        return d

    def count(self, ftype: Any, rows: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(element counts, position after the prefix) of an array field: fixed, or a uint32 prefix."""
        if ftype.is_fixed_size_array() and ftype.array_size is not None:
            return np.full(len(rows), ftype.array_size, np.int64), pos
        pos = _align(pos, 4)
        return self.b.read(rows, pos, "<u4", 4).astype(np.int64), pos + 4

    def string(self, rows: np.ndarray, pos: np.ndarray, targets: list[Target]) -> np.ndarray:
        pos = _align(pos, 4)
        length = self.b.read(rows, pos, "<u4", 4).astype(np.int64)
        pos = pos + 4
        self.b.need(rows, pos, length)
        stop = pos + np.maximum(length - 1, 0)  # the library decodes length - 1 bytes (none for 0 or 1)
        if not self.b.ascii(rows, pos, stop):
            raise Unsupported("a string that is not ASCII")  # the library validates UTF-8
        for t in targets:
            self.out[t.key] = (self.b.base[rows] + pos, self.b.base[rows] + stop)
        return pos + length

    def repeat(self, rows: np.ndarray, pos: np.ndarray, count: np.ndarray, step) -> np.ndarray:
        """Walk ``count`` elements of a variable-size type per message, ``step(rows, pos) -> pos``."""
        top = int(count.max()) if len(count) else 0
        if top > MAX_REPEAT:
            raise Unsupported("a long array of strings or messages")
        pos = pos.copy()
        for j in range(top):
            act = np.flatnonzero(count > j)
            pos[act] = step(rows[act], pos[act])
        return pos

    def message(self, msgdef: Any, rows: np.ndarray, pos: np.ndarray, targets: list[Target], depth: int) -> np.ndarray:
        if not msgdef.fields:  # an empty message is one uint8 (ROS 2's structure_needs_at_least_one_member)
            if targets:
                raise Unsupported("a path into an empty message")
            self.b.need(rows, pos, 1)
            return pos + 1
        if depth > 32:
            raise Unsupported("messages nested too deep")
        names = {f.name for f in msgdef.fields}
        by_field: dict[str, list[Target]] = {}
        for t in targets:
            if not t.segments or t.segments[0].name not in names:
                raise Unsupported("a path that is not a field")  # the library path says which fields there are
            by_field.setdefault(t.segments[0].name, []).append(t)
        for field in msgdef.fields:
            ftype, want = field.type, by_field.get(field.name, [])
            if not ftype.is_primitive_type():
                nested = self.nested(ftype)
                if ftype.is_array:
                    if want:
                        raise Unsupported("a path into an array of messages")
                    count, pos = self.count(ftype, rows, pos)
                    pos = self.repeat(rows, pos, count, lambda r, p, d=nested: self.message(d, r, p, [], depth + 1))
                else:
                    if any(t.segments[0].indices or len(t.segments) == 1 for t in want):
                        raise Unsupported("a path that indexes or ends at a message")
                    sub = [Target(t.key, t.segments[1:], t.kind) for t in want]
                    pos = self.message(nested, rows, pos, sub, depth + 1)
                continue
            if any(len(t.segments) > 1 for t in want):
                raise Unsupported("a path past a primitive field")
            if ftype.type == "wstring":
                raise Unsupported("wstring")
            if ftype.type == "string":
                if any(t.kind != "raw" or t.segments[0].indices for t in want) or (want and ftype.is_array):
                    raise Unsupported("a mapped string")
                if ftype.is_array:
                    count, pos = self.count(ftype, rows, pos)
                    pos = self.repeat(rows, pos, count, lambda r, p: self.string(r, p, []))
                else:
                    pos = self.string(rows, pos, want)
                continue
            if ftype.type not in _PRIMITIVES:
                raise Unsupported(f"type {ftype.type}")
            dtype, k = _PRIMITIVES[ftype.type]
            if ftype.is_array:
                count, pos = self.count(ftype, rows, pos)
                start = np.where(count > 0, _align(pos, k), pos)  # the library aligns each element it reads
                self.b.need(rows, start, count * k)
                for t in want:
                    self.out[t.key] = self.array_values(rows, start, count, dtype, k, ftype.type, t)
                pos = start + count * k
            else:
                pos = _align(pos, k)
                if want:
                    v = self.b.read(rows, pos, dtype, k)
                    for t in want:
                        if t.segments[0].indices or t.kind != "num":
                            raise Unsupported("an index into a scalar")
                        self.out[t.key] = _numeric(v, ftype.type)[:, None]
                else:
                    self.b.need(rows, pos, k)
                pos = pos + k
        return pos

    def array_values(self, rows: np.ndarray, start: np.ndarray, count: np.ndarray, dtype: str, k: int,
                     type_name: str, t: Target) -> Any:
        indices = t.segments[0].indices
        if t.kind == "raw":
            if indices or k != 1 or type_name not in ("uint8", "byte"):
                raise Unsupported("raw bytes of a non-byte array")
            return self.b.base[rows] + start, self.b.base[rows] + start + count
        if len(indices) > 1:
            raise Unsupported("more than one index")
        if not indices:
            first, width = start, count
        elif not indices[0].is_slice:
            i = indices[0].start
            j = np.where(count + i >= 0, i + count, -1) if i < 0 else np.full(len(count), i)
            if ((j < 0) | (j >= count)).any():
                raise Unsupported("an index out of range")
            first, width = start + j * k, np.ones(len(count), np.int64)
        else:
            sl = slice(indices[0].start, indices[0].stop)
            lo, n = np.empty(len(count), np.int64), np.empty(len(count), np.int64)
            for c in np.unique(count):
                a, b, _ = sl.indices(int(c))
                lo[count == c], n[count == c] = a, max(0, b - a)
            first, width = start + lo * k, n
        if len(width) and (width != width[0]).any():
            raise Unsupported("a vector whose length changes")
        d = int(width[0]) if len(width) else 0
        return _numeric(self.b.gather(rows, first, d, dtype, k), type_name)


def decode(schema_name: str, schema_text: str, datas: Sequence[bytes], targets: Sequence[Target]) -> tuple[bytes, dict]:
    """Walk every message of ``datas`` (CDR, one schema) and take ``targets`` from each.

    Returns the joined buffer and, per target key, float64 (n, d) (``num``) or (start, stop) arrays into the buffer
    (``raw``). Raises ``Unsupported`` for anything the module docstring leaves to the library."""
    return _decode(schema_name, schema_text, _Batch.joined(datas), targets)


def decode_at(schema_name: str, schema_text: str, blob: bytes, start: np.ndarray, stop: np.ndarray,
              targets: Sequence[Target]) -> tuple[bytes, dict]:
    """``decode`` of the messages that lie at ``blob[start[i]:stop[i]]`` (a chunk's records, as ``mcap_chunks``
    reads them), without copying them out first; (start, stop) of ``raw`` targets index ``blob``."""
    return _decode(schema_name, schema_text, _Batch(blob, start, stop), targets)


def _decode(schema_name: str, schema_text: str, b: _Batch, targets: Sequence[Target]) -> tuple[bytes, dict]:
    root, defs = message_definitions(schema_name, schema_text)
    if not b.n:
        raise Unsupported("no messages")
    if (b.size < 4).any():
        raise Unsupported("a message shorter than its header")
    if not (b.buf[b.base + 1] & 1).all():
        raise Unsupported("big-endian CDR")
    walk = _Walk(b, defs)
    walk.message(root, np.arange(b.n), np.full(b.n, 4, np.int64), list(targets), 0)
    return b.blob, walk.out
