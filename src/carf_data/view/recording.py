"""Where a recording goes before its file: a `RecordingStream` into memory, or chunks (`ChunkRecording`)."""

from __future__ import annotations

from pathlib import Path

import rerun as rr


def stream_recording(app: str, recording_id: str, name: str) -> tuple[rr.RecordingStream, rr.MemoryRecording]:
    rec = rr.RecordingStream(app, recording_id=recording_id)
    mem = rec.memory_recording()
    rec.send_recording_name(name)
    return rec, mem


_SHARED_CHUNKS: dict[tuple[str, int], tuple[rr.AsComponents, rr.chunk.Chunk]] = {}


def log_shared(rec, entity_path: str, archetype: rr.AsComponents) -> None:
    if isinstance(rec, ChunkRecording):
        rec.log_shared(entity_path, archetype)
    else:
        rec.log(entity_path, archetype, static=True)


class ChunkRecording:
    """A recording built as chunks and written with `ChunkStore.write_rrd`: the two calls of
    `RecordingStream` that the viewer uses (`send_columns`, static `log`), without a stream.

    Why: each `RecordingStream` keeps about as much memory as it was sent until the process exits
    (1.7 MB per sample-sized episode), so a thousand episodes would hold gigabytes. Chunks go away
    with the file written."""

    def __init__(self, name: str):
        self.chunks: list[rr.chunk.Chunk] = []
        self.log("/__properties", rr.archetypes.RecordingInfo(name=name), static=True)

    def send_columns(self, entity_path: str, indexes, columns) -> None:
        self.chunks.append(rr.chunk.Chunk.from_columns(entity_path, indexes, list(columns)))

    def log(self, entity_path: str, archetype: rr.AsComponents, static: bool = True) -> None:
        if not static:
            raise ValueError("ChunkRecording logs static data only; use send_columns for the rest")
        batches = archetype.as_component_batches()
        # One row holding all instances of each component.
        self.chunks.append(rr.chunk.Chunk.from_columns(
            entity_path, [], [b.partition([len(b.as_arrow_array())]) for b in batches]))

    def log_shared(self, entity_path: str, archetype: rr.AsComponents) -> None:
        """Static data that every recording of a view shares (styles, histogram): built into a chunk once."""
        key = (entity_path, id(archetype))
        hit = _SHARED_CHUNKS.get(key)
        if hit is None or hit[0] is not archetype:
            if len(_SHARED_CHUNKS) > 512:  # a long-lived process making many views: start over
                _SHARED_CHUNKS.clear()
            self.log(entity_path, archetype)
            _SHARED_CHUNKS[key] = hit = (archetype, self.chunks.pop())
        self.chunks.append(hit[1])

    def write(self, path: Path, application_id: str, recording_id: str) -> None:
        rr.chunk.ChunkStore.from_chunks(self.chunks).write_rrd(path, application_id=application_id,
                                                               recording_id=recording_id)


def log_static(rec: rr.RecordingStream, parts: list[tuple[str, rr.AsComponents]]) -> None:
    for path, archetype in parts:
        log_shared(rec, path, archetype)
