"""`carf inspect` over many files: files that hold the same topics (or keys) summed up as one, and the
data-quality problems a mapping should not be written on without a look.

- **groups**: files of one format with the same topics and schemas (MCAP) or the same keys (HDF5,
  LeRobot) merge into one summary: messages and durations as ranges over the files, the rate as the
  median, each field's min / max over all of them;
- **flags**: a numeric field with one value in every sampled message of every file (all-zero joint
  efforts, a command that was never recorded), and a topic whose log times span far more than its
  messages can (a static transform stamped 0 beside the wall clock gives 2e-09 Hz).
"""

from __future__ import annotations

from typing import Any

import numpy as np

MAX_PLAUSIBLE_SPAN_S = 86_400.0  # a recording spanning more than a day: some log times are 0 or another clock
MIN_PLAUSIBLE_HZ = 1e-3  # fewer than one message in 17 minutes, over more than one message


def _signature(info: dict[str, Any]) -> tuple:
    if "topics" in info:
        return info["format"], tuple(sorted((t["topic"], t["schema"]) for t in info["topics"]))
    return info["format"], tuple(sorted(k for k, _ in info.get("fields", [])))


def _merge_stats(stats: list[dict[str, Any]]) -> dict[str, Any]:
    out = dict(stats[0])
    out.pop("values", None)
    out["count"] = sum(s.get("count", 0) for s in stats)
    for k, f in (("min", min), ("max", max)):
        vs = [s[k] for s in stats if k in s]
        if vs:
            out[k] = f(vs)
    lens = [s["len"] for s in stats if s.get("len")]
    if lens:
        out["len"] = [min(x[0] for x in lens), max(x[1] for x in lens)]
    out.pop("element_min", None)
    out.pop("element_max", None)
    return out


def _merge(group: list[dict[str, Any]]) -> dict[str, Any]:
    """One info standing for files with the same topics / keys (``files``: their paths)."""
    first = group[0]
    merged: dict[str, Any] = {**first, "files": [i["path"] for i in group]}
    if "topics" in first:
        topics = []
        for t0 in first["topics"]:
            same = [t for i in group for t in i["topics"] if t["topic"] == t0["topic"]]
            msgs = [t["messages"] for t in same]
            rates = [t["rate_hz"] for t in same if t.get("rate_hz")]
            durs = [t["duration_s"] for t in same if t.get("duration_s") is not None]
            by_path: dict[str, list[dict[str, Any]]] = {}
            for t in same:
                for s in t.get("stats", []):
                    by_path.setdefault(s["path"], []).append(s)
            topics.append({**t0, "messages": [min(msgs), max(msgs)], "rate_hz": float(np.median(rates)) if rates else None,
                           "duration_s": [min(durs), max(durs)] if durs else None,
                           "stats": [_merge_stats(v) for v in by_path.values()],
                           "note": next((t["note"] for t in same if t.get("note")), None)})
        merged["topics"] = topics
        merged["metadata"] = {k: v for i in group for k, v in i.get("metadata", {}).items()}
    else:
        by_path = {}
        for i in group:
            for s in i.get("stats", []):
                by_path.setdefault(s["path"], []).append(s)
        merged["stats"] = [_merge_stats(v) for v in by_path.values()]
    return merged


def groups(infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The files' infos with those of the same topics / keys merged (a single file stays as it is), in the
    order of their first file."""
    by: dict[tuple, list[dict[str, Any]]] = {}
    for info in infos:
        by.setdefault(_signature(info), []).append(info)
    return [g[0] if len(g) == 1 else _merge(g) for g in by.values()]


def _stats(info: dict[str, Any]) -> list[dict[str, Any]]:
    if "topics" in info:
        return [s for t in info["topics"] for s in t.get("stats", [])]
    return list(info.get("stats", []))


def flags(infos: list[dict[str, Any]]) -> list[str]:
    """Data-quality problems over all the files: constant numeric fields and topics with absurd time spans."""
    out = []
    consts: dict[str, list[dict[str, Any]]] = {}
    for info in infos:
        for s in _stats(info):
            consts.setdefault(s["path"], []).append(s)
    for path, stats in consts.items():
        if any(str(s.get("type", "")).startswith("bool") for s in stats):
            continue  # a flag that never changes is common (failure = false); not a sensor
        lo = [s["min"] for s in stats if "min" in s]
        hi = [s["max"] for s in stats if "max" in s]
        n = sum(s.get("count", 0) for s in stats)
        if lo and len(lo) == len(stats) and min(lo) == max(hi) and n >= 2:
            out.append(f"{path} is {min(lo):.6g} in every sampled message ({n} in {len(stats)} file(s)): a constant "
                       "field (a sensor that is not streamed, a command never recorded?) tells the scorer and the "
                       "policy nothing")
    seen: set[str] = set()
    for info in infos:
        for t in info.get("topics", []):
            rate, dur, n = t.get("rate_hz"), t.get("duration_s"), t.get("messages", 0)
            if t["topic"] in seen or not dur or n < 2:
                continue
            if dur > MAX_PLAUSIBLE_SPAN_S or (rate is not None and rate < MIN_PLAUSIBLE_HZ):
                seen.add(t["topic"])
                out.append(f"{t['topic']}: {n} messages whose log times span {dur:.3g} s ({dur / 86_400:.3g} days) "
                           f"give {rate:.2g} Hz (first in {info['path']}): some messages are stamped 0 or by another "
                           "clock (a static transform?); do not clock on it or map its fields without checking")
    return out
