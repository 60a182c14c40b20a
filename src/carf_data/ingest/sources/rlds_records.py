"""TFRecord shards and ``tf.train.Example`` without TensorFlow: the framing, its CRCs, and the protobuf messages.

A TFRecord file is a run of records, each::

    uint64 length (little-endian) | uint32 masked CRC-32C of those 8 bytes | data[length] | uint32 masked CRC-32C of data

(masked: ``((crc >> 15) | (crc << 17)) + 0xa282ead8``, modulo 2^32). Both CRCs are checked, so a flipped byte, a
truncated record or a spliced file is a CarfError naming the shard, the record and its byte offset.

``tf.train.Example`` (tensorflow/core/example/example.proto, feature.proto) is built here as a descriptor at run
time and decoded by the installed protobuf (a main dependency of carf): no generated code to keep in step with
protobuf's versions, and the wire format is what TensorFlow writes::

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }
    Feature  { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }

CRC-32C comes from the ``crc32c`` package (the ``formats`` extra).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError

EXTRA = "formats"
_MASK_DELTA = 0xA282EAD8
_example_cls: Any = None


def _crc32c() -> Any:
    try:
        import crc32c
    except ImportError:
        raise CarfError("reading TFRecord shards (RLDS / TFDS) needs the `crc32c` package",
                        hint=f"pip install 'carf[{EXTRA}]'") from None
    return crc32c.crc32c


def masked_crc(data: bytes, crc: Any = None) -> int:
    c = (crc or _crc32c())(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def frame(data: bytes) -> bytes:
    """One record in TFRecord framing (for tests and tools that write shards)."""
    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", masked_crc(head)) + data + struct.pack("<I", masked_crc(data))


def records(path: Path, shard: str | None = None) -> Iterator[tuple[int, bytes]]:
    """(byte offset, data) of each record of a TFRecord file, both CRCs checked; CarfError on a bad one."""
    crc = _crc32c()
    name = str(path)
    size = path.stat().st_size
    hint = "the shard is truncated or corrupt; pass --skip-bad to go on without it"
    with open(path, "rb") as f:
        index, at = 0, 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise CarfError(f"record {index} is truncated at byte {at} (a {len(head)}-byte header, 12 expected)",
                                path=name, hint=hint)
            length, length_crc = struct.unpack("<QI", head)
            if masked_crc(head[:8], crc) != length_crc:
                raise CarfError(f"record {index} at byte {at}: the CRC of its length does not match", path=name,
                                hint=hint)
            if at + 16 + length > size:
                raise CarfError(f"record {index} at byte {at} says {length} bytes, past the end of the file "
                                f"({size} bytes)", path=name, hint=hint)
            data = f.read(length)
            tail = f.read(4)
            if len(data) < length or len(tail) < 4:  # pragma: no cover - the size check above sees it first
                raise CarfError(f"record {index} at byte {at} is truncated", path=name, hint=hint)
            if masked_crc(data, crc) != struct.unpack("<I", tail)[0]:
                raise CarfError(f"record {index} at byte {at}: the CRC of its {length} bytes does not match",
                                path=name, hint=hint)
            yield at, data
            at += 16 + length
            index += 1


def example_class() -> Any:
    """The ``tf.train.Example`` message class, built once in a descriptor pool of carf's own."""
    global _example_cls
    if _example_cls is not None:
        return _example_cls
    from google.protobuf import descriptor_pb2, descriptor_pool

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="carf/tf_example.proto", package="carf_tf", syntax="proto3")

    def message(name: str, *fields: tuple[str, int, int, int, str | None]) -> Any:
        m = fdp.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            f = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = type_name
        return m

    rep, opt = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    message("BytesList", ("value", 1, F.TYPE_BYTES, rep, None))
    message("FloatList", ("value", 1, F.TYPE_FLOAT, rep, None))
    message("Int64List", ("value", 1, F.TYPE_INT64, rep, None))
    feat = message("Feature", ("bytes_list", 1, F.TYPE_MESSAGE, opt, ".carf_tf.BytesList"),
                   ("float_list", 2, F.TYPE_MESSAGE, opt, ".carf_tf.FloatList"),
                   ("int64_list", 3, F.TYPE_MESSAGE, opt, ".carf_tf.Int64List"))
    feat.oneof_decl.add(name="kind")
    for f in feat.field:
        f.oneof_index = 0
    feats = message("Features", ("feature", 1, F.TYPE_MESSAGE, rep, ".carf_tf.Features.FeatureEntry"))
    entry = feats.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=F.TYPE_STRING, label=opt)
    entry.field.add(name="value", number=2, type=F.TYPE_MESSAGE, label=opt, type_name=".carf_tf.Feature")
    message("Example", ("features", 1, F.TYPE_MESSAGE, opt, ".carf_tf.Features"))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    desc = pool.FindMessageTypeByName("carf_tf.Example")
    try:
        from google.protobuf.message_factory import GetMessageClass

        _example_cls = GetMessageClass(desc)
    except ImportError:  # pragma: no cover - protobuf < 4.21
        from google.protobuf import message_factory

        _example_cls = message_factory.MessageFactory(pool).GetPrototype(desc)
    return _example_cls


def parse_example(data: bytes, *, path: str, record: int) -> dict[str, tuple[str, Any]]:
    """The features of one serialized Example: name -> ("bytes" | "float" | "int64" | "none", values)."""
    return parse_canonical(data, path=path, record=record)[0]


def parse_canonical(data: bytes, *, path: str, record: int) -> tuple[dict[str, tuple[str, Any]], str]:
    """The features of one serialized Example and the sha256 of its canonical form (the features in key order:
    protobuf writes a map in any order, so two writers of one episode need not write the same bytes)."""
    import hashlib

    from google.protobuf.message import DecodeError

    msg = example_class()()
    try:
        msg.ParseFromString(data)
    except (DecodeError, ValueError, RuntimeError) as e:
        raise CarfError(f"record {record} is not a tf.train.Example ({type(e).__name__}: {e})", path=path,
                        hint="the shard is corrupt, or not a TFDS shard") from None
    out: dict[str, tuple[str, Any]] = {}
    for name, feat in msg.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind is None:
            out[name] = ("none", [])
        else:
            out[name] = (kind.split("_", 1)[0], getattr(feat, kind).value)
    return out, hashlib.sha256(msg.SerializeToString(deterministic=True)).hexdigest()


def encode_example(features: dict[str, tuple[str, Any]]) -> bytes:
    """A serialized Example from name -> ("bytes" | "float" | "int64", values) (for tests and tools)."""
    msg = example_class()()
    for name, (kind, values) in features.items():
        getattr(msg.features.feature[name], f"{kind}_list").value.extend(values)
    return msg.SerializeToString(deterministic=True)
