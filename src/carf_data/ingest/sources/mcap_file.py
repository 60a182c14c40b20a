"""An open MCAP file: its summary, the CRC and index checks before any byte is trusted, one cached decoder
per channel (``mcap_ros2``, ``mcap_protobuf`` and JSON), and what a corrupt file raises. Shared by the reader
(``mcap``) and ``carf inspect`` (``mcap_inspect``).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import mcap_check, unreadable


class JsonDecoderFactory:
    """Decodes ``json`` message encoding (any schema encoding: jsonschema or none)."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def factories() -> list[Any]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    return [Ros2Factory(), ProtobufFactory(), JsonDecoderFactory()]


def read_errors() -> tuple[type[BaseException], ...]:
    """What a corrupt or truncated file raises inside the mcap reader and decoders."""
    from mcap.exceptions import McapError

    # KeyError: a message naming a channel the summary lacks; OverflowError / MemoryError: a mangled length.
    errs: list[type[BaseException]] = [McapError, struct.error, EOFError, ValueError, IndexError, OSError,
                                       UnicodeDecodeError, KeyError, OverflowError, MemoryError]
    try:
        import zstandard

        errs.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover - mcap depends on zstandard
        pass
    try:
        from google.protobuf.message import DecodeError

        errs.append(DecodeError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


def corrupt(path: Path, episode: str) -> AbstractContextManager[None]:
    """What a truncated or corrupt file raises inside the reader and decoders, as one CarfError."""
    return unreadable(path, episode, read_errors, "MCAP file")


class McapFile:
    """An open MCAP file with its summary and one cached decoder per channel."""

    def __init__(self, path: Path):
        from mcap.reader import make_reader

        self.path = path
        self._f = open(path, "rb")
        try:
            mcap_check.check_crcs(self._f, path)  # before parsing anything: corrupt bytes never reach a table
            self._f.seek(0)
            self.reader = make_reader(self._f, validate_crcs=True)  # each chunk's CRC, as it is read
            self.summary = self.reader.get_summary()
            if self.summary is None:
                raise CarfError("MCAP file has no summary section (truncated, or still being written)",
                                path=str(path), hint="re-record it or recover it with `mcap recover`")
            mcap_check.check_chunk_index(self.summary, path)
        except BaseException:
            self._f.close()  # a corrupt file among thousands must not leave its handle open
            raise
        self.factories: list[Any] | None = None  # made on the first decoder asked for (protobuf's import: ~0.03 s)
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self.topics = {c.topic: c for c in self.summary.channels.values()}

    def close(self) -> None:
        self._f.close()

    @property
    def stream(self) -> Any:
        """The open file (seekable), for readers of its records (``mcap_chunks``)."""
        return self._f

    def read_messages(self, topics: set[str]) -> Any:
        """Every message of ``topics``, in file order, as columns (``mcap_chunks.Messages``)."""
        from carf_data.ingest.sources import mcap_chunks

        return mcap_chunks.read_messages(self._f, self.reader, self.summary, topics)

    def topic_of(self, channel_id: int) -> str:
        return self.summary.channels[channel_id].topic

    def ros2_schema(self, channel_id: int) -> tuple[str, str] | None:
        """(type name, .msg definition text) of a CDR channel with a ros2msg schema (what ``cdr_fast`` reads),
        else None."""
        ch = self.summary.channels[channel_id]
        schema = self.summary.schemas.get(ch.schema_id)
        if ch.message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
            return None
        try:
            return schema.name, schema.data.decode()
        except UnicodeDecodeError:
            return None

    def schema_name(self, topic: str) -> str:
        ch = self.topics[topic]
        s = self.summary.schemas.get(ch.schema_id)
        return s.name if s else "(no schema)"

    def count(self, topic: str) -> int | None:
        stats = self.summary.statistics
        if stats is None:
            return None
        return stats.channel_message_counts.get(self.topics[topic].id, 0)

    def decoder(self, channel_id: int) -> Callable[[bytes], Any]:
        dec = self._decoders.get(channel_id)
        if dec is None:
            ch = self.summary.channels[channel_id]
            schema = self.summary.schemas.get(ch.schema_id)
            if self.factories is None:
                self.factories = factories()
            for fac in self.factories:
                try:
                    dec = fac.decoder_for(ch.message_encoding, schema)
                except Exception as e:  # noqa: BLE001 - a schema's text is the file's bytes; parsers raise many types
                    raise CarfError(f"topic {ch.topic}: its schema {schema.name if schema else None!r} does not parse "
                                    f"({type(e).__name__}: {e})", path=str(self.path), hint=mcap_check.HINT) from None
                if dec is not None:
                    break
            if dec is None:
                raise CarfError(
                    f"topic {ch.topic}: no decoder for message encoding {ch.message_encoding!r} "
                    f"(schema {schema.name if schema else None!r})", path=str(self.path),
                    hint="carf decodes ROS 2 (cdr), protobuf and json channels",
                )
            self._decoders[channel_id] = dec
        return dec

    def topic_list(self) -> str:
        return ", ".join(f"{t} ({self.schema_name(t)})" for t in sorted(self.topics))
