"""`carf inspect FILE... --draft-mapping rig.toml`: a commented first draft of the mapping, from what
`carf inspect` saw in the files (no disk access here: a function from inspect infos to TOML text).

Guesses, each written next to its evidence so a person can check it in one read:
- **clock**: the action-like topic (name or field says action / command / cmd / target), one step per
  command; every topic's rate is listed, and ``max_staleness_ms`` covers 2.5 periods of the slowest
  mapped topic;
- **state / action**: the numeric fields of the best state-like / action-like topic (header stamps
  and sequence numbers left out); a topic named like an action with a fixed-length float array wins
  the action; a field whose length varies is commented out, with its lengths; a constant field (all
  zero in every sampled message: a sensor that is not streamed) is left out of the state, and an action
  that is constant gets a CHECK;
- **outcomes never go in**: a field whose name looks like an outcome (success, failure, done, reward,
  label, result, is_*) or a boolean (a button, a mode flag, an outcome) is never mapped into state or
  action; outcome-like fields are offered under ``[labels]``;
- **ee_pos**: x / y / z of a pose topic, else the first three elements of a field named like
  ``cartesian_position`` / ``eef_pos`` / ``tcp_pos`` (CHECK: metres, in that order);
- **task**: the HDF5 ``env`` attribute, a metadata record's ``task``, else the recordings' folder (CHECK);
- **gripper**: outside the action topic, a scalar (or the first element of an array) whose name says grip /
  finger / claw / jaw, or a scalar (or length-1 field) whose signal switches between two levels a few times
  per episode and follows a two-level action dimension a few steps later (``gripper_signal``: the levels, the
  transitions per episode, the dimension and the lag are on its line; name and signal combine, a field named
  like an outcome is never one); its observed range; the direction (does larger mean open?) from the sign of
  its correlation with the gripper command when there is one (assuming the command's larger value closes,
  carf's default), else from the sign of its agreement with the dimension it follows, else from its name
  (width / opening / position: larger = open); ``action_index`` is the dimension it follows when it follows one.
  Every format reads the signal: MCAP and rosbag from the sampled messages and their log times; HDF5, Zarr, RLDS
  and LeRobot from the inspect info's ``series`` (``field_stats.episode_series``: per sampled episode, the values at
  spread steps, a step one period of the draft's fps), where every element of a fixed-length array is a candidate
  too and LeRobot's feature ``names`` count as names (``_step_gripper``); without a signal they keep their
  conventions (HDF5: robosuite's ``actions[-1]``; RLDS: a two-valued last action dimension; LeRobot: an action
  element named like a gripper);
- **objects**: windows of a fixed-length state array whose elements move only while the gripper is
  closed (at least ``OBJECT_HELD_SHARE`` of their sampled motion between two closed samples, over every
  file): an object's pose, x, y, z first, that the hand carries. The state is split at the window so that
  ``objects`` can name it verbatim (CHECK: the evidence is a correlation over sampled messages);
- **labels**: the metadata record and key that look like an outcome, with the values seen; with none,
  the path patterns; raw HDF5 demos without masks get ``all = "success"``; LeRobot's ``next.success`` column.

A line with no CHECK mark is one the evidence decides; every other guess carries CHECK.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.ingest.gripper_signal import follows, two_levels
from carf_data.ingest.mapping import ClockSection, GripperSection, LabelsSection
from carf_data.ingest.sources import field_stats as FS

_ACTION = re.compile(r"action|command|cmd|target|teleop|control", re.I)
_STATE = re.compile(r"state|joint|obs|proprio|position|qpos", re.I)
_GRIPPER = re.compile(r"grip|finger|claw|jaw", re.I)
_SKIP = re.compile(r"header|stamp|(^|\.)seq$|frame_id|layout|timestamp|(^|\.)nsec|(^|\.)sec$|\.name", re.I)
_OPEN_WORDS = re.compile(r"width|opening|open|aperture|dist|pos|mm", re.I)
_CLOSED_WORDS = re.compile(r"closed|close|grasp|effort|force|torque|current|cmd|command", re.I)
_OUTCOME_KEY = re.compile(r"success|result|outcome|status|label", re.I)
_EE = re.compile(r"(^|/|_)(ee|eef|end_effector|tcp|tool|pose)", re.I)
# A field named like an outcome: never state or action (the policy would see the label).
_OUTCOME = re.compile(r"(^|[^a-z])(success\w*|succeeded|fail\w*|done|dones|reward\w*|label\w*|outcome\w*|result\w*|"
                      r"terminal|terminated|truncated|is_\w+)($|[^a-z])", re.I)
_EE_ARRAY = re.compile(r"cartesian_pos|ee_pos|eef_pos|tcp_pos|end_effector_pos|tool_pos|ee_pose|eef_pose|tcp_pose|"
                       r"cartesian_pose", re.I)
_TRUEISH = re.compile(r"^(true|1|yes|y|t|success|succeeded|successful|ok|pass|passed|done|complete[d]?)$", re.I)


# The rate a draft assumes for a format without timestamps (its `fps` line, marked CHECK); the gripper's lag is
# counted in these steps.
HDF5_FPS = 20  # robosuite records at 20 Hz
ZARR_FPS = 10  # diffusion_policy Push-T
RLDS_FPS = 15  # DROID
OBJECT_HELD_SHARE = 0.8  # an object candidate moves at least this share of its sampled motion while the gripper is closed
OBJECT_POSE = 7  # at most this many consecutive elements make one object (x y z + a quaternion)
MAX_GRIPPER_ELEMENTS = 32  # the elements of a fixed-length array up to this length are gripper candidates too


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _list(items: list[str]) -> str:
    return _q(items[0]) if len(items) == 1 else "[" + ", ".join(_q(i) for i in items) + "]"


def _num(v: float) -> str:
    return f"{v:.6g}" if math.isfinite(v) else "0.0"


def draft_mapping(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    """The draft TOML for the files whose inspect infos are given (one format: that of the first)."""
    fmt = infos[0]["format"]
    if fmt == "mcap":
        return _mcap(infos, varying)
    if fmt == "hdf5":
        return _hdf5(infos, varying)
    if fmt == "rosbag":
        return _rosbag(infos, varying)
    if fmt == "zarr":
        return _zarr(infos, varying)
    if fmt == "rlds":
        return _rlds(infos, varying)
    return _lerobot(infos, varying)


def _header(infos: list[dict[str, Any]]) -> str:
    names = ", ".join(i["path"].rsplit("/", 1)[-1] for i in infos[:4]) + (" ..." if len(infos) > 4 else "")
    return (f"# Draft mapping written by `carf inspect --draft-mapping` from {len(infos)} file(s): {names}.\n"
            "# Every guess names its evidence; check the lines marked CHECK, then\n"
            "#   carf ingest SRC --mapping THIS.toml --out DS && carf label DS\n"
            "# Reference: docs/mapping.md.\n")


# ---- MCAP -----------------------------------------------------------------------------------------
def _merged_topics(infos: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per topic: the first file's entry, with rates and stats merged over the files."""
    out: dict[str, dict[str, Any]] = {}
    for info in infos:
        for t in info["topics"]:
            e = out.setdefault(t["topic"], {**t, "rates": [], "stats_by_path": {}})
            if t.get("rate_hz"):
                e["rates"].append(t["rate_hz"])
            for s in t.get("stats", []):
                prev = e["stats_by_path"].get(s["path"])
                if prev is None:
                    e["stats_by_path"][s["path"]] = dict(s)
                else:
                    for k, f in (("min", min), ("max", max)):
                        if k in s:
                            prev[k] = f(prev.get(k, s[k]), s[k])
    return out


def _numeric_fields(topic: dict[str, Any]) -> list[dict[str, Any]]:
    """The numeric fields of a topic that may be state, action or gripper: no header stamps, sequence
    numbers, booleans or outcome-like fields (those are ``_outcome_fields``)."""
    return [s for p, s in topic["stats_by_path"].items()
            if ("min" in s or s.get("len")) and not _SKIP.search(p[len(topic["topic"]) + 1:])
            and not _is_outcome(topic, s) and not _is_bool(s)]


def _is_bool(stat: dict[str, Any]) -> bool:
    return str(stat.get("type", "")).startswith("bool")


def _is_outcome(topic: dict[str, Any], stat: dict[str, Any]) -> bool:
    """A field whose name (or its topic's) looks like an outcome: success, failure, done, reward, label, is_*."""
    return bool(_OUTCOME.search(stat["path"][len(topic["topic"]) + 1:]) or _OUTCOME.search(topic["topic"]))


def _outcome_fields(topics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [s for t in topics for p, s in t["stats_by_path"].items()
            if not _SKIP.search(p[len(t["topic"]) + 1:]) and _is_outcome(t, s)]


def _constant(stat: dict[str, Any]) -> bool:
    """Every sampled value the same (over all the files): the field says nothing about the episode."""
    return "min" in stat and stat["min"] == stat["max"]


def _describe(stat: dict[str, Any]) -> str:
    """'float[7], -0.2 .. 1' for an evidence comment."""
    rng = f"{_num(stat['min'])} .. {_num(stat['max'])}" if "min" in stat else "no values"
    ln = stat.get("len")
    kind = str(stat.get("type", "?"))
    return f"{kind}{f' (length {ln[0]})' if ln and '[' not in kind else ''}, {rng}"


def _score(topic: dict[str, Any], pattern: re.Pattern) -> int:
    """How much a topic's name (counted 4x), schema and usable field names match ``pattern``; a topic with
    no usable field scores 0."""
    fields = _numeric_fields(topic)
    if not fields:
        return 0
    words = topic["topic"] + " " + topic["schema"] + " " + " ".join(s["path"] for s in fields)
    return len(pattern.findall(topic["topic"])) * 4 + len(pattern.findall(words))


def _float_array(topic: dict[str, Any]) -> bool:
    """The topic has a fixed-length numeric array of 2 or more values that is not constant (a command vector)."""
    return any(s.get("len") and s["len"][0] == s["len"][1] >= 2 and not _constant(s) for s in _numeric_fields(topic))


def _action_topic(data: list[dict[str, Any]]) -> tuple[dict[str, Any] | None, str, bool]:
    """(the action-like topic, the evidence, sure): named like an action (action / command / cmd / target /
    teleop / control), a non-constant fixed-length array counting for it; sure when its own name says
    action and no other topic comes close."""
    ranked = sorted(((_score(t, _ACTION) + (3 if _float_array(t) else 0), t) for t in data if _score(t, _ACTION) > 0),
                    key=lambda r: -r[0])
    if not ranked:
        return None, "", False
    best_score, best = ranked[0]
    named = bool(_ACTION.search(best["topic"]))
    close = [t["topic"] for sc, t in ranked[1:] if sc >= best_score - 2]
    why = f"its name says {_ACTION.search(best['topic']).group(0)}" if named else "its fields are named like a command"
    if _float_array(best):
        why += ", with a fixed-length float array"
    if close:
        why += f"; also action-like: {', '.join(close)}"
    return best, why, named and not close


def _mcap(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    topics = _merged_topics(infos)
    varies = {v["field"]: v["lengths"] for v in varying}
    data = [t for t in topics.values() if not t["image"] and _numeric_fields(t)]
    cams = [t for t in topics.values() if t["image"]]
    lines = [_header(infos), '[source]\nformat = "mcap"', *_mcap_task(infos), ""]

    action_t, action_why, action_sure = _action_topic(data)
    state_cands = [t for t in data if t is not action_t]
    state_t = max(state_cands, key=lambda t: _score(t, _STATE) - _score(t, _GRIPPER) * 2, default=None)
    grip, signal, grip_notes = _gripper_candidate(infos, [t for t in data if t is not action_t], action_t)

    def rate(t: dict[str, Any]) -> float | None:
        return float(np.median(t["rates"])) if t["rates"] else None

    clock = action_t or state_t
    lines.append("[clock]")
    lines.append("# rates (median over the files): " + "; ".join(
        f"{t['topic']} {rate(t):.4g} Hz" if rate(t) else f"{t['topic']} (one message)" for t in data + cams))
    if clock is not None:
        why = "the action-like topic: one step per command" if clock is action_t else \
            "no action-like topic found: the state topic (CHECK)"
        lines.append(f"topic = {_q(clock['topic'])}  # {why}")
    mapped = [t for t in (state_t, action_t, grip[0] if grip else None) if t is not None]
    slowest = min((rate(t) for t in mapped if rate(t)), default=None)
    staleness = ClockSection.max_staleness_ms
    if slowest:
        staleness = max(staleness, math.ceil(2.5 * 1000 / slowest / 10) * 10)
    lines.append(f"max_staleness_ms = {staleness:g}  # covers 2.5 periods of the slowest mapped topic\n")

    lines.append("[fields]")
    # a field the gripper takes whole, or an array named like a gripper, leaves the state; a vector it is one
    # element of stays (as _whole_key in the other formats' drafts)
    whole = grip is not None and (_grip_element(grip) is None or bool(_GRIPPER.search(grip[1]["path"])))
    state_specs, state_notes = _specs(state_t, varies, exclude=grip[1]["path"] if whole else None, drop_constant=True)
    lines += state_notes
    objects = (_object_candidates(infos, state_t, state_specs, grip, action_t, _specs(action_t, varies)[0], signal)
               if state_t is not None else None)
    if state_specs:
        sure = bool(_STATE.search(state_t["topic"]))
        lines.append(f"# state: the numeric fields of {state_t['topic']} "
                     + ("(its name says " + _STATE.search(state_t["topic"]).group(0) + ")" if sure else
                        "(CHECK: the topic most like a state by its field names)"))
        lines += [f"#   {p}: {_describe(state_t['stats_by_path'][p])}" for p in state_specs]
        split = objects["state"] if objects else state_specs
        lines.append(f"state = {_list(split)}" + ("" if sure else "  # CHECK"))
        lines += _object_lines(objects)
    else:
        lines.append('# state = "/topic.field"  # CHECK: none found')
    action_specs: list[str] = []
    if action_t is not None:
        action_specs, notes = _specs(action_t, varies)
        lines += notes
        lines.append(f"# action: the numeric fields of {action_t['topic']} ({action_why})")
        const = [p for p in action_specs if _constant(action_t["stats_by_path"][p])]
        for p in action_specs:
            lines.append(f"#   {p}: {_describe(action_t['stats_by_path'][p])}"
                         + ("  CHECK: constant in every sampled message (is the command recorded?)" if p in const else ""))
        lines.append(f"action = {_list(action_specs)}" + ("" if action_sure and not const else "  # CHECK"))
    else:
        lines.append('# action = "/topic.field"  # CHECK: no action-like topic found (without it steps.action is empty)')
    lines += grip_notes
    if grip:
        lines.append(f"gripper = {_q(grip[2])}  # {_gripper_evidence(grip, signal, action_t)}")
    else:
        lines.append("# gripper: none found; without one every episode is one subtask (K = 1)")
    lines += _ee_lines(data)
    lines.append("")

    if grip:
        lines += _gripper_section(grip, action_t, action_specs, signal)
    if cams:
        lines.append("[cameras]")
        used: set[str] = set()
        for t in cams:
            name = _camera_name(t["topic"], used)
            lines.append(f"{name} = {_q(t['topic'])}  # {t['schema']}")
        lines.append("")
    lines += _labels_section(infos, _outcome_fields(list(topics.values())))
    return "\n".join(lines).rstrip() + "\n"


def _object_candidates(infos: list[dict[str, Any]], state_t: dict[str, Any], state_specs: list[str], grip,
                       action_t: dict[str, Any] | None, action_specs: list[str],
                       signal: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """Object poses in the state: runs of 3 to OBJECT_POSE consecutive elements of a fixed-length state array
    that each move at least OBJECT_HELD_SHARE of their sampled motion while the gripper is closed (at both ends
    of a step between two samples), pooled over the files. Returns {"state": the state specs split around
    them, "objects": their slices, "why": one evidence line each}, or None (no gripper, nothing found, or a
    gripper that never changes in the samples)."""
    if not grip or not state_specs:
        return None
    g_topic, g_stat, _spec, lo, hi = grip
    cmd = _command_of(action_t, action_specs, signal["dim"] if signal else None)
    larger_open, _why = _direction(grip, cmd, action_t.get("sample_times", []) if action_t else [],
                                   signal["follow"] if signal else None)
    mid = (lo + hi) / 2
    moved: dict[str, np.ndarray] = {}  # state spec -> per element: total sampled motion, motion while held
    closed_pairs = total_pairs = 0
    for info in infos:
        topics = {t["topic"]: t for t in info.get("topics", [])}
        gt, st = topics.get(g_topic["topic"]), topics.get(state_t["topic"])
        if gt is None or st is None:
            continue
        gs = next((x for x in gt.get("stats", []) if x["path"] == g_stat["path"]), {})
        gv = gs.get("values") or [v[_grip_element(grip) or 0] for v in gs.get("element_values", [])]
        g_times = np.asarray(gt.get("sample_times", []), np.int64)
        s_times = np.asarray(st.get("sample_times", []), np.int64)
        if len(gv) != len(g_times) or len(g_times) < 2 or len(s_times) < 2:
            continue
        i = np.clip(np.searchsorted(g_times, s_times, side="right") - 1, 0, len(g_times) - 1)
        held = np.asarray(gv, np.float64)[i]
        held = held < mid if larger_open else held > mid
        both = held[1:] & held[:-1]
        closed_pairs, total_pairs = closed_pairs + int(both.sum()), total_pairs + len(both)
        for x in st.get("stats", []):
            if x["path"] in state_specs and x.get("element_values") and len(x["element_values"]) == len(s_times):
                d = np.abs(np.diff(np.asarray(x["element_values"], np.float64), axis=0))
                acc = moved.setdefault(x["path"], np.zeros((2, d.shape[1])))
                if acc.shape[1] == d.shape[1]:
                    acc += np.stack([d.sum(0), d[both].sum(0)])
    if not total_pairs or not 0 < closed_pairs < total_pairs:
        return None
    state, objects, why = [], [], []
    for spec in state_specs:
        acc = moved.get(spec)
        if acc is None:
            state.append(spec)
            continue
        share = np.divide(acc[1], acc[0], out=np.zeros(acc.shape[1]), where=acc[0] > 0)
        ok = share >= OBJECT_HELD_SHARE
        cuts: list[tuple[int, int]] = []
        e = 0
        while e < len(ok):  # runs of qualifying elements, cut into objects of at most OBJECT_POSE
            if not ok[e]:
                e += 1
                continue
            end = e
            while end < len(ok) and ok[end]:
                end += 1
            while end - e >= 3:
                size = OBJECT_POSE if end - e >= OBJECT_POSE + 3 or end - e == OBJECT_POSE else min(end - e, OBJECT_POSE)
                cuts.append((e, e + size))
                e += size
            e = end
        if not cuts:
            state.append(spec)
            continue
        at = 0
        for a, b in cuts:
            if a > at:
                state.append(f"{spec}[{at}:{a}]")
            state.append(f"{spec}[{a}:{b}]")
            objects.append(f"{spec}[{a}:{b}]")
            why.append(f"{spec}[{a}:{b}] moves {float(acc[1, a:b].sum() / acc[0, a:b].sum()):.0%} of its sampled motion "
                       f"while the gripper is closed (closed in {closed_pairs / total_pairs:.0%} of the sampled steps)")
            at = b
        n = len(ok)
        if at < n:
            state.append(f"{spec}[{at}:{n}]")
    return {"state": state, "objects": objects, "why": why} if objects else None


def _object_lines(objects: dict[str, Any] | None) -> list[str]:
    """The objects line and its evidence (a comment saying none was found otherwise)."""
    if not objects:
        return ["# objects: no state elements move only while the gripper is closed (object_offset and --object-state "
                "need them: name an object's pose fields here, x, y, z first)"]
    return ([f"# objects: an object the hand carries moves only while the gripper is closed; {w}" for w in objects["why"]]
            + [f"objects = {_list(objects['objects'])}  # CHECK: x, y, z first (the state is split around them)"])


def _mcap_task(infos: list[dict[str, Any]]) -> list[str]:
    """The [source] task line: none when a metadata record names the task (ingest reads it from there),
    else the recordings' folder name (CHECK)."""
    named = sorted({str(kv["task"]) for info in infos for kv in info.get("metadata", {}).values() if kv.get("task")})
    if named:
        return [f"# task: from each recording's metadata record (seen: {', '.join(named[:4])})"]
    folder = re.sub(r"\W+", "_", _task_folder(Path(infos[0]["path"]))).strip("_") or "task"
    return [f"task = {_q(folder)}  # CHECK: no recording names its task (the folder's name); `carf export` needs one"]


def _task_folder(path: Path) -> str:
    """The name of the folder the recordings are in, above a rosbag2 bag folder (``metadata.yaml``) and above
    outcome folders (``success/``, ``failure/``: the [labels] path rule's default patterns), which name no task."""
    d = path.parent
    if (d / "metadata.yaml").is_file():
        d = d.parent
    rule = LabelsSection()
    while d.name and (re.search(rule.success_pattern, d.name + "/") or re.search(rule.failure_pattern, d.name + "/")):
        d = d.parent
    return d.name


def _specs(topic: dict[str, Any] | None, varies: dict[str, Any], exclude: str | None = None,
           drop_constant: bool = False) -> tuple[list[str], list[str]]:
    """The numeric fields of a topic as field paths, and comment lines for those left out."""
    if topic is None:
        return [], []
    specs, notes = [], []
    for p, s in topic["stats_by_path"].items():
        if p[len(topic["topic"]) + 1:] and not _SKIP.search(p[len(topic["topic"]) + 1:]) and \
                ("min" in s or s.get("len")) and (_is_outcome(topic, s) or _is_bool(s)):
            why = "named like an outcome (offered under [labels])" if _is_outcome(topic, s) else \
                "boolean (a button or a mode flag?); add it by hand if the policy needs it"
            notes.append(f"# left out: {p} is {why}")
    for s in _numeric_fields(topic):
        p = s["path"]
        if p == exclude:
            continue
        if p in varies or FS.varies(s):
            lengths = varies.get(p, {})
            where = "; ".join(f"{n} in {len(fs)} file(s)" for n, fs in lengths.items()) if lengths else \
                f"{s['len'][0]}..{s['len'][1]} within a file"
            notes.append(f"# left out: {p} has a length that varies ({where}); map a fixed slice or fix the files")
            continue
        if s.get("len") == [0, 0]:
            notes.append(f"# left out: {p} is empty in every sampled message")
            continue
        if drop_constant and _constant(s):
            notes.append(f"# left out: {p} is {_num(s['min'])} in every sampled message of every file "
                         "(a sensor that is not streamed?): it tells the scorer and the policy nothing")
            continue
        specs.append(p)
    # A gripper command last, where carf's default action_index (-1) looks for it.
    specs.sort(key=lambda p: bool(_GRIPPER.search(p[len(topic["topic"]) + 1:])))
    return specs, notes


def _gripper_candidate(infos: list[dict[str, Any]], topics: list[dict[str, Any]], action_t: dict[str, Any] | None):
    """((topic, stat, spec, lo, hi) of the field that looks most like the gripper, or None; its signal evidence
    (``_signal_of``) or None; with no gripper, comment lines on the two-level fields that were not taken). Name and signal combine:
    a field named like a gripper, or a scalar whose signal has two levels and follows an action dimension."""
    best = None
    dims = _action_dims(infos, action_t)
    notes: list[str] = []
    for t in topics:
        for s in _numeric_fields(t):
            if "min" not in s:
                continue
            ln = s.get("len")
            if ln and (ln[0] != ln[1] or ln[0] == 0):
                continue
            named = bool(_GRIPPER.search(s["path"]))
            signal = _signal_of(infos, t, s, dims) if not ln or ln[0] == 1 else None
            if signal is not None and signal["follow"] is None and not named:
                notes.append(_not_taken_note(s["path"], signal))
            if not named and (signal is None or signal["follow"] is None):
                continue
            spec = s["path"] if not ln else f"{s['path']}[0]"
            lo, hi = ((s["element_min"][0], s["element_max"][0]) if ln and "element_min" in s else (s["min"], s["max"]))
            score, tie = _grip_score(not ln or ln[0] == 1, lo, hi, named, signal)
            if best is None or (score, tie) > (best[0], best[1]):
                best = (score, tie, (t, s, spec, lo, hi), signal)
        for s in _numeric_fields(t):  # one element of a fixed-length array (/joint_states.position[6]): by its signal
            ln = s.get("len")
            if not ln or ln[0] != ln[1] or not 1 < ln[0] <= MAX_GRIPPER_ELEMENTS or "element_min" not in s:
                continue
            for k in range(ln[0]):
                signal = _signal(_series(infos, t["topic"], s["path"], k), dims)
                if signal is None:
                    continue
                if signal["follow"] is None:
                    notes.append(_not_taken_note(f"{s['path']}[{k}]", signal))
                    continue
                lo, hi = s["element_min"][k], s["element_max"][k]
                score, tie = _grip_score(False, lo, hi, bool(_GRIPPER.search(s["path"])), signal)
                if best is None or (score, tie) > (best[0], best[1]):
                    best = (score, tie, (t, s, f"{s['path']}[{k}]", lo, hi), signal)
    return (best[2], best[3], []) if best else (None, None, notes)  # the notes only where no gripper was found


def _grip_element(grip) -> int | None:
    """The element the gripper is of its array field (``/joint_states.position[6]`` -> 6), None for a whole field."""
    _t, s, spec, _lo, _hi = grip
    return int(spec[len(s["path"]) + 1:-1]) if spec.startswith(s["path"] + "[") and spec.endswith("]") else None


def _grip_score(scalar: bool, lo: float, hi: float, named: bool, signal: dict[str, Any] | None) -> tuple[int, float]:
    """How much a candidate looks like the gripper, and a tie-break (the size of its kappa): a scalar over an element of
    an array, a field that moves, a gripper-like name, two levels, and (most) following an action dimension."""
    follow = signal["follow"] if signal else None
    score = (2 if scalar else 1) + (1 if hi > lo else -5) + (1 if named else 0) + (2 if signal else 0) + (4 if follow else 0)
    # ties: the closer agreement (to two decimals), then the cleaner two levels (more samples at one)
    return score, ((round(abs(follow.kappa), 2), signal["levels"].near_share) if follow else (0.0, 0.0))


def _not_taken_note(label: str, signal: dict[str, Any]) -> str:
    return (f"# {label} switches between two levels ({_levels_text(signal)}) but follows no action dimension: not taken "
            "as the gripper (map it by hand if it is one)")


def _per_file_stats(info: dict[str, Any], topic: str, path: str) -> tuple[list[int], dict[str, Any]] | None:
    t = next((x for x in info.get("topics", []) if x["topic"] == topic), None)
    s = next((x for x in t.get("stats", []) if x["path"] == path), None) if t else None
    return (t.get("sample_times", []), s) if s else None


def _series(infos: list[dict[str, Any]], topic: str, path: str, element: int | None):
    """Per file: (sampled log times, sampled values) of a scalar field, or of one element of an array field; None
    where the file lacks it."""
    out = []
    for info in infos:
        found = _per_file_stats(info, topic, path)
        if found is None:
            out.append(None)
            continue
        times, s = found
        vals = s.get("values") if element is None else [v[element] for v in s.get("element_values", [])
                                                       if len(v) > element]
        if element is None and vals is None and s.get("element_values"):
            vals = [v[0] for v in s["element_values"] if v]
        out.append((np.asarray(times, np.int64), np.asarray(vals, np.float64))
                   if vals is not None and len(vals) == len(times) else None)
    return out


def _action_dims(infos: list[dict[str, Any]], action_t: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The action topic's dimensions that switch between two levels (a gripper command is one): per dimension its
    field path, element (None for a scalar), a label and its per-file series."""
    if action_t is None:
        return []
    dims = []
    for s in _numeric_fields(action_t):
        ln = s.get("len")
        if ln and (ln[0] != ln[1] or not s.get("element_values")):
            continue
        for j in ([None] if not ln else range(ln[0])):
            series = _series(infos, action_t["topic"], s["path"], j)
            if two_levels([x[1] for x in series if x is not None]) is not None:
                dims.append({"path": s["path"], "element": j, "series": series,
                             "label": s["path"] if j is None else f"{s['path']}[{j}]"})
    return dims


def _signal_of(infos: list[dict[str, Any]], topic: dict[str, Any], stat: dict[str, Any],
               dims: list[dict[str, Any]]) -> dict[str, Any] | None:
    """{"levels": the field's two levels, "follow": how it follows the action dimension ``dim`` (the one it agrees
    with most) or None} for a scalar (or length-1) field that switches between two levels; None otherwise."""
    return _signal(_series(infos, topic["topic"], stat["path"], None), dims)


def _signal(series: list, dims: list[dict[str, Any]]) -> dict[str, Any] | None:
    """``_signal_of`` for a field's per-file (times, values) series (None where a file lacks it)."""
    levels = two_levels([x[1] for x in series if x is not None])
    if levels is None:
        return None
    best = None
    for d in dims:
        f = follows(series, d["series"])
        if f is not None and (best is None or abs(f.kappa) > abs(best[0].kappa)):
            best = (f, d)
    return {"levels": levels, "follow": best[0] if best else None, "dim": best[1] if best else None}


def _levels_text(signal: dict[str, Any]) -> str:
    lv = signal["levels"]
    return (f"about {lv.high:.3g} and {lv.low:.3g}, {lv.near_share:.0%} of the samples at one; "
            f"{lv.transitions_per_file:.1f} transitions per episode")


def _gripper_evidence(grip, signal: dict[str, Any] | None, action_t: dict[str, Any] | None) -> str:
    """The comment on the gripper line: the name, the two levels, the command it follows and the lag."""
    rates = action_t.get("rates") if action_t else None
    return _evidence_text("named like a gripper" if _GRIPPER.search(grip[1]["path"]) else None, signal,
                          float(np.median(rates)) if rates else None, grip[3], grip[4])


def _evidence_text(named: str | None, signal: dict[str, Any] | None, rate_hz: float | None, lo: float, hi: float) -> str:
    """The gripper line's comment: ``named`` (why the name says gripper), the two levels, the action dimension it
    follows and the lag (in steps at ``rate_hz``, the clock's rate), and the observed range."""
    parts = [named] if named else []
    if signal is not None:
        parts.append("two levels, " + _levels_text(signal))
        f = signal["follow"]
        if f is not None:
            steps = round(f.lag_s * rate_hz) if rate_hz else None
            parts.append(f"follows {signal['dim']['label']} "
                         + (f"{steps} step{'s' if steps != 1 else ''} ({f.lag_s:.2f} s) later" if steps is not None
                            else f"{f.lag_s:.2f} s later")
                         + f" (kappa {f.kappa:+.2f}: agreement beyond chance, negative when it falls as the command rises)")
        else:
            parts.append("follows no action dimension")
    return "; ".join(parts) + f"; observed {_num(lo)} .. {_num(hi)}"


def _command_of(action_t: dict[str, Any] | None, action_specs: list[str], followed: dict[str, Any] | None = None):
    """(index in the action vector counted from its end, min, max, sampled values or None, why) of the action
    dimension that commands the gripper: the one the gripper's signal follows (``_signal_of``), else a scalar
    field named like a gripper, else a last element that only takes values in [-1, 1] (the usual +-1 command);
    None when none is there."""
    if action_t is None or not action_specs:
        return None
    if followed is not None and followed["path"] in action_specs:
        found = _followed_dim(action_t, action_specs, followed)
        if found is not None:
            return found
    offset, found = 0, None
    for spec in action_specs:
        s = action_t["stats_by_path"].get(spec, {})
        width = s["len"][0] if s.get("len") else 1
        if _GRIPPER.search(spec[len(action_t["topic"]):]) and not s.get("len") and "min" in s:
            found = (offset, s["min"], s["max"], s.get("values"), f"{spec}, named like a gripper command")
        offset += width
    if found is not None:
        return (found[0] - offset, *found[1:])  # negative: counted from the end, robust to a longer arm
    last = action_t["stats_by_path"].get(action_specs[-1], {})
    if "element_min" in last and -1.0 <= last["element_min"][-1] < last["element_max"][-1] <= 1.0:
        return (-1, last["element_min"][-1], last["element_max"][-1], None,
                f"the last element of {action_specs[-1]}: it stays within -1 .. 1, like a gripper command")
    return None


def _followed_dim(action_t: dict[str, Any], action_specs: list[str], followed: dict[str, Any]):
    """``_command_of``'s tuple for the action dimension the gripper follows."""
    offset = 0
    widths = []
    for spec in action_specs:
        s = action_t["stats_by_path"].get(spec, {})
        widths.append(s["len"][0] if s.get("len") else 1)
    total = sum(widths)
    for spec, width in zip(action_specs, widths, strict=True):
        if spec == followed["path"]:
            s = action_t["stats_by_path"].get(spec, {})
            j = followed["element"]
            if j is None:
                if "min" not in s:
                    return None
                lo, hi, values = s["min"], s["max"], s.get("values")
            else:
                if "element_min" not in s or j >= len(s["element_min"]):
                    return None
                lo, hi = s["element_min"][j], s["element_max"][j]
                values = [v[j] for v in s.get("element_values", [])] or None
            return (offset + (j or 0) - total, lo, hi, values, f"{followed['label']}, which the gripper follows")
        offset += width
    return None


def _direction(grip, command, command_times, follow=None) -> tuple[bool, str]:
    """(larger means open, the reason): from the correlation with the gripper command's sampled values, else from
    the sign of ``follow`` (``gripper_signal.Follow``: the command is the dimension the gripper follows), else from
    the name."""
    _t, s, spec, _lo, _hi = grip
    if command is not None and s.get("values") and command[3]:
        corr = _correlation(np.asarray(grip[0].get("sample_times", []), np.int64), np.asarray(s["values"]),
                            np.asarray(command_times, np.int64), np.asarray(command[3]))
        if corr is not None and abs(corr) > 0.2:
            larger_open = corr < 0
            return larger_open, (f"it {'falls' if larger_open else 'rises'} when the gripper command rises "
                                 f"(correlation {corr:+.2f}; the command's larger value is taken to close)")
    return _direction_by(follow, spec[len(grip[0]["topic"]):])


def _direction_by(follow, name: str, closed_name: tuple[re.Pattern, str] | None = None) -> tuple[bool, str]:
    """``_direction`` without the command's values: from the sign of ``follow``, else from the name (``closed_name``:
    a pattern of names that mean larger = closed in this format, tried before the usual words, and why)."""
    if follow is not None:
        larger_open = follow.kappa < 0
        return larger_open, (f"it {'falls' if larger_open else 'rises'} when the command it follows rises "
                             f"(kappa {follow.kappa:+.2f}; the command's larger value is taken to close)")
    if closed_name is not None and closed_name[0].search(name):
        return False, closed_name[1]
    if _CLOSED_WORDS.search(name) and not _OPEN_WORDS.search(name):
        return False, "its name reads like a closing command or force (larger = more closed)"
    if _OPEN_WORDS.search(name):
        return True, "its name reads like a width / finger position (larger = more open)"
    return False, "no evidence either way: carf's default (larger = more closed)"


def _correlation(gt: np.ndarray, gv: np.ndarray, ct: np.ndarray, cv: np.ndarray) -> float | None:
    """Pearson correlation of the gripper and the command, the command taken as of each gripper sample."""
    if len(gt) != len(gv) or len(ct) != len(cv) or len(gt) < 3 or len(ct) < 2:
        return None
    order = np.argsort(ct, kind="stable")
    ct, cv = ct[order], cv[order]
    i = np.searchsorted(ct, gt, side="right") - 1
    ok = i >= 0
    a, b = gv[ok], cv[i[ok]]
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def _gripper_section(grip, action_t, action_specs, signal: dict[str, Any] | None = None) -> list[str]:
    t, s, spec, lo, hi = grip
    cmd = _command_of(action_t, action_specs, signal["dim"] if signal else None)
    larger_open, why = _direction(grip, cmd, action_t.get("sample_times", []) if action_t else [],
                                  signal["follow"] if signal else None)
    return _section_lines(spec, lo, hi, larger_open, why, cmd[:3] + cmd[4:] if cmd is not None else None)


def _section_lines(spec: str, lo: float, hi: float, larger_open: bool, why: str,
                   cmd: tuple[int, float, float, str] | None) -> list[str]:
    """The [gripper] section: the raw open / closed values (``why``: the direction's evidence) and the command's
    (index counted from the end of the action, observed min, max, which dimension) or carf's defaults commented out."""
    open_v, closed_v = (hi, lo) if larger_open else (lo, hi)
    d = GripperSection()
    out = ["[gripper]", f"# {spec}: observed {_num(lo)} .. {_num(hi)}; larger = {'open' if larger_open else 'closed'}: "
           f"{why}",
           f"open = {_num(open_v)}  # CHECK: the raw value when fully open",
           f"closed = {_num(closed_v)}  # CHECK: the raw value when fully closed (a grasp on an object stops short; "
           "carf rescales each episode)"]
    if cmd is not None:
        idx, lo_c, hi_c, where = cmd
        out += [f"action_index = {idx}  # {where}; observed {_num(lo_c)} .. {_num(hi_c)}",
                f"action_open = {_num(lo_c)}  # CHECK: taken as the smaller value (carf's default convention)",
                f"action_closed = {_num(hi_c)}"]
    else:
        out += [f"# action_index = {d.action_index}  # CHECK: the action dimension that commands the gripper "
                "(synthetic failures flip it)",
                f"# action_open = {d.action_open:g}", f"# action_closed = {d.action_closed:g}"]
    return out + [""]


def _ee_lines(topics: list[dict[str, Any]]) -> list[str]:
    """The ee_pos line: x / y / z of a pose topic, else the first three elements of a cartesian-position-like array."""
    for t in topics:
        if not _EE.search(t["topic"]):
            continue
        paths = list(t["stats_by_path"])
        xyz = [next((p for p in paths if p.endswith(f"position.{c}")), None) for c in "xyz"]
        if all(xyz):
            return [f"ee_pos = {_list(xyz)}  # the position of {t['topic']}"]
    for t in topics:
        for s in _numeric_fields(t):
            name = s["path"][len(t["topic"]) + 1:]
            if _EE_ARRAY.search(name) and s.get("len") and s["len"][0] == s["len"][1] >= 3:
                return [f"ee_pos = {_q(s['path'] + '[0:3]')}  # CHECK: {name} is {_describe(s)}; its first three "
                        "elements taken as x, y, z in metres"]
    return ["# ee_pos: no end-effector position found (the viewer's 3D path and object_state need one)"]


def _camera_lines(keys: list[str], types: dict[str, str], strip: str = "") -> list[str]:
    """The draft's [cameras] table: one named line per image key (``strip``: a prefix left out of the names)."""
    if not keys:
        return []
    used: set[str] = set()
    return ["[cameras]", *[f"{_camera_name(k[len(strip):] if strip and k.startswith(strip) else k, used)} = {_q(k)}"
                           f"  # {types[k]}" for k in keys], ""]


def _camera_name(topic: str, used: set[str]) -> str:
    parts = [p for p in re.split(r"[/_.]", topic) if p and p.lower() not in
             ("camera", "cameras", "image", "images", "compressed", "raw", "image_raw", "color", "rgb", "cam")]
    name = re.sub(r"\W", "_", "_".join(parts)) or "camera"
    if name[0].isdigit():
        name = "cam_" + name
    base, i = name, 1
    while name in used:
        i += 1
        name = f"{base}{i}"
    used.add(name)
    return name


def _outcome_lines(outcomes: list[dict[str, Any]]) -> list[str]:
    """Comment lines offering the outcome-like fields (kept out of state and action) as the label's source."""
    if not outcomes:
        return []
    return ["# outcome-like fields, kept out of state and action (the policy must not see the label):"] + [
        f"#   {s['path']}: {_describe(s)}" for s in outcomes] + [
        "# carf reads a label per episode, not per message: if one of them marks the outcome, write it into",
        '# a CSV sidecar (columns file or episode_id, success) and map it: success = ["csv"], csv = "labels.csv"']


def _labels_section(infos: list[dict[str, Any]], outcomes: list[dict[str, Any]] | None = None) -> list[str]:
    records: dict[str, dict[str, set[str]]] = {}
    for info in infos:
        for name, kv in info.get("metadata", {}).items():
            rec = records.setdefault(name, {})
            for k, v in kv.items():
                rec.setdefault(k, set()).add(str(v))
    out = ["[labels]", *_outcome_lines(outcomes or [])]
    found = [(name, key) for name, kv in records.items() for key in kv if _OUTCOME_KEY.search(key)]
    if records:
        out.append("# metadata records found: " + "; ".join(
            f"{n} ({', '.join(f'{k}: {sorted(vs)[:4]}' for k, vs in kv.items())})" for n, kv in records.items()))
    d = LabelsSection()
    if found:
        name, key = next(((n, k) for n, k in found if k == "success"), found[0])
        values = sorted(records[name][key])
        out += ['success = ["metadata", "path"]', f"metadata_name = {_q(name)}"]
        if key != d.metadata_key:
            out.append(f"metadata_key = {_q(key)}")
        ok = [v for v in values if _TRUEISH.match(v.strip())]
        known = {"true", "false", "1", "0", "yes", "no", "success", "failure", "succeeded", "failed", "fail", "t", "f",
                 "y", "n"}
        if any(v.strip().lower() not in known for v in values):
            out.append(f"success_values = {_list(ok) if ok else '[]'}  # CHECK: values seen: {values}")
            out.append(f"failure_values = {_list([v for v in values if v not in ok]) if len(ok) < len(values) else '[]'}"
                       "  # CHECK")
        else:
            out.append(f"# values seen: {values}")
    else:
        out += ["# no metadata record with an outcome key: labels from the folder names", 'success = ["path"]',
                f"success_pattern = {_q(d.success_pattern)}", f"failure_pattern = {_q(d.failure_pattern)}",
                '# all = "success"  # instead, if every episode of these recordings succeeded']
    return out + [""]


# ---- the gripper of formats without log times (HDF5, Zarr, RLDS, LeRobot) -------------------------
# Their inspect infos carry ``series`` (``field_stats.episode_series``): per sampled episode, the values of each numeric
# field at spread steps. A step is 1 / fps of the draft's rate, so the lag is exact in steps whatever the fps.
def _step_series(infos: list[dict[str, Any]], key: str, element: int | None, fps: float) -> list:
    """Per sampled episode (of every file): (the steps' times at ``fps``, in ns, the values) of a scalar field, or of
    one element of an array field; None where the episode lacks it."""
    out = []
    for info in infos:
        for ep in info.get("series", []):
            v = ep["values"].get(key)
            a = np.asarray(v if v is not None else [], np.float64)
            if a.ndim == 2 and a.shape[1] == 1 and element is None:
                a = a[:, 0]
            elif a.ndim == 2 and element is not None and element < a.shape[1]:
                a = a[:, element]
            if v is None or a.ndim != 1 or len(a) != len(ep["steps"]):
                out.append(None)
                continue
            out.append(((np.asarray(ep["steps"], np.float64) * (1e9 / fps)).astype(np.int64), a))
    return out


def _width(stat: dict[str, Any]) -> int | None:
    """The fixed length of an array field (None for a scalar; 0 when its length varies or it is empty)."""
    ln = stat.get("len")
    return None if not ln else (ln[0] if ln[0] == ln[1] else 0)


def _step_dims(infos: list[dict[str, Any]], action: str | None, stat: dict[str, Any], fps: float) -> list[dict[str, Any]]:
    """``_action_dims`` for the action field of a format without log times."""
    width = _width(stat) if action else 0
    dims = []
    for j in ([None] if width is None else range(width)):
        series = _step_series(infos, action, j, fps)
        if two_levels([x[1] for x in series if x is not None]) is not None:
            dims.append({"path": action, "element": j, "series": series,
                         "label": action if j is None else f"{action}[{j}]"})
    return dims


def _step_gripper(infos: list[dict[str, Any]], stats: dict[str, dict[str, Any]], keys: list[str], action: str | None,
                  fps: float, names: dict[str, list[str]] | None = None) -> tuple[dict[str, Any] | None, list[str]]:
    """(the gripper candidate among ``keys`` or None, comment lines on the two-level fields not taken when there is
    none), by ``_gripper_candidate``'s rules, every element of a fixed-length array a candidate as well: a key named
    like a gripper (its first element), an element whose name in ``names`` (LeRobot's feature names) is, or a scalar /
    element whose signal has two levels and follows a dimension of ``action``."""
    dims = _step_dims(infos, action, stats.get(action, {}), fps)
    best, notes = None, []
    for k in keys:
        s = stats.get(k, {})
        width = _width(s)
        if "min" not in s or width == 0 or (width or 0) > FS.MAX_ELEMENTS:
            continue
        el_names = (names or {}).get(k) or []
        for j in [None] if width is None else range(width):
            el = el_names[j] if j is not None and len(el_names) == width else None
            named = (f"{k} names it {el}" if el and _GRIPPER.search(el) else
                     "named like a gripper" if _GRIPPER.search(k) and not j else None)
            spec = k if j is None else f"{k}[{j}]"
            series = _step_series(infos, k, j, fps)
            signal = _signal(series, dims)
            if signal is not None and signal["follow"] is None and not named:
                notes.append(_not_taken_note(spec, signal))
            if not named and (signal is None or signal["follow"] is None):
                continue
            lo, hi = _range(series, s, j)
            score, tie = _grip_score(width in (None, 1), lo, hi, bool(named), signal)
            if best is None or (score, tie) > (best[0], best[1]):
                best = (score, tie, {"key": k, "element": j, "spec": spec, "lo": lo, "hi": hi, "named": named,
                                     "name": el or k, "signal": signal, "whole": width in (None, 1)})
    return (best[2], []) if best else (None, notes)


def _range(series: list, stat: dict[str, Any], element: int | None) -> tuple[float, float]:
    """min, max over the episodes' series (LeRobot's stats cover the first data file only), else over the stat."""
    vals = [v for x in series if x is not None for v in (x[1][np.isfinite(x[1])],) if len(v)]
    if vals:
        return float(min(v.min() for v in vals)), float(max(v.max() for v in vals))
    if element is not None and "element_min" in stat:
        return stat["element_min"][element], stat["element_max"][element]
    return stat["min"], stat["max"]


def _whole_key(grip: dict[str, Any] | None) -> str | None:
    """The key a gripper candidate takes whole (a scalar, a length-1 array, an array named like a gripper): left out of
    the state; None when the gripper is one element of a wider array (the state keeps the array)."""
    return grip["key"] if grip and (grip["whole"] or _GRIPPER.search(grip["key"])) else None


def _step_gripper_lines(grip: dict[str, Any], action: str | None, action_stat: dict[str, Any], fps: float,
                        closed_name: tuple[re.Pattern, str] | None = None, default_cmd: tuple[int, float, float, str] | None = None
                        ) -> tuple[str, list[str]]:
    """(the [fields] gripper line, the [gripper] section) of ``_step_gripper``'s candidate: the command is the action
    dimension it follows, else ``default_cmd`` (the format's convention), else carf's defaults commented out."""
    signal = grip["signal"]
    follow = signal["follow"] if signal else None
    line = f"gripper = {_q(grip['spec'])}  # {_evidence_text(grip['named'], signal, fps, grip['lo'], grip['hi'])}"
    larger_open, why = _direction_by(follow, grip["name"], closed_name)
    cmd = default_cmd
    if follow is not None:
        j, width = signal["dim"]["element"], _width(action_stat)
        lo_c, hi_c = _range(signal["dim"]["series"], action_stat, j)
        cmd = ((j or 0) - (width or 1), lo_c, hi_c, f"{signal['dim']['label']}, which the gripper follows")
    return line, _section_lines(grip["spec"], grip["lo"], grip["hi"], larger_open, why, cmd)


# ---- HDF5 -----------------------------------------------------------------------------------------
def _hdf5(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    info = infos[0]
    stats = {s["path"]: s for s in info.get("stats", [])}
    varies = {v["field"] for v in varying}
    keys = [k for k, _ in info["fields"]]
    numeric = [k for k in keys if k.startswith("obs/") and k in stats and "image" not in k and k not in varies
               and not _OUTCOME.search(k[4:])]
    action = "actions" if "actions" in stats else None
    grip, grip_notes = _step_gripper(infos, stats, [k for k in numeric if not _constant(stats[k])] or
                                     [k for k in ("states",) if k in stats], action, HDF5_FPS)
    usable = [k for k in numeric if not _GRIPPER.search(k) and k != _whole_key(grip)]
    constant = [k for k in usable if _constant(stats[k])]
    obs = [k for k in usable if k not in constant]
    state = obs or [k for k in ("states",) if k in stats and not _constant(stats[k])]
    env = info.get("notes", {}).get("env")
    task = (f"task = {_q(env)}  # the `env` attribute of data/ (ingest takes it from each file)" if env else
            f"task = {_q(Path(info['path']).stem)}  # CHECK: the file names no env; `carf export` needs a task")
    lines = [_header(infos), '[source]\nformat = "hdf5"', task, f'fps = {HDF5_FPS}  # CHECK: HDF5 has no timestamps; '
             f'robosuite records at {HDF5_FPS} Hz\n', "[fields]"]
    for k in sorted(varies & set(keys)):
        lines.append(f"# left out: {k} has a per-step length that varies between demos")
    for k in constant:
        lines.append(f"# left out: {k} is {_num(stats[k]['min'])} in every sampled row (it tells the scorer and the "
                     "policy nothing)")
    outcomes = [k for k in keys if k in stats and _OUTCOME.search(k.rsplit("/", 1)[-1])]
    if state:
        lines.append("# state: " + ("the obs/ keys of the first demo (images and the gripper left out)" if obs else
                                    "no obs/ keys: the simulator state vector (CHECK)"))
        lines += [f"#   {k}: {_describe(stats[k])}" for k in state]
    lines.append(f"state = {_list(state)}" if state else '# state = "obs/<key>"  # CHECK: none found')
    if action:
        lines.append(f"action = {_q(action)}  # the robomimic / robosuite key; {_describe(stats[action])}")
    else:
        lines.append('# action = "actions"  # CHECK: no `actions` key')
    ee = next((k for k in keys if k.startswith("obs/") and k in stats and _EE_ARRAY.search(k)
               and stats[k].get("len") in ([3, 3], None)), None)
    if ee:
        lines.append(f"ee_pos = {_q(ee)}  # named like an end-effector position; {_describe(stats[ee])}")
    lines += grip_notes
    grip_lines: list[str] = []
    if grip is not None:
        a = stats[action] if action else {}
        robosuite = (-1, a["element_min"][-1], a["element_max"][-1], "CHECK: actions[-1], robosuite's gripper command") \
            if "element_min" in a else None
        line, grip_lines = _step_gripper_lines(grip, action, a, HDF5_FPS, default_cmd=robosuite)
        lines.append(line)
    elif action is not None:
        s = stats[action]
        lo = s["element_min"][-1] if "element_min" in s else -1.0
        hi = s["element_max"][-1] if "element_max" in s else 1.0
        lines.append('gripper = "actions[-1]"  # the gripper command (robosuite: -1 open, +1 closed)')
        grip_lines = ["[gripper]", f"# actions[-1]: observed {_num(lo)} .. {_num(hi)}",
                      f"open = {_num(lo)}", f"closed = {_num(hi)}"]
    else:
        lines.append("# gripper: none found; without one every episode is one subtask (K = 1)")
    lines.append("")
    if grip_lines:
        d = GripperSection()
        lines += grip_lines if grip is not None else grip_lines + [
            f"action_index = {d.action_index}  # CHECK: the gripper command in `actions`",
            f"action_open = {d.action_open:g}", f"action_closed = {d.action_closed:g}", ""]
    masks = info.get("notes", {}).get("masks")
    lines.append("[labels]")
    if outcomes:
        lines += [f"# outcome-like keys, kept out of state and action: {', '.join(outcomes)}"]
    if masks:
        lines += [f"# masks found: {masks}", 'success = ["mask"]', 'success_mask = "success"  # CHECK',
                  'failure_mask = "failed"  # CHECK']
    else:
        lines += ["# no mask/ lists: raw robosuite demos hold the successful demonstrations only",
                  'all = "success"  # CHECK',
                  '# with failed demos marked in a CSV sidecar (columns episode_id, success; ids "<file stem>/demo_N"):',
                  '# success = ["csv"]', '# csv = "labels.csv"']
    return "\n".join(lines).rstrip() + "\n"


# ---- ROS bags (.db3, .bag): the MCAP draft, with the bag's format and typestore -------------------
def _rosbag(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    """The MCAP draft (a bag's inspect info has the same topics), under ``format = "rosbag"``; a .db3 without message
    definitions gets the typestore it was decoded with, marked CHECK."""
    source = '[source]\nformat = "rosbag"\n'
    store = next((i.get("typestore") for i in infos if i.get("typestore")), None)
    if store:
        source += (f"typestore = {_q(store)}  # CHECK: the bag carries no message definitions; name the ROS distro it "
                   "was recorded with\n")
    return _mcap(infos, varying).replace('[source]\nformat = "mcap"\n', source, 1)


# ---- Zarr replay buffers (diffusion_policy / UMI) -------------------------------------------------
def _zarr(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    info = infos[0]
    stats = {s["path"]: s for s in info.get("stats", [])}
    types = dict(info["fields"])
    varies = {v["field"] for v in varying}
    images = [k for k, d in types.items() if d.startswith("uint8[") and d.count(",") >= 2]
    numeric = [k for k in stats if k not in images and k not in varies and "min" in stats[k]]
    action = next((k for k in numeric if _ACTION.search(k)), None)
    steps = [k for k in numeric if k != action and not re.search(r"timestamp|demo_(start|end)", k)]
    grip, grip_notes = _step_gripper(infos, stats, [k for k in steps if not _constant(stats[k]) and not _OUTCOME.search(k)],
                                     action, ZARR_FPS)
    state = [k for k in steps if k != _whole_key(grip)]
    lines = [_header(infos), '[source]\nformat = "zarr"',
             f"fps = {ZARR_FPS}  # CHECK: a replay buffer has no timestamps; its control rate (diffusion_policy Push-T: "
             f"{ZARR_FPS} Hz)\n", "[fields]", f"# keys of data/: {', '.join(types)}"]
    for k in sorted(varies & set(types)):
        lines.append(f"# left out: {k} has a per-step length that varies")
    lines.append(f"state = {_list(state)}" if state else '# state = "<key>"  # CHECK: none found')
    lines.append(f"action = {_q(action)}" if action else "# action: no action-like key (without it steps.action is empty)")
    lines += grip_notes
    grip_lines: list[str] = []
    if grip is not None:
        line, grip_lines = _step_gripper_lines(grip, action, stats.get(action, {}), ZARR_FPS)
        lines.append(line)
    else:
        lines.append("# gripper: none found; without one every episode is one subtask (K = 1)")
    lines += [""] + grip_lines
    lines += _camera_lines(images, types)
    lines += ["[labels]", "# a replay buffer holds no outcome: a CSV with columns episode_index (position in "
              "meta/episode_ends) and success,", "# or the store's folder (success/ or failure/)",
              'success = ["csv", "path"]', 'csv = "labels.csv"  # CHECK']
    return "\n".join(lines).rstrip() + "\n"


# ---- RLDS / TFDS builder folders (Open X-Embodiment, DROID) ---------------------------------------
def _rlds(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    """State from the numeric ``steps/observation/*`` tensors, action ``steps/action``, the Image features as
    cameras, the gripper by name (else a two-valued last action dimension: a gripper command), and success from
    what the dataset has: ``episode_metadata/file_path`` folders, an outcome flag, the last reward."""
    info = infos[0]
    stats = {s["path"]: s for s in info.get("stats", [])}
    types = dict(info["fields"])
    varies = {v["field"] for v in varying}
    obs = "steps/observation/"
    numeric = [k for k in types if k.startswith(obs) and k in stats and "min" in stats[k] and k not in varies]
    constant = [k for k in numeric if _constant(stats[k])]
    state = [k for k in numeric if k not in constant and not _OUTCOME.search(k[len(obs):])]
    action = "steps/action" if "steps/action" in stats else next(
        (k for k in stats if k.startswith("steps/") and _ACTION.search(k[6:]) and k not in varies), None)
    grip, grip_notes = _step_gripper(infos, stats, state, action, RLDS_FPS)
    state = [k for k in state if k != _whole_key(grip)]
    images = [k for k, d in types.items() if d.startswith("image ") and d.endswith(" per step")]
    lines = [_header(infos), '[source]\nformat = "rlds"',
             f"fps = {RLDS_FPS}  # CHECK: RLDS steps have no timestamps; the control rate (DROID: {RLDS_FPS} Hz)",
             "# task: each episode's steps/language_instruction" if "steps/language_instruction" in types else
             f"task = {_q(info.get('notes', {}).get('dataset', 'rlds').split(' ')[0])}  # CHECK: no language_instruction",
             "", "[fields]"]
    for k in sorted(varies & set(types)):
        lines.append(f"# left out: {k} has a per-step length that varies")
    for k in constant:
        lines.append(f"# left out: {k} is {_num(stats[k]['min'])} in every sampled step")
    lines += [f"#   {k}: {_describe(stats[k])}" for k in state]
    lines.append(f"state = {_list(state)}" if state else '# state = "steps/observation/<feature>"  # CHECK: none found')
    lines.append(f"action = {_q(action)}  # {_describe(stats[action])}" if action else
                 "# action: no steps/action (without it steps.action is empty)")
    lines += grip_notes
    grip_lines: list[str] = []
    if grip is not None:
        line, grip_lines = _step_gripper_lines(grip, action, stats.get(action, {}), RLDS_FPS, closed_name=(
            re.compile("position"), "its name says position: DROID's gripper_position is 0 open .. 1 closed"))
        lines.append(line)
    elif action is not None and len(levels := sorted({round(float(v[-1]), 6) for v in
                                                       stats[action].get("element_values", [])})) == 2:
        lines.append(f"gripper = {_q(action + '[-1]')}  # takes two values only, {_num(levels[0])} and "
                     f"{_num(levels[1])}: a gripper command (CHECK)")
        grip_lines = ["[gripper]", f"open = {_num(levels[0])}  # CHECK", f"closed = {_num(levels[1])}  # CHECK",
                      f"action_open = {_num(levels[0])}", f"action_closed = {_num(levels[1])}", ""]
    else:
        lines.append("# gripper: none found; without one every episode is one subtask (K = 1)")
    lines += [""] + grip_lines
    lines += _camera_lines(images, types, strip=obs)
    rules, why = [], []
    outcome = info.get("notes", {}).get("outcome")
    if outcome:
        rules.append("path")
        why.append(f"# {outcome}")
    flags = [k for k, d in types.items() if k.startswith("episode_metadata/") and _OUTCOME.search(k[17:])
             and not d.startswith(("image", "text"))]
    if flags:
        rules.append("metadata")
        why.append(f"# {flags[0]}: an outcome flag ({types[flags[0]]})")
    if "steps/reward" in types:
        rules.append("reward")
        why.append("# steps/reward: the last step's reward > 0 means success (CHECK: sparse rewards only)")
    lines += ["[labels]", *why]
    if rules:
        lines.append(f"success = {_list(rules)}")
        if flags:
            lines.append(f"metadata_key = {_q(flags[0][17:])}")
    else:
        lines += ["# no outcome in the dataset: a CSV sidecar (columns episode_id, success)", 'success = ["csv"]',
                  'csv = "labels.csv"  # CHECK']
    return "\n".join(lines).rstrip() + "\n"


# ---- LeRobot (v2.x, v3) ---------------------------------------------------------------------------
def _lerobot(infos: list[dict[str, Any]], varying: list[dict[str, Any]]) -> str:
    """State ``observation.state`` (else the numeric ``observation.*`` features), action ``action``, the gripper by
    its signal or its name (a feature's, or an element's in info.json's ``names``), else a gripper-named element of the
    action (the command), the image features as cameras, and success from ``next.success`` when the data have it."""
    from carf_data.ingest.sources.lerobot import FPS_WITHOUT_INFO

    info = infos[0]
    stats = {s["path"]: s for s in info.get("stats", [])}
    types = dict(info["fields"])
    names = info.get("names", {})
    varies = {v["field"] for v in varying}
    fps = float(info.get("notes", {}).get("fps") or FPS_WITHOUT_INFO)
    obs = [k for k in stats if k.startswith("observation.") and k not in varies and "min" in stats[k]
           and not types.get(k, "").startswith(("image", "video")) and not _OUTCOME.search(k[12:])]
    action = "action" if "action" in stats else None
    grip, grip_notes = _step_gripper(infos, stats, [k for k in obs if not _constant(stats[k])], action, fps, names)
    state = [k for k in (["observation.state"] if "observation.state" in obs else obs) if k != _whole_key(grip)]
    folder = re.sub(r"\W+", "_", Path(info["path"]).name).strip("_") or "task"
    lines = [_header(infos), '[source]\nformat = "lerobot"',
             f"# fps: {_num(fps)}, from meta/info.json" if info.get("notes", {}).get("fps") else
             f"# fps: meta/info.json names none: the frames' timestamps (else {_num(fps)})",
             "# task: each episode's task_index in the tasks file" if "task_index" in types else
             f"task = {_q(folder)}  # CHECK: no task_index column (the folder's name); `carf export` needs one",
             "", "[fields]"]
    for k in sorted(varies & set(types)):
        lines.append(f"# left out: {k} has a per-frame length that varies")
    lines += [f"#   {k}: {_describe(stats[k])}" + (f" ({', '.join(names[k])})" if names.get(k) else "") for k in state]
    lines.append(f"state = {_list(state)}" if state else '# state = "observation.<feature>"  # CHECK: none found')
    lines.append(f"action = {_q(action)}  # {_describe(stats[action])}" + (
        f" ({', '.join(names['action'])})" if names.get("action") else "") if action else
        "# action: no `action` feature (without it steps.action is empty)")
    lines += grip_notes
    grip_lines: list[str] = []
    a = stats.get(action, {})
    cmd = next((j for j, n in enumerate(names.get("action") or []) if _GRIPPER.search(n)), None) \
        if _width(a) == len(names.get("action") or []) else None
    if grip is not None:
        line, grip_lines = _step_gripper_lines(grip, action, a, fps, default_cmd=None if cmd is None else (
            cmd - _width(a), a["element_min"][cmd], a["element_max"][cmd], f"action[{cmd}], named {names['action'][cmd]}"))
        lines.append(line)
    elif cmd is not None and "element_min" in a:
        lo, hi = a["element_min"][cmd], a["element_max"][cmd]
        lines.append(f"gripper = {_q(f'action[{cmd}]')}  # the action names it {names['action'][cmd]}: the gripper "
                     "command (CHECK)")
        grip_lines = ["[gripper]", f"open = {_num(lo)}  # CHECK", f"closed = {_num(hi)}  # CHECK",
                      f"action_index = {cmd - _width(a)}", f"action_open = {_num(lo)}", f"action_closed = {_num(hi)}", ""]
    else:
        lines.append("# gripper: none found; without one every episode is one subtask (K = 1)")
    lines += [""] + grip_lines
    # image features (embedded) and video features (decoded from videos/ at each frame's time) alike
    lines += _camera_lines([k for k, d in types.items() if d.startswith(("image", "video"))], types)
    lines.append("[labels]")
    if "next.success" in types:
        s = stats.get("next.success", {})
        seen = f", {_num(s['min'])} .. {_num(s['max'])} {info.get('notes', {}).get('ranges', '')}".rstrip() \
            if "min" in s else ""
        lines += [f"# next.success: {types['next.success']} per frame{seen}; an episode succeeded if any of its frames "
                  "says so", 'success = ["next.success"]']
    else:
        lines += ["# no next.success column: labels from the folder names (success/ or failure/ above the dataset)",
                  'success = ["path"]',
                  '# success = ["csv"]  # instead: a CSV sidecar (columns episode_id, success; ids "<folder>/episode_NNNNNN")',
                  '# csv = "labels.csv"']
    return "\n".join(lines).rstrip() + "\n"
