"""An open ROS bag (``.bag``, ``.db3``) through rosbags' ``AnyReader``, shaped like ``McapFile`` (topics, schema
names, one decoder per connection, messages in the bag's order) so that the MCAP reader's message loop and
``carf inspect`` read it the same way; what a corrupt bag raises; the typestore a ``.db3`` without message
definitions is read with. Shared by the reader (``rosbag``) and ``carf inspect`` (``rosbag_inspect``).
"""


from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import unreadable

SUFFIXES = (".bag", ".db3")
EXTRA = "formats"
NO_CHECKSUM = ("cannot be checked for corruption: {kind} carries no checksum, so a flipped or lost byte in it goes "
               "undetected")


def require() -> Any:
    """The rosbags package, or a CarfError naming the extra that installs it."""
    try:
        import rosbags.highlevel  # noqa: F401
        import rosbags.typesys
    except ImportError:
        raise CarfError("reading ROS bags (.bag, .db3) needs the `rosbags` package",
                        hint=f"pip install 'carf[{EXTRA}]'") from None
    return rosbags


def typestore_names() -> tuple[str, ...]:
    """The typestore names ``[source] typestore`` accepts (rosbags' ``Stores``)."""
    from rosbags.typesys import Stores

    return tuple(s.value for s in Stores if s.value != "empty")


def read_errors() -> tuple[type[BaseException], ...]:
    """What a corrupt or truncated bag makes rosbags, SQLite and the deserialisers raise."""
    import struct

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errs: list[type[BaseException]] = [AnyReaderError, Reader1Error, Reader2Error, SerdeError, TypesysError,
                                       struct.error, EOFError, ValueError, IndexError, OSError, UnicodeDecodeError,
                                       KeyError, OverflowError, MemoryError, TypeError, AttributeError,
                                       AssertionError]  # rosbags asserts on a definition's shape
    try:
        import apsw

        errs.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    for mod, name in (("lz4.frame", "LZ4FrameError"), ("zstandard", "ZstdError"), ("bz2", "BZ2Decompressor")):
        try:
            obj = getattr(__import__(mod, fromlist=[name]), name)
            if isinstance(obj, type) and issubclass(obj, BaseException):
                errs.append(obj)
        except (ImportError, AttributeError):
            pass
    return tuple(errs)


def kind_of(path: Path) -> str:
    return "a ROS 1 .bag" if path.suffix.lower() == ".bag" else "a rosbag2 SQLite .db3"


def corrupt(path: Path, episode: str) -> AbstractContextManager[None]:
    """What a truncated or corrupt bag raises inside rosbags, as one CarfError naming the file."""
    return unreadable(path, episode, read_errors, f"{kind_of(path)[2:]} file")


def bag_folder(path: Path) -> Path | None:
    """The rosbag2 folder a .db3 belongs to (``metadata.yaml`` beside it), else None."""
    return path.parent if path.suffix.lower() == ".db3" and (path.parent / "metadata.yaml").is_file() else None


def storage_files(folder: Path) -> list[str]:
    """The storage files ``metadata.yaml`` lists (``relative_file_paths``), by a plain-text read (no YAML parse
    of an untrusted file just to find units)."""
    try:
        text = (folder / "metadata.yaml").read_text(errors="replace")
    except OSError:
        return []
    m = re.search(r"relative_file_paths:\s*\n((?:\s*-\s*.+\n?)+)", text)
    return [x.strip().strip("'\"") for x in re.findall(r"-\s*(.+)", m.group(1))] if m else []


@dataclass(frozen=True)
class _Channel:
    id: int
    topic: str


@dataclass(frozen=True)
class _Message:
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


class _Messages:
    """What ``McapSource._read_open`` asks of ``McapFile.reader``: the messages, and (no) metadata records."""

    def __init__(self, bag: RosbagFile):
        self._bag = bag

    def iter_messages(self, topics: list[str], log_time_order: bool = False) -> Iterator[tuple[None, _Channel, _Message]]:
        want = set(topics)
        conns = [c for c in self._bag.any.connections if c.topic in want]
        if not conns:
            return
        for conn, t, raw in self._bag.any.messages(connections=conns):
            yield None, self._bag.channel[conn.id], _Message(int(t), int(t), 0, bytes(raw))

    def iter_metadata(self) -> Iterator[Any]:
        return iter(())  # bags have no metadata records: labels come from the csv or the path


class RosbagFile:
    """An open bag, shaped like ``McapFile`` for the MCAP reader's message loop and for ``carf inspect``."""

    def __init__(self, path: Path, typestore: str | None):
        require()
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        folder = bag_folder(path)
        multi = folder is not None and len(storage_files(folder)) > 1
        store = None
        if typestore is not None:
            try:
                store = get_typestore(Stores(typestore))
            except ValueError:
                raise CarfError(f"[source] typestore {typestore!r} is not a rosbags typestore",
                                hint=f"use one of {', '.join(typestore_names())}") from None
        self.any = AnyReader([folder if multi else path], default_typestore=store)
        try:
            self.any.open()
        except read_errors() as e:
            if "no type definitions" in str(e):
                raise CarfError(
                    "this bag carries no message definitions (a .db3 recorded before ROS 2 Iron)", path=str(path),
                    hint='name the ROS distro it was recorded with in the mapping: [source] typestore = "ros2_humble" '
                         f"(one of {', '.join(typestore_names())})") from None
            raise
        self.channel = {c.id: _Channel(c.id, c.topic) for c in self.any.connections}
        self._msgtype = {c.id: c.msgtype for c in self.any.connections}
        self.topics = {c.topic: self.channel[c.id] for c in self.any.connections}
        self.reader = _Messages(self)

    def close(self) -> None:
        if self.any.stack is not None:
            self.any.close()

    def schema_name(self, topic: str) -> str:
        return self._msgtype[self.topics[topic].id]

    def count(self, topic: str) -> int:
        return sum(c.msgcount for c in self.any.connections if c.topic == topic)

    def decoder(self, channel_id: int) -> Callable[[bytes], Any]:
        msgtype = self._msgtype[channel_id]
        if msgtype not in self.any.typestore.types:
            raise CarfError(f"topic {self.channel[channel_id].topic}: message type {msgtype} is not defined in the "
                            "bag or the typestore", path=str(self.path),
                            hint="name the typestore of the distro it was recorded with ([source] typestore)")
        des = self.any.deserialize
        return lambda data: des(data, msgtype)

    def topic_list(self) -> str:
        return ", ".join(f"{t} ({self.schema_name(t)})" for t in sorted(self.topics))

    def read_messages(self, topics: set[str]) -> Any:
        """Every message of ``topics`` in the bag's order, as columns (``mcap_chunks.Messages``); a bag keeps one
        time per message (log and publish time alike) and no sequence: a message's number in the bag stands in."""
        from carf_data.ingest.sources.mcap_chunks import Messages

        conns = [c for c in self.any.connections if c.topic in topics]
        heads: list[tuple[int, int, int, int]] = []
        datas: list[bytes] = []
        if conns:
            for i, (conn, t, raw) in enumerate(self.any.messages(connections=conns)):
                heads.append((conn.id, i, int(t), int(t)))
                datas.append(bytes(raw))
        return Messages.from_rows(heads, datas)

    def topic_of(self, channel_id: int) -> str:
        return self.channel[channel_id].topic

    def ros2_schema(self, channel_id: int) -> tuple[str, str] | None:
        return None  # decoded message by message through rosbags' own deserialiser (``decoder``)
