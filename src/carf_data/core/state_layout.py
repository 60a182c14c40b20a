"""Where each mapped state field sits in ``steps.state``, and the fields a mapping gives a role.

``steps.state`` is the mapped ``[fields] state`` specs side by side, in their order; the ingest record
keeps the mapping (``stages.ingest.config.mapping``) and, per source, how many values each spec gave
(``sources.<path>.field_dims``). From them a spec's columns are known without reading a step. The
mapping may name some state specs by role (``[fields] proprio``, ``[fields] objects``): the robot's own
state, which a camera policy sees, and the objects' poses, which the synthetic ``object_offset``
failures move.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from carf_data.core.errors import CarfError


def _fields(manifest: dict[str, Any]) -> dict[str, Any]:
    ingest = (manifest.get("stages") or {}).get("ingest") or {}
    return ((ingest.get("config") or {}).get("mapping") or {}).get("fields") or {}


def state_layout(manifest: dict[str, Any]) -> dict[str, tuple[int, int]] | None:
    """spec -> (start, stop) columns of ``steps.state``, or None when the ingest record cannot tell (no
    ingest yet, or a source that does not report each spec's size and more than one spec)."""
    specs = list(_fields(manifest).get("state") or [])
    sources = [s for s in (manifest.get("sources") or {}).values() if "state_dim" in s]
    if not specs or not sources:
        return None
    dims = next((s.get("field_dims") or {} for s in sources if all(k in (s.get("field_dims") or {}) for k in specs)),
                None)
    if dims is None:
        if len(specs) != 1:
            return None
        dims = {specs[0]: int(sources[0]["state_dim"])}
    out, start = {}, 0
    for spec in specs:
        out[spec] = (start, start + int(dims[spec]))
        start += int(dims[spec])
    return out


def role_fields(manifest: dict[str, Any], role: str) -> tuple[str, ...]:
    """The state specs the mapping names under ``[fields] <role>`` (``proprio`` or ``objects``)."""
    return tuple(_fields(manifest).get(role) or ())


def role_columns(manifest: dict[str, Any], role: str, path: str | None = None) -> np.ndarray | None:
    """The ``steps.state`` columns of the fields the mapping names as ``role``, in their order (None when
    it names none); a CarfError when the record cannot place them."""
    specs = role_fields(manifest, role)
    if not specs:
        return None
    layout = state_layout(manifest)
    if layout is None:
        raise CarfError(f"cannot tell where the [fields] {role} fields sit in the state: the ingest record has "
                        "no size per state field", path=path, hint="re-run `carf ingest` with this carf version")
    return np.concatenate([np.arange(*layout[s]) for s in specs]).astype(np.int64)


def object_starts(manifest: dict[str, Any], path: str | None = None) -> tuple[int, ...]:
    """The state index of each named object's x (its field's first column), in the mapping's order."""
    specs = role_fields(manifest, "objects")
    if not specs:
        return ()
    layout = state_layout(manifest)
    if layout is None:
        raise CarfError("cannot tell where the [fields] objects sit in the state: the ingest record has no size "
                        "per state field", path=path, hint="re-run `carf ingest` with this carf version")
    short = [s for s in specs if layout[s][1] - layout[s][0] < 3]
    if short:
        raise CarfError(f"[fields] objects: {short[0]!r} has {layout[short[0]][1] - layout[short[0]][0]} values; an "
                        "object's field starts with its x, y, z", path=path)
    return tuple(layout[s][0] for s in specs)
