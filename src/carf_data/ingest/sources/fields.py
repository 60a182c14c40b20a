"""Field paths and time alignment, shared by every source format.

A field path names one value inside a decoded message (or an HDF5 group, or a Parquet row)::

    /joint_states.position          the whole `position` array of topic /joint_states
    /gripper/joint_states.position[0]   one element
    /array_topic.float64_values[0:3]    a slice (Python semantics, negative indices allowed)
    /ee_pose.pose.position.x        nested messages
    /robot.joints[2].angle          an element of an array of messages, then a field of it

For MCAP the topic is the longest topic of the file that prefixes the spec (followed by a dot);
HDF5 and LeRobot use the same syntax with a dataset key / column name in place of the topic.

Alignment: one topic drives the step clock; every other topic is joined *as of* each step time
(the latest message at or before it, polars ``join_asof`` backward) with a tolerance of
``max_staleness``. A step with no message that fresh is an error naming file, topic, step and staleness.
The one exception is the leading edge: a step before a topic's first message takes that message when it
arrives within ``max_staleness`` (recorders start their topics a few milliseconds apart).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError, MappingMismatch

_SEGMENT = re.compile(r"([A-Za-z_][\w-]*)((?:\[[^\]]*\])*)")
_INDEX = re.compile(r"\[([^\]]*)\]")


@dataclass(frozen=True)
class Index:
    """One ``[i]`` or ``[a:b]`` selector."""

    start: int | None
    stop: int | None = None
    is_slice: bool = False

    def apply(self, value: Any) -> Any:
        return value[slice(self.start, self.stop)] if self.is_slice else value[self.start]

    def __str__(self) -> str:
        if not self.is_slice:
            return f"[{self.start}]"
        return f"[{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}]"


@dataclass(frozen=True)
class Segment:
    name: str
    indices: tuple[Index, ...] = ()


def _parse_index(text: str, spec: str) -> Index:
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return Index(int(a) if a.strip() else None, int(b) if b.strip() else None, True)
        return Index(int(text))
    except ValueError:
        raise CarfError(f"bad index [{text}] in field path {spec!r}", hint="use [i] or [start:stop] with integers") from None


def check_indices(spec: str) -> None:
    """The ``[...]`` selectors of a field path parse (checked once, when the mapping is read, rather than failing
    the same way in every file)."""
    if spec.count("[") != spec.count("]"):
        raise CarfError(f"bad field path {spec!r}: unbalanced [ ]", hint="write e.g. /topic.field.sub[0:3]")
    for text in re.findall(r"\[([^\[\]]*)\]", spec):
        _parse_index(text, spec)


def parse_path(path: str, spec: str | None = None) -> tuple[Segment, ...]:
    """Parse ``a.b[0].c[1:3]`` (the part after the topic) into segments. Empty path: the message itself."""
    spec = spec or path
    if not path:
        return ()
    segments = []
    for raw in path.split("."):
        m = _SEGMENT.fullmatch(raw)
        if not m:
            raise CarfError(f"bad field path {spec!r} (at {raw!r})", hint="write e.g. /topic.field.sub[0:3]")
        segments.append(Segment(m.group(1), tuple(_parse_index(t, spec) for t in _INDEX.findall(m.group(2)))))
    return tuple(segments)


def split_topic(spec: str, topics: Sequence[str]) -> tuple[str, str] | None:
    """Split ``<topic>.<path>`` using the topics that exist: the longest topic that prefixes ``spec``."""
    best = None
    for t in topics:
        if (spec == t or spec.startswith(t + ".") or spec.startswith(t + "[")) and (best is None or len(t) > len(best)):
            best = t
    if best is None:
        return None
    rest = spec[len(best):]
    return best, rest[1:] if rest.startswith(".") else rest


def guess_topic(spec: str) -> str:
    """The topic a spec names when it is absent from the file (for the error message)."""
    return spec.split(".", 1)[0]


def _field_names(obj: Any) -> list[str]:
    """The field names a decoded value has (ROS 2 message, protobuf message, dict, numpy record)."""
    if isinstance(obj, dict):
        return sorted(obj)
    slots = getattr(type(obj), "__slots__", None)
    if slots:
        return [s for s in slots if not s.startswith("_")]
    desc = getattr(obj, "DESCRIPTOR", None)
    if desc is not None and hasattr(desc, "fields"):
        return [f.name for f in desc.fields]
    if hasattr(obj, "__dict__"):
        return [k for k in vars(obj) if not k.startswith("_")]
    return []


def _get(obj: Any, name: str) -> Any:
    if isinstance(obj, dict):
        return obj[name]
    if name not in _field_names(obj):
        raise KeyError(name)
    return getattr(obj, name)


def make_getter(segments: tuple[Segment, ...]) -> Callable[[Any], Any]:
    """A function msg -> value following ``segments``. Raises KeyError/IndexError/TypeError on a miss."""

    # The common shapes get a closure with no loop (this runs once per message per field).
    if len(segments) == 1 and not segments[0].indices:
        name = segments[0].name
        return lambda m: m[name] if isinstance(m, dict) else getattr(m, name)
    if len(segments) == 1 and len(segments[0].indices) == 1 and not segments[0].indices[0].is_slice:
        name, i = segments[0].name, segments[0].indices[0].start
        return lambda m: (m[name] if isinstance(m, dict) else getattr(m, name))[i]

    def _getter(msg: Any) -> Any:
        v = msg
        for seg in segments:
            v = v[seg.name] if isinstance(v, dict) else getattr(v, seg.name)
            for ix in seg.indices:
                v = ix.apply(v)
        return v

    return _getter


def check_path(sample: Any, segments: tuple[Segment, ...], *, spec: str, path: str, topic: str) -> None:
    """Walk ``segments`` on one sample message and raise a CarfError listing the fields there are."""
    v = sample
    walked = topic
    for seg in segments:
        try:
            v = _get(v, seg.name)
        except (KeyError, AttributeError, TypeError):
            fields = _field_names(v)
            raise MappingMismatch(
                f"field {seg.name!r} not found in {walked} (mapping {spec!r}); fields there: "
                f"{', '.join(fields) if fields else '(none: not a message)'}",
                path=path,
                hint="run `carf inspect FILE` to list field paths",
            ) from None
        walked = f"{walked}.{seg.name}"
        for ix in seg.indices:
            try:
                v = ix.apply(v)
            except (IndexError, TypeError, KeyError):
                n = len(v) if hasattr(v, "__len__") else None
                raise MappingMismatch(
                    f"index {ix} out of range for {walked} (length {n}) in mapping {spec!r}",
                    path=path, hint="check the index against `carf inspect FILE`",
                ) from None
            walked += str(ix)


def field_paths(obj: Any, prefix: str = "", depth: int = 0, max_items: int = 200) -> list[tuple[str, str]]:
    """Every field path of a decoded sample and a short type/shape description (for `carf inspect`)."""
    out: list[tuple[str, str]] = []

    def walk(v: Any, p: str, d: int) -> None:
        if len(out) >= max_items:
            return
        names = _field_names(v) if not isinstance(v, (str, bytes, bytearray, int, float, bool)) else []
        if names and d < 8:
            for n in names:
                try:
                    child = _get(v, n)
                except (KeyError, AttributeError):
                    continue
                walk(child, f"{p}.{n}" if p else n, d + 1)
            return
        out.append((p, describe(v)))
        # An array of messages: show the first element's fields as p[0].<field>.
        if isinstance(v, (list, tuple)) and v and _field_names(v[0]) and d < 8:
            walk(v[0], f"{p}[0]", d + 1)

    walk(obj, prefix, depth)
    return out


def describe(v: Any) -> str:
    if isinstance(v, (bytes, bytearray, memoryview)):
        return f"bytes[{len(v)}]"
    if isinstance(v, str):
        return "string"
    if isinstance(v, bool):
        return "bool"
    if isinstance(v, int):
        return "int"
    if isinstance(v, float):
        return "float"
    if isinstance(v, np.ndarray):
        return f"{v.dtype}{list(v.shape)}"
    if hasattr(v, "__len__"):
        kinds = {describe(x) for x in list(v)[:4]} if len(v) else set()
        inner = kinds.pop() if len(kinds) == 1 else "any"
        return f"{inner}[{len(v)}]"
    return type(v).__name__


def stack_values(values: list[Any], *, spec: str, path: str, episode: str) -> np.ndarray:
    """Stack the per-message values of one field into a float64 array (n, d); scalars give d = 1.

    One numpy call over all messages; a vector whose length changes is a CarfError naming the step."""
    if not values:
        return np.zeros((0, 0), np.float64)
    first = values[0]
    if isinstance(first, (bytes, bytearray)):
        values = [np.frombuffer(v, np.uint8) for v in values]
        first = values[0]
    if np.ndim(first) == 0:
        try:
            return np.asarray(values, np.float64).reshape(-1, 1)
        except (TypeError, ValueError):
            raise CarfError(f"field {spec!r} is not numeric (got {describe(first)})", path=path, episode=episode) from None
    lengths = np.fromiter((len(v) for v in values), np.int64, len(values))
    if (lengths != lengths[0]).any():
        i = int(np.argmax(lengths != lengths[0]))
        raise CarfError(
            f"vector {spec!r} changes length within the episode: {lengths[0]} at message 0, {lengths[i]} at message {i}",
            path=path, episode=episode, hint="map a fixed slice, e.g. field[0:N]",
        )
    try:
        return np.asarray(values, np.float64).reshape(len(values), -1)
    except (TypeError, ValueError):
        raise CarfError(f"field {spec!r} is not numeric (got {describe(first)})", path=path, episode=episode) from None


def align_asof(step_times: np.ndarray, topic_times: np.ndarray, max_staleness_ns: int, *, topic: str, path: str,
               episode: str) -> np.ndarray:
    """Index of the message of ``topic`` each step uses: the latest at or before the step time.

    What polars ``join_asof`` (backward, ``tolerance = max_staleness``) gives, the last of equal times included,
    with one ``np.searchsorted`` (the polars frames cost ~1 ms a topic and file; issue 30,
    ``tests/test_ingest_fields.py`` compares both); a step left without a match is a CarfError naming the step and
    how stale the freshest message was. ``topic_times`` must be sorted."""
    steps, msgs = step_times.astype(np.int64), topic_times.astype(np.int64)
    at = np.searchsorted(msgs, steps, side="right") - 1
    fresh = at >= 0
    fresh[fresh] = steps[fresh] - msgs[at[fresh]] <= int(max_staleness_ns)
    idx = np.where(fresh, at, np.nan)
    # Recorders start topics a few ms apart: steps before a topic's first message take that first
    # message when it comes within max_staleness (the only forward look).
    lead = np.isnan(idx) & (step_times < topic_times[0]) & (topic_times[0] - step_times <= max_staleness_ns)
    idx[lead] = 0
    if np.isnan(idx).any():
        step = int(np.flatnonzero(np.isnan(idx))[0])
        prev = np.searchsorted(topic_times, step_times[step], side="right") - 1
        staleness = (
            f"the latest message is {(step_times[step] - topic_times[prev]) / 1e6:.1f} ms old"
            if prev >= 0 else f"the first message comes {(topic_times[0] - step_times[step]) / 1e6:.1f} ms after it"
        )
        raise CarfError(
            f"topic {topic} has no message within {max_staleness_ns / 1e6:g} ms of step {step} ({staleness})",
            path=path, episode=episode, hint="raise [clock] max_staleness_ms or map a faster topic",
        )
    return idx.astype(np.int64)


def jump_back(times: Sequence[int] | np.ndarray) -> tuple[int, int] | None:
    """(index, size in ns) of the largest step back of a topic's times in recording order, or None if they never
    go back: a clock that jumps back (a recorder whose system clock was set back) leaves steps out of order."""
    t = np.asarray(times, np.int64)
    if len(t) < 2:
        return None
    d = np.diff(t)
    i = int(np.argmin(d))
    return (i + 1, int(-d[i])) if d[i] < 0 else None


def describe_jump(topic: str, times: Sequence[int] | np.ndarray, *, clock: bool) -> str | None:
    """'clock topic T jumps back 1000.0 ms at step 15' (or '... topic T ... at message 15'), or None."""
    jump = jump_back(times)
    if jump is None:
        return None
    at, size = jump
    amount = f"{size / 1e6:.1f} ms" if size >= 100_000 else f"{size / 1e3:.1f} µs"
    return f"{'clock topic' if clock else 'topic'} {topic} jumps back {amount} at {'step' if clock else 'message'} {at}"


CLOCK_RATE_TOLERANCE = 1.25  # a clock this much faster than the action topic repeats each command


def rate_hz(times: Sequence[int] | np.ndarray) -> float | None:
    """Messages per second over a topic's span ((n - 1) / (last - first)), None under two messages."""
    t = np.asarray(times, np.int64)
    if len(t) < 2:
        return None
    span = int(t.max()) - int(t.min())
    return (len(t) - 1) / (span / 1e9) if span > 0 else None


def clock_faster(clock: str, action_topic: str, times: dict[str, Any]) -> str | None:
    """A warning when the clock topic runs faster than the action topic (each command then spans several
    steps, and the defaults were chosen for one step per command), else None."""
    if clock == action_topic:
        return None
    rc, ra = rate_hz(times.get(clock, ())), rate_hz(times.get(action_topic, ()))
    if rc is None or ra is None or rc <= CLOCK_RATE_TOLERANCE * ra:
        return None
    return (f"clock topic {clock} runs at {rc:.1f} Hz, faster than the action topic {action_topic} ({ra:.1f} Hz): "
            f"each command repeats over ~{rc / ra:.1f} steps (set [clock] topic = \"{action_topic}\" in the mapping "
            "to take one step per command)")


def frame_steps(step_times: np.ndarray, frame_times: np.ndarray) -> np.ndarray:
    """Step of each frame: the latest step at or before the frame time (-1 for frames before step 0)."""
    return np.searchsorted(step_times, frame_times, side="right").astype(np.int64) - 1


def parse_indices(rest: str, spec: str) -> tuple[Index, ...]:
    """The ``[i]`` / ``[a:b]`` selectors after a column or dataset key (HDF5, LeRobot: no nested fields)."""
    if not rest:
        return ()
    if "".join(f"[{t}]" for t in _INDEX.findall(rest)) != rest:
        raise CarfError(f"bad field path {spec!r}: after the key only [i] or [start:stop] may follow",
                        hint='e.g. "actions[-1]" or "obs/robot0_joint_pos[0:7]"')
    return tuple(_parse_index(t, spec) for t in _INDEX.findall(rest))


def select_columns(arr: np.ndarray, indices: tuple[Index, ...], *, spec: str, path: str, episode: str) -> np.ndarray:
    """Apply selectors to the per-step dimension of an (n, ...) array; returns (n, d) float64."""
    out = arr
    for ix in indices:
        try:
            out = out[:, slice(ix.start, ix.stop)] if ix.is_slice else out[:, ix.start]
        except IndexError:
            raise CarfError(f"index {ix} out of range for {spec!r} (shape {list(arr.shape[1:])} per step)",
                            path=path, episode=episode) from None
    try:
        return np.asarray(out, np.float64).reshape(len(arr), -1)
    except (TypeError, ValueError):
        raise CarfError(f"field {spec!r} is not numeric (dtype {arr.dtype})", path=path, episode=episode) from None


def require_values(arr: np.ndarray, *, spec: str, col: str, path: str, episode: str) -> np.ndarray:
    """A mapped field that holds no values at all (an array empty in every message) is an error naming it:
    it adds nothing, and taken as is it would fix the dataset's dimension without it."""
    if arr.ndim == 2 and arr.shape[1] == 0 and len(arr):
        raise CarfError(f"field {spec!r} ({col}) is empty in this file (0 values at every step)", path=path,
                        episode=episode, hint="if other recordings carry it, this one lacks it: fix or drop it "
                                              "(--skip-bad); if none does, remove it from the mapping")
    return arr


def gripper_values(arr: np.ndarray, *, spec: str, path: str, episode: str, hint: str) -> np.ndarray:
    """The mapped gripper column (n, 1) as (n,); a vector per step is a CarfError (steps.gripper is one value)."""
    if arr.shape[1] != 1:
        raise CarfError(f"gripper {spec!r} is a vector of {arr.shape[1]}, not one value", path=path, episode=episode,
                        hint=hint)
    return arr[:, 0]
