"""`carf inspect FILE.db3 / FILE.bag`: the same per-topic table as for MCAP (schema, encoding, message count, rate,
duration; field paths with type and min .. max over a sample), so the draft mapping reads both the same way.

The times come from one pass over every message record, nothing decoded; values from at most ``SAMPLE`` messages
per topic spread over the bag (one for an image topic). A ``.db3`` without message definitions is decoded with
``DEFAULT_TYPESTORE`` and says so (``notes``); the draft then names that typestore, marked CHECK.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_data.ingest.sources import fields as F
from carf_data.ingest.sources import rosbag_file as R
from carf_data.ingest.sources.mcap_inspect import SAMPLE, _is_image, _stats

DEFAULT_TYPESTORE = "ros2_humble"  # the last ROS 2 LTS whose .db3 bags carry no definitions


def inspect_file(path: Path, typestore: str | None = None) -> dict[str, Any]:
    notes: dict[str, Any] = {}
    try:
        with R.corrupt(path, ""):
            try:
                bag = R.RosbagFile(path, typestore)
            except CarfError as e:
                if typestore is not None or "no message definitions" not in e.message:
                    raise
                bag = R.RosbagFile(path, DEFAULT_TYPESTORE)
                notes["typestore"] = (f"the bag carries no message definitions: decoded with {DEFAULT_TYPESTORE} "
                                      "(set [source] typestore to the distro it was recorded with)")
            try:
                return {"format": "rosbag", "path": str(path), **_inspect_open(bag), "metadata": {}, "notes": notes,
                        "typestore": DEFAULT_TYPESTORE if notes else None}
            finally:
                bag.close()
    except CarfError:
        raise
    except Exception as e:  # noqa: BLE001 - the boundary of untrusted bytes (as in ingest.read_unit)
        raise CarfError(f"not a readable bag ({type(e).__name__}: {e})", path=str(path),
                        hint="the file is probably corrupt") from None


def _inspect_open(bag: R.RosbagFile) -> dict[str, Any]:
    schema_of = {t: bag.schema_name(t) for t in bag.topics}
    times: dict[str, list[int]] = {t: [] for t in bag.topics}
    counts = {t: bag.count(t) for t in bag.topics}
    kept: dict[str, list[tuple[int, bytes]]] = {t: [] for t in bag.topics}
    channel_topic = {cid: ch.topic for cid, ch in bag.channel.items()}
    for conn, t, raw in bag.any.messages():
        topic = channel_topic[conn.id]
        ts = times[topic]
        limit = 1 if _is_image(schema_of[topic]) else SAMPLE
        stride = max(1, -(-counts.get(topic, 0) // limit))
        if len(ts) % stride == 0 and len(kept[topic]) < limit:
            kept[topic].append((int(t), bytes(raw)))
        ts.append(int(t))
    topics = []
    for topic in sorted(bag.topics):
        ch = bag.topics[topic]
        tt = np.sort(np.asarray(times[topic], np.int64))
        image = _is_image(schema_of[topic])
        entry: dict[str, Any] = {"topic": topic, "schema": schema_of[topic],
                                 "encoding": "ros1" if bag.path.suffix.lower() == ".bag" else "cdr",
                                 "messages": int(len(tt)), "rate_hz": F.rate_hz(tt),
                                 "duration_s": float((tt[-1] - tt[0]) / 1e9) if len(tt) else None,
                                 "sampled": 0, "image": image, "fields": [], "stats": [], "note": None}
        try:
            dec = bag.decoder(ch.id)
            samples = [(t, dec(data)) for t, data in kept[topic]]
        except CarfError as e:
            entry["note"] = e.message
            samples = []
        except R.read_errors() as e:  # one topic that does not decode must not hide the others
            entry["note"] = f"its messages do not decode ({type(e).__name__}: {e})"
            samples = []
        entry["sampled"] = len(samples)
        if samples:
            first = samples[0][1]
            entry["fields"] = [(f"{topic}.{p}" if p else topic, d) for p, d in F.field_paths(first)]
            if not image:
                entry["sample_times"] = [int(ts) for ts, _ in samples]
                entry["stats"] = _stats(topic, first, [m for _, m in samples])
        elif entry["note"] is None:
            entry["note"] = "no messages"
        topics.append(entry)
    return {"topics": topics}
