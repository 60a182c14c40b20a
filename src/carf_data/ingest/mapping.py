"""The mapping file (TOML): which topic / key / column gives each column of `steps`, and where labels come from.

Documented in ``docs/mapping.md``. Parsing is strict: an unknown key is a CarfError that names the key,
the table it sits in and the keys that are valid there, so a typo never silently drops a field.
The defaults below are the one place they are defined; ``docs/mapping.md`` and the CLI read them here.
"""

from __future__ import annotations

import difflib
import re
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from carf_data.core.errors import CarfError
from carf_data.core.store import check_name, fingerprint
from carf_data.ingest.sources.fields import check_indices

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

FORMATS = ("mcap", "hdf5", "lerobot", "rosbag", "zarr", "rlds")
DEFAULT_LABEL_ORDER = ("metadata", "next.success", "mask", "csv", "path")
# `reward` (RLDS: the last step's reward > 0) is tried only when named: left out of the default order, so that the
# mappings written before it keep their fingerprint (and their datasets are not re-read).
LABEL_SOURCES = (*DEFAULT_LABEL_ORDER, "reward")
ALL_LABELS = ("success", "failure")  # [labels] all: every episode of the source has this outcome


@dataclass(frozen=True)
class SourceSection:
    format: str | None = None  # None: inferred from the path
    task: str | None = None  # used when the recording's metadata names none
    fps: float | None = None  # HDF5 and Zarr have no timestamps: steps are 1/fps apart (HDF5 default 20 Hz, robosuite's)
    typestore: str | None = None  # rosbag: the ROS distro of a .db3 without message definitions ("ros2_humble")


@dataclass(frozen=True)
class ClockSection:
    topic: str | None = None  # None: the topic of the first `state` field
    max_staleness_ms: float = 200.0
    time: str = "log_time"  # log_time | publish_time (MCAP message times)


@dataclass(frozen=True)
class FieldsSection:
    state: tuple[str, ...] = ()
    action: tuple[str, ...] = ()
    gripper: str | None = None
    ee_pos: tuple[str, ...] | None = None
    # Roles of some `state` fields (each one of the `state` specs, verbatim), recorded only when given:
    proprio: tuple[str, ...] = ()  # the robot's own state: what a camera policy sees (`carf train --camera`)
    objects: tuple[str, ...] = ()  # an object's pose each, its x, y, z first (`carf label --kinds object_offset`)


ROLE_FIELDS = ("proprio", "objects")  # [fields] keys that name state fields rather than read new ones


@dataclass(frozen=True)
class GripperSection:
    """The rig's gripper convention: steps.gripper = clip((raw - open) / (closed - open), 0, 1)."""

    open: float = 0.0
    closed: float = 1.0
    action_index: int = -1
    action_open: float = -1.0
    action_closed: float = 1.0


@dataclass(frozen=True)
class LabelsSection:
    success: tuple[str, ...] = DEFAULT_LABEL_ORDER  # tried in order; the first that gives a label wins
    all: str | None = None  # "success" / "failure": every episode has this outcome (no source is read)
    metadata_name: str = "carf"
    metadata_key: str = "success"  # the key of that record holding the outcome
    success_values: tuple[str, ...] = ()  # the values meaning success (case-insensitive); () = true/1/yes/success...
    failure_values: tuple[str, ...] = ()  # ... and failure; with only one list given, any other value is the other
    success_pattern: str = r"(^|/)success(es|ful)?/"
    failure_pattern: str = r"(^|/)fail(ure|ures|ed)?/"
    csv: str | None = None  # relative to the SRC root (or absolute); columns: file or episode_id, success
    success_mask: str = "success"  # robomimic mask/<name> lists the successful demos
    failure_mask: str = "failed"


@dataclass(frozen=True)
class Mapping:
    source: SourceSection = field(default_factory=SourceSection)
    clock: ClockSection = field(default_factory=ClockSection)
    fields: FieldsSection = field(default_factory=FieldsSection)
    gripper: GripperSection | None = None  # None when [gripper] is absent and no gripper is mapped
    cameras: dict[str, str] = field(default_factory=dict)
    labels: LabelsSection = field(default_factory=LabelsSection)
    path: str | None = None  # the file it came from (for messages)

    def to_config(self) -> dict[str, Any]:
        """JSON form recorded in carf.json (stages.ingest.config). The state-field roles appear only when
        set, so a mapping without them keeps the fingerprint it had before they existed."""
        d = asdict(self)
        d.pop("path")
        for k in ROLE_FIELDS:
            if not d["fields"][k]:
                d["fields"].pop(k)
        return d

    def fingerprint(self) -> str:
        return fingerprint(self.to_config())


_SECTIONS = {"source": SourceSection, "clock": ClockSection, "fields": FieldsSection, "gripper": GripperSection,
             "labels": LabelsSection}
_TOP_KEYS = (*_SECTIONS, "cameras")


def _unknown(key: str, where: str, valid: tuple[str, ...] | list[str], path: str | None) -> CarfError:
    close = difflib.get_close_matches(key, list(valid), n=1)
    hint = f"did you mean `{close[0]}`?" if close else "remove it"
    return CarfError(f"unknown key `{key}` in {where}; valid keys: {', '.join(valid)}", path=path, hint=hint)


def _as_tuple(v: Any, key: str, path: str | None, where: str = "[fields]", what: str = "a field path") -> tuple[str, ...]:
    if isinstance(v, str):
        return (v,)
    if isinstance(v, list) and v and all(isinstance(x, str) for x in v):
        return tuple(v)
    raise CarfError(f"{where} {key} must be {what} or a list of them, got {v!r}", path=path)


def _section(cls: type, table: Any, name: str, path: str | None) -> Any:
    if not isinstance(table, dict):
        raise CarfError(f"[{name}] must be a table", path=path)
    valid = tuple(cls.__dataclass_fields__)
    for k in table:
        if k not in valid:
            raise _unknown(k, f"[{name}]", valid, path)
    kw: dict[str, Any] = {}
    for k, v in table.items():
        default = cls.__dataclass_fields__[k].default
        if name == "fields":
            kw[k] = v if k == "gripper" else _as_tuple(v, k, path)
            if k == "gripper" and not isinstance(v, str):
                raise CarfError("[fields] gripper must be one field path (a scalar)", path=path)
            for spec in (kw[k],) if k == "gripper" else kw[k]:
                try:
                    check_indices(spec)
                except CarfError as e:
                    raise CarfError(f"[fields] {k}: {e}", path=path) from None
        elif name == "labels" and k == "success":
            srcs = _as_tuple(v, k, path, "[labels]", "a label source") if v else ()
            for s in srcs:
                if s not in LABEL_SOURCES:
                    raise _unknown(s, "[labels] success", LABEL_SOURCES, path)
            kw[k] = srcs
        elif name == "labels" and k in ("success_values", "failure_values"):
            vals = v if isinstance(v, list) else [v]
            if not vals or not all(isinstance(x, (str, int)) and not isinstance(x, bool) for x in vals):
                raise CarfError(f"[labels] {k} must be a list of strings, got {v!r}", path=path)
            kw[k] = tuple(str(x).strip().lower() for x in vals)
        elif name == "labels" and k == "all":
            if v not in ALL_LABELS:
                raise CarfError(f"[labels] all must be one of {', '.join(ALL_LABELS)}, got {v!r}", path=path,
                                hint='e.g. all = "success" for simulator demonstrations that all succeeded')
            if "success" in table:
                raise CarfError("[labels] sets both `all` and `success`", path=path,
                                hint="`all` labels every episode without reading a source: keep one of them")
            kw[k] = v
        elif isinstance(default, float) or k in ("fps", "open", "closed", "action_open", "action_closed"):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise CarfError(f"[{name}] {k} must be a number, got {v!r}", path=path)
            kw[k] = float(v)
        elif isinstance(default, int) and not isinstance(default, bool):
            if isinstance(v, bool) or not isinstance(v, int):
                raise CarfError(f"[{name}] {k} must be an integer, got {v!r}", path=path)
            kw[k] = v
        else:
            if not isinstance(v, str):
                raise CarfError(f"[{name}] {k} must be a string, got {v!r}", path=path)
            kw[k] = v
    return cls(**kw)


def parse_mapping(data: dict[str, Any], path: str | None = None) -> Mapping:
    """Validate a parsed TOML document into a Mapping (CarfError on any unknown key or bad value)."""
    for k in data:
        if k not in _TOP_KEYS:
            raise _unknown(k, "the mapping", _TOP_KEYS, path)
    kw: dict[str, Any] = {"path": path}
    for name, cls in _SECTIONS.items():
        if name in data:
            kw[name] = _section(cls, data[name], name, path)
    cams = data.get("cameras", {})
    if not isinstance(cams, dict) or not all(isinstance(v, str) for v in cams.values()):
        raise CarfError("[cameras] maps a camera name to a topic (string)", path=path)
    for cam in cams:  # a camera name becomes the folder frames/<camera> inside the dataset
        check_name(cam, "[cameras] camera name", path, hint='name it like "front" or "wrist_left"')
    kw["cameras"] = dict(cams)
    m = Mapping(**kw)
    src = m.source
    if src.format is not None and src.format not in FORMATS:
        raise CarfError(f"[source] format `{src.format}` is not one of {', '.join(FORMATS)}", path=path)
    if src.typestore is not None:
        _check_typestore(src.typestore, path)
    if src.fps is not None and src.fps <= 0:
        raise CarfError(f"[source] fps must be positive, got {src.fps:g}", path=path)
    if m.clock.time not in ("log_time", "publish_time"):
        raise CarfError(f"[clock] time must be log_time or publish_time, got {m.clock.time!r}", path=path)
    if m.clock.max_staleness_ms <= 0:
        raise CarfError("[clock] max_staleness_ms must be positive", path=path)
    if m.gripper is None and m.fields.gripper is not None:
        # A gripper without a convention: the raw value is taken as already 0 open .. 1 closed.
        m = replace(m, gripper=GripperSection())
    for key in ("success_pattern", "failure_pattern"):
        try:
            re.compile(getattr(m.labels, key))
        except re.error as e:
            raise CarfError(f"[labels] {key} {getattr(m.labels, key)!r} is not a regular expression ({e})",
                            path=path, hint='e.g. "(^|/)success/" (Python re syntax)') from None
    both = set(m.labels.success_values) & set(m.labels.failure_values)
    if both:
        raise CarfError(f"[labels] {', '.join(sorted(both))} is in both success_values and failure_values", path=path)
    if m.gripper is not None and m.gripper.open == m.gripper.closed:
        raise CarfError("[gripper] open and closed must differ", path=path)
    for k in ROLE_FIELDS:
        stray = [s for s in getattr(m.fields, k) if s not in m.fields.state]
        if stray:
            raise CarfError(f"[fields] {k} names {stray[0]!r}, which is not one of the state fields", path=path,
                            hint=f"{k} lists state fields verbatim: split `state` so that {stray[0]!r} is one of them "
                                 '(e.g. state = ["/s.data[0:4]", "/s.data[4:]"])')
    # state is required; a mapping without action stores empty actions (a recording to look at, not to train on).
    if not m.fields.state and src.format != "lerobot":
        raise CarfError("[fields] state is missing", path=path,
                        hint='add e.g. state = "/topic.field" (list fields with `carf inspect FILE`)')
    return m


def _check_typestore(name: str, path: str | None) -> None:
    """``[source] typestore`` names one of rosbags' typestores (checked when rosbags is installed; else when read)."""
    try:
        from rosbags.typesys import Stores
    except ImportError:
        return
    names = tuple(s.value for s in Stores if s.value != "empty")
    if name not in names:
        close = difflib.get_close_matches(name, list(names), n=1)
        raise CarfError(f"[source] typestore {name!r} is not a rosbags typestore; valid: {', '.join(names)}", path=path,
                        hint=f"did you mean `{close[0]}`?" if close else 'e.g. typestore = "ros2_humble"')


def loads_mapping(text: str, path: str | None = None) -> Mapping:
    """Parse and validate a mapping from TOML text (``path`` only names it in messages)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CarfError(f"not valid TOML ({e})", path=path) from None
    return parse_mapping(data, path)


def load_mapping(path: str | Path) -> Mapping:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise CarfError("mapping file not found", path=str(p)) from None
    return loads_mapping(text, str(p))


def lerobot_default() -> Mapping:
    """The mapping a LeRobot v3 folder gets when none is given (its standard feature names)."""
    return Mapping(source=SourceSection(format="lerobot"),
                   fields=FieldsSection(state=("observation.state",), action=("action",)))
