"""What a sample of values of one field looks like, for `carf inspect`: min / max, array length, and
whether the length varies (a velocity array that some messages or files leave empty).

A stat is a plain dict (JSON-able)::

    {"path": "/arm/state.velocity", "type": "float[6]", "count": 64, "min": -1.2, "max": 3.4,
     "len": [0, 6], "element_min": [...], "element_max": [...], "values": [...]}

``len`` is [shortest, longest] for arrays (absent for scalars); ``element_min`` / ``element_max`` are
per element when every sampled array has the same length (at most ``MAX_ELEMENTS``); ``values`` keeps
the sampled values of a numeric scalar (the draft mapping correlates the gripper with its command) and
``element_values`` the sampled arrays of such a fixed-length array (the draft's object candidates).

Formats without log times (HDF5, Zarr, RLDS, LeRobot) also give ``series``: per sampled episode (at most
``SERIES_EPISODES``, spread over the file), the values of its numeric fields at up to ``SERIES_STEPS`` steps spread
over the episode, with their step indices, so that the draft can test a field's signal episode by episode
(``gripper_signal``)::

    {"episode": "demo_3", "steps": [0, 2, 4, ...], "values": {"obs/joint_pos": [[...], ...], "actions": [...]}}
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

MAX_ELEMENTS = 64  # per-element ranges only for arrays this short (a state vector, not an image)
SERIES_EPISODES = 16  # per-episode series of at most this many episodes of a file (or dataset)
SERIES_STEPS = 128  # ... at most this many steps of each, spread over the episode


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _as_array(v: Any) -> np.ndarray | None:
    """A numeric 1-D array from a list / tuple / numpy array / protobuf repeated field, else None."""
    if isinstance(v, (str, bytes, bytearray, memoryview, dict)):
        return None
    if isinstance(v, np.ndarray):
        return v.reshape(-1).astype(np.float64) if v.dtype.kind in "biuf" else None
    if not hasattr(v, "__len__"):
        return None
    items = list(v)
    if not all(_numeric(x) or isinstance(x, bool) for x in items):
        return None
    return np.asarray(items, np.float64)


def field_stat(path: str, kind: str, values: Sequence[Any]) -> dict[str, Any]:
    """The stat of one field from its sampled values (messages where the path is missing are left out)."""
    out: dict[str, Any] = {"path": path, "type": kind, "count": len(values)}
    if not values:
        return out
    if all(_numeric(v) or isinstance(v, bool) for v in values):
        a = np.asarray(values, np.float64)
        finite = a[np.isfinite(a)]
        if len(finite):
            out["min"], out["max"] = float(finite.min()), float(finite.max())
        if len(finite) < len(a):
            out["non_finite"] = int(len(a) - len(finite))
        out["values"] = [float(x) for x in a]
        return out
    arrays = [_as_array(v) for v in values]
    if any(a is None for a in arrays):  # strings, bytes, messages: no numeric stat
        return out
    lengths = np.array([len(a) for a in arrays])
    out["len"] = [int(lengths.min()), int(lengths.max())]
    flat = np.concatenate(arrays) if lengths.sum() else np.zeros(0)
    finite = flat[np.isfinite(flat)]
    if len(finite):
        out["min"], out["max"] = float(finite.min()), float(finite.max())
    if len(finite) < len(flat):
        out["non_finite"] = int(len(flat) - len(finite))
    if lengths.min() == lengths.max() and 0 < lengths[0] <= MAX_ELEMENTS:
        m = np.stack(arrays)
        out["element_min"] = np.nanmin(m, 0).tolist()
        out["element_max"] = np.nanmax(m, 0).tolist()
        out["element_values"] = m.tolist()  # the sampled arrays (the draft looks for objects that move when held)
    return out


def spread(n: int, most: int) -> np.ndarray:
    """At most ``most`` indices of ``range(n)``, evenly spread, first and last included (all of them when n <= most)."""
    return np.unique(np.linspace(0, n - 1, min(most, n)).round().astype(np.int64)) if n > 0 else np.zeros(0, np.int64)


def episode_series(episode: str, steps: Sequence[int] | np.ndarray, columns: dict[str, np.ndarray]) -> dict[str, Any]:
    """One episode's entry of ``series``: ``columns`` maps a field path to its values at ``steps`` (1-D for a scalar,
    (len(steps), width) for an array); only numeric columns of at most MAX_ELEMENTS values per step are kept."""
    values: dict[str, Any] = {}
    for path, v in columns.items():
        a = np.asarray(v)
        if a.dtype.kind not in "biuf" or a.ndim > 2 or len(a) != len(steps) or (a.ndim == 2 and not
                                                                                0 < a.shape[1] <= MAX_ELEMENTS):
            continue
        values[path] = a.astype(np.float64).tolist()
    return {"episode": episode, "steps": [int(x) for x in steps], "values": values}


def varies(stat: dict[str, Any]) -> bool:
    """True when the sampled arrays do not all have one length."""
    ln = stat.get("len")
    return bool(ln) and ln[0] != ln[1]


def describe_range(stat: dict[str, Any]) -> str:
    """'-1.2 .. 3.4', 'len 6, -1.2 .. 3.4' or 'len 0..6 (varies!)' for the inspect table."""
    parts = []
    ln = stat.get("len")
    if ln:
        parts.append(f"len {ln[0]}" if ln[0] == ln[1] else f"len {ln[0]}..{ln[1]} (varies!)")
    if "min" in stat:
        parts.append(f"{stat['min']:.6g} .. {stat['max']:.6g}")
    if stat.get("non_finite"):
        parts.append(f"{stat['non_finite']} NaN/inf")
    return ", ".join(parts)


def across_files(infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fields whose array length differs within a file's sample or between files: one row per field with
    the files of each length ({"field": ..., "lengths": {"0": [files], "6": [files]}})."""
    seen: dict[str, dict[str, set[str]]] = {}
    for info in infos:
        for stat in all_stats(info):
            ln = stat.get("len")
            if not ln:
                continue
            per = seen.setdefault(stat["path"], {})
            for n in {ln[0], ln[1]}:
                per.setdefault(str(n), set()).add(info["path"])
    return [{"field": f, "lengths": {n: sorted(ps) for n, ps in sorted(per.items(), key=lambda kv: int(kv[0]))}}
            for f, per in sorted(seen.items()) if len(per) > 1]


def all_stats(info: dict[str, Any]) -> list[dict[str, Any]]:
    """Every field stat of one file's inspect info (MCAP: per topic; HDF5: per key)."""
    if "topics" in info:
        return [s for t in info["topics"] for s in t.get("stats", [])]
    return list(info.get("stats", []))
