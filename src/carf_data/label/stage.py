"""The `label` stage: subtasks for every episode, progress labels and synthetic failures for the
successful ones (section III-A of the paper).

Reads ``episodes`` and ``steps``; writes ``subtasks`` (every episode, failed ones too: the viewer
draws their boundaries), ``labels`` (steps of successful episodes), ``synthetic`` (perturbed variants
of successful episodes), and fills ``episodes.num_subtasks``. The three label tables are published by
one manifest update, so a crash leaves the previous labelling readable; ``episodes`` parts are
rewritten in place under their own names (each atomically), so the one-part-per-source layout that
`carf ingest` relies on to skip unchanged sources survives labelling.

Idempotent: the stage's fingerprint covers its config, the gripper convention and the parts of
``episodes`` and ``steps``; a second run with the same config finds it current (and every episode's
num_subtasks filled) and writes nothing. Recording a new labelling marks the stages downstream
(score, audit, view) stale.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.state_layout import object_starts
from carf_data.core.store import Dataset, fingerprint
from carf_data.label import progress as P
from carf_data.label import subtasks as ST
from carf_data.label import synthetic as SY
from carf_data.label import synthetic_kinds as SK
from carf_data.label.config import LabelConfig

STAGE = "label"
PHASES = ("read", "segment", "label", "synthetic", "write")


@dataclass
class LabelSummary:
    episodes: int = 0
    labelled: int = 0  # successful episodes, whose steps got progress labels
    failed: int = 0
    unknown: int = 0  # success is null: subtasks only
    steps: int = 0
    label_rows: int = 0
    k_histogram: dict[int, int] = field(default_factory=dict)
    no_change: int = 0  # episodes with no gripper change (K = 1)
    no_change_successful: int = 0  # ... of which successful (a failed no-grasp episode is expected)
    no_change_examples: list[str] = field(default_factory=list)  # the first few of them (carf.json stays small)
    no_change_chatter: int = 0  # ... of which had gripper changes, all shorter than min_dwell (debounced as chatter)
    no_gripper: int = 0  # episodes with no gripper signal at all (none mapped): K = 1, no synthetic variants
    dwell_steps: list[int] = field(default_factory=list)  # min_dwell in steps: [fewest, most] over the episodes
    variants: int = 0
    synthetic_rows: int = 0
    perturbed_steps: int = 0
    skipped: bool = False  # already current: nothing written

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["k_histogram"] = {str(k): v for k, v in self.k_histogram.items()}
        d.pop("skipped")
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], skipped: bool) -> LabelSummary:
        d = dict(d)
        d["k_histogram"] = {int(k): v for k, v in d.get("k_histogram", {}).items()}
        return cls(**d, skipped=skipped)


class NoGripperChangeWarning(UserWarning):
    """Episodes whose gripper never changes state get one subtask (K = 1)."""


class NoGripperWarning(UserWarning):
    """Episodes with no gripper signal (the mapping names none) get one subtask (K = 1) and no synthetic variants."""


def _gripper_convention(ds: Dataset) -> dict[str, Any]:
    ingest = ds.stage("ingest")
    if ingest is None:
        raise CarfError("has no ingest record in carf.json", path=str(ds.path), hint="run `carf ingest SRC --out DS` first")
    return dict(ingest.get("config", {}).get("gripper") or {})


def _fingerprint(ds: Dataset, config: LabelConfig, gripper: dict[str, Any]) -> str:
    cfg = asdict(config)
    # Left out where it changes nothing (no object_offset) and at the value it had before it was a knob, so
    # that those labels stay current; a dataset labelled at the old default is relabelled at the new one.
    if SK.OBJECT_OFFSET not in (config.kinds or ()) or tuple(config.object_shift) == SK.LEGACY_OBJECT_SHIFT:
        del cfg["object_shift"]
    return fingerprint({"config": cfg, "gripper": gripper,
                        "inputs": {t: ds.parts(t) for t in (S.EPISODES, S.STEPS)}})


def _read_steps(ds: Dataset, episodes: pl.DataFrame, state: bool = False) -> tuple[pl.DataFrame, np.ndarray]:
    """Steps sorted by (episode, step) in the order of ``episodes`` (sorted by id), and the offsets
    (``state``: read the state column too)."""
    cols = [S.EPISODE_ID, S.STEP, S.GRIPPER, S.ACTION] + ([S.STATE] if state else [])
    steps = ds.scan(S.STEPS).select(cols).sort(S.EPISODE_ID, S.STEP).collect()
    counts = steps.group_by(S.EPISODE_ID, maintain_order=True).len()
    ids = episodes[S.EPISODE_ID]
    if counts.height != ids.len() or not (counts[S.EPISODE_ID] == ids).all():
        have = set(counts[S.EPISODE_ID].to_list())
        want = set(ids.to_list())
        missing, extra = sorted(want - have), sorted(have - want)
        eid = (missing or extra)[0]
        what = "has no steps" if missing else "has steps but no row in `episodes`"
        raise CarfError(f"{what} ({len(missing)} without steps, {len(extra)} without an episode row)",
                        path=str(ds.path), episode=eid, hint="re-run `carf ingest`")
    lens = counts["len"].to_numpy().astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(lens)])
    expected = np.arange(len(steps)) - np.repeat(offsets[:-1], lens)
    bad = np.flatnonzero(steps[S.STEP].to_numpy() != expected)
    if len(bad):
        e = int(np.searchsorted(offsets, bad[0], side="right") - 1)
        raise CarfError("steps are not numbered 0..n-1 without gaps or repeats", path=str(ds.path),
                        episode=ids[e], hint="re-run `carf ingest`")
    declared = episodes[S.NUM_STEPS].to_numpy()
    off = np.flatnonzero(declared != lens)
    if len(off):
        e = int(off[0])
        raise CarfError(f"episodes.num_steps is {declared[e]} but `steps` has {lens[e]} rows", path=str(ds.path),
                        episode=ids[e], hint="re-run `carf ingest`")
    return steps, offsets


def _gripper_array(ds: Dataset, steps: pl.DataFrame, ids: pl.Series, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gripper signal (0 open .. 1 closed) and, per episode, whether it has none at all.

    A dataset without any gripper value (a robot without a gripper: the mapping names none) is held
    open throughout, so every episode gets K = 1, as the paper's segmentation gives it. In a dataset
    that has a gripper, an episode without one, or with some missing steps, is an error: the mapping
    or the gripper topic was wrong for it."""
    g = steps[S.GRIPPER].cast(pl.Float32).fill_null(np.nan).to_numpy()
    missing = np.isnan(g)
    none = np.zeros(len(ids), bool)
    if missing.any():
        eid_of = ST.episode_ids(offsets)
        per_ep = np.bincount(eid_of[missing], minlength=len(ids))
        lens = np.diff(offsets)
        none = per_ep == lens
        if none.any() and not none.all():
            e = int(np.flatnonzero(none)[0])
            raise CarfError(
                f"has no gripper signal ({int(none.sum())} of {len(ids)} episode(s) with steps.gripper empty) while "
                "the others have one, so it cannot be split into subtasks like them", path=str(ds.path),
                episode=ids[e], hint='map the gripper for every file (`gripper = "<topic>.<field>"` under [fields]) '
                                     "and re-run `carf ingest`")
        partial = np.flatnonzero((per_ep > 0) & ~none)
        if len(partial):
            e = int(partial[0])
            first = int(np.flatnonzero(missing[offsets[e]:offsets[e + 1]])[0])
            raise CarfError(f"gripper is missing or NaN at {int(per_ep[e])} step(s), first at step {first}",
                            path=str(ds.path), episode=ids[e],
                            hint="check the gripper topic's rate against [clock] max_staleness_ms and re-run `carf ingest`")
        g = np.where(missing, np.float32(0.0), g)
    return np.clip(g, 0.0, 1.0), none


def _action_matrix(ds: Dataset, col: pl.Series, ids: list[str], offsets: np.ndarray) -> np.ndarray:
    """The action list column as an (N, D) float32 matrix (every step of a dataset has one D)."""
    lens = col.list.len().to_numpy()
    if len(lens) and (lens != lens[0]).any():
        e = int(np.searchsorted(offsets, int(np.flatnonzero(lens != lens[0])[0]), side="right") - 1)
        raise CarfError("action vectors differ in length across steps", path=str(ds.path), episode=ids[e],
                        hint="ingest episodes of one rig (one mapping) into one dataset")
    dim = int(lens[0]) if len(lens) else 0
    values = col.explode().cast(pl.Float32).to_numpy()
    return values.reshape(len(lens), dim)


def _list_column(matrix: np.ndarray) -> pa.Array:
    rows, dim = matrix.shape
    offsets = pa.array(np.arange(rows + 1, dtype=np.int32) * np.int32(dim))
    return pa.ListArray.from_arrays(offsets, pa.array(matrix.reshape(-1), pa.float32()))


def label_dataset(ds: Dataset, config: LabelConfig | None = None, *, force: bool = False,
                  on_phase: Callable[[str], None] | None = None) -> LabelSummary:
    """Label ``ds`` (see the module docstring). ``on_phase(name)`` is called as each of PHASES ends."""
    config = config or LabelConfig()
    if not config.objects:  # the objects the mapping names ([fields] objects), when --objects gives none
        named = object_starts(ds.manifest, str(ds.path))
        config = replace(config, objects=named) if named else config
    config = config.resolved()  # the default kinds follow the objects: recorded and fingerprinted as resolved
    config.validate()
    done = on_phase or (lambda name: None)
    gripper_cfg = _gripper_convention(ds)
    fp = _fingerprint(ds, config, gripper_cfg)
    outputs = (S.SUBTASKS, S.LABELS, S.SYNTHETIC)
    if not force and ds.is_current(STAGE, fp) and all(ds.has(t) for t in outputs) and _num_subtasks_filled(ds):
        for name in PHASES:
            done(name)
        return LabelSummary.from_json(ds.stage(STAGE).get("summary", {}), skipped=True)

    order = ds.read(S.EPISODES).sort(S.EPISODE_ID)
    ids = order[S.EPISODE_ID]
    steps, offsets = _read_steps(ds, order, state=any(k in SK.NEEDS_OBJECTS for k in config.kinds))
    g, no_gripper = _gripper_array(ds, steps, ids, offsets)
    done("read")

    dwell = ST.dwell_steps(config.min_dwell, order[S.FPS].cast(pl.Float64).fill_null(np.nan).to_numpy())
    subtask, k, k_raw = ST.segment_detail(g, offsets, config.close_threshold, config.open_threshold, dwell,
                                          config.rescale, config.min_swing)
    done("segment")

    success = order[S.SUCCESS].fill_null(False).to_numpy().astype(bool)
    prog = P.progress_labels(subtask, offsets, config.beta, config.t0)
    eid = ST.episode_ids(offsets)
    in_success = success[eid]
    ids_arrow = ids.to_arrow()
    step_arrow = pa.array(steps[S.STEP].to_numpy(), pa.int32())
    rows = np.flatnonzero(in_success)
    labels = pa.table({
        S.EPISODE_ID: ids_arrow.take(pa.array(eid[rows])), S.STEP: step_arrow.take(pa.array(rows)),
        S.SUBTASK: pa.array(subtask[rows], pa.int16()), S.PROGRESS: pa.array(prog[rows], pa.float32()),
    })
    sp_ep, sp_k, sp_start, sp_end = ST.spans(subtask, offsets)
    subtasks = pa.table({
        S.EPISODE_ID: ids_arrow.take(pa.array(sp_ep)), S.SUBTASK: pa.array(sp_k, pa.int16()),
        S.START_STEP: pa.array(sp_start, pa.int32()), S.END_STEP: pa.array(sp_end, pa.int32()),
    })
    done("label")

    # Synthetic failures flip the gripper: an episode without one has nothing to flip.
    synthetic, syn = _synthetic_table(ds, config, gripper_cfg, steps, ids, offsets, success & ~no_gripper, g, prog)
    done("synthetic")

    changeless = (k == 1) & ~no_gripper
    no_change = ids.filter(pl.Series(changeless)).head(10).to_list()
    no_change_successful = int((success & changeless).sum())
    summary = LabelSummary(
        episodes=len(k), labelled=int(success.sum()),
        failed=int(order[S.SUCCESS].not_().sum()),  # nulls stay null and are not counted
        unknown=int(order[S.SUCCESS].is_null().sum()), steps=int(offsets[-1]), label_rows=len(rows),
        k_histogram=dict(sorted(Counter(k.tolist()).items())), no_change=int(changeless.sum()),
        no_change_successful=no_change_successful, no_change_examples=no_change,
        no_change_chatter=int((changeless & (k_raw > 1)).sum()), no_gripper=int(no_gripper.sum()),
        dwell_steps=[int(dwell.min()), int(dwell.max())] if len(dwell) else [],
        variants=syn[0], synthetic_rows=syn[1], perturbed_steps=syn[2],
    )
    _publish(ds, {S.SUBTASKS: subtasks, S.LABELS: labels, S.SYNTHETIC: synthetic},
             dict(zip(ids.to_list(), k.tolist(), strict=True)), config, fp, summary)
    done("write")
    if summary.no_gripper:
        warnings.warn(no_gripper_message(summary), NoGripperWarning, stacklevel=2)
    if no_change:
        warnings.warn(no_change_message(summary, config), NoGripperChangeWarning, stacklevel=2)
    return summary


def no_gripper_message(s: LabelSummary) -> str:
    return (f"{s.no_gripper} episode(s) have no gripper signal (the mapping names none): one subtask each "
            "(K = 1, a single progress ramp at the end) and no synthetic failures (they flip the gripper)")


def no_change_message(s: LabelSummary, config: LabelConfig) -> str:
    """The K = 1 warning, saying how many of them only had changes shorter than the dwell (debounced as chatter)."""
    chatter = (f"; {s.no_change_chatter} of them had gripper changes, all shorter than --min-dwell "
               f"{config.min_dwell:g} s and debounced as chatter (lower --min-dwell if they were real)"
               if s.no_change_chatter else "")
    return (f"{s.no_change} episode(s) ({s.no_change_successful} successful) have no gripper change and get K = 1 "
            f"(first: {s.no_change_examples[0]}){chatter}; if they should have subtasks, check the gripper field or "
            "--min-swing")


def _synthetic_table(ds: Dataset, config: LabelConfig, gripper_cfg: dict[str, Any], steps: pl.DataFrame,
                     ids: pl.Series, offsets: np.ndarray, success: np.ndarray, g: np.ndarray,
                     prog: np.ndarray) -> tuple[pa.Table, tuple[int, int, int]]:
    """The `synthetic` table and (variants, rows, perturbed steps)."""
    empty = S.SCHEMAS[S.SYNTHETIC].empty_table()
    ep_idx = np.flatnonzero(success)
    if config.variants == 0 or len(ep_idx) == 0:
        return empty, (0, 0, 0)
    missing = [key for key in ("action_index", "action_open", "action_closed") if key not in gripper_cfg]
    if missing:
        raise CarfError(f"carf.json has no gripper command convention ({', '.join(missing)} missing under "
                        "stages.ingest.config.gripper), needed to flip the gripper command", path=str(ds.path),
                        hint="add action_index, action_open, action_closed under [gripper] in the mapping and "
                             "re-run `carf ingest`, or pass --variants 0")
    lens = np.diff(offsets)
    sel = np.flatnonzero(success[ST.episode_ids(offsets)])  # the steps of successful episodes, in order
    tables, rows, perturbed = [], 0, 0
    sub_offsets = np.concatenate([[0], np.cumsum(lens[ep_idx])])
    eids = [ids[int(e)] for e in ep_idx]
    action = _action_matrix(ds, steps[S.ACTION].gather(sel), eids, sub_offsets)
    index = int(gripper_cfg["action_index"])
    if not -action.shape[1] <= index < action.shape[1]:
        raise CarfError(f"gripper action_index {index} is outside the action vector (dimension {action.shape[1]})",
                        path=str(ds.path), hint="fix [gripper] action_index in the mapping and re-run `carf ingest`")
    keys = np.array([SY.episode_key(e) for e in eids], np.uint64)
    state = None
    if any(k in SK.NEEDS_OBJECTS for k in config.kinds):
        state = _action_matrix(ds, steps[S.STATE].gather(sel), eids, sub_offsets)
        if max(config.objects) + 2 >= state.shape[1]:
            raise CarfError(f"--objects {max(config.objects)}: an object's x, y, z do not fit in the state "
                            f"(dimension {state.shape[1]})", path=str(ds.path),
                            hint="give the index of each object's x in `state`")
    for kind in config.kinds:
        if kind == SK.FLIP:
            out = SY.make_synthetic(g[sel], action, prog[sel], sub_offsets, keys, action_index=index,
                                    action_open=float(gripper_cfg["action_open"]),
                                    action_closed=float(gripper_cfg["action_closed"]), variants=config.variants,
                                    perturbations=config.perturbations, width=config.width, seed=config.seed)
            grip, out_state, name = out.gripper, None, SK.variant_name(kind)
        else:
            out = SK.make_kind(kind, action, prog[sel], sub_offsets, keys, action_index=index,
                               variants=config.variants, width=config.width, seed=config.seed, state=state,
                               objects=config.objects, object_shift=config.object_shift)
            grip, out_state, name = g[sel][out.row], out.state, SK.variant_name(kind)
        tables.append(_variant_table(eids, config.variants, name, out, grip, out_state))
        rows += len(out.step)
        perturbed += int(out.perturbed.sum())
    return pa.concat_tables(tables), (len(eids) * config.variants * len(config.kinds), rows, perturbed)


def _variant_table(eids: list[str], variants: int, name: str, out, gripper: np.ndarray,
                   state: np.ndarray | None) -> pa.Table:
    """The `synthetic` rows of one kind's variants (ids <episode>#<name><v>)."""
    variant_ids = pa.array([f"{e}#{name}{v}" for e in eids for v in range(variants)])
    pair = pa.array(out.episode * variants + out.variant)
    n = len(out.step)
    return pa.table({
        S.VARIANT_ID: variant_ids.take(pair), S.EPISODE_ID: pa.array(eids).take(pa.array(out.episode)),
        S.STEP: pa.array(out.step, pa.int32()), S.GRIPPER: pa.array(gripper, pa.float32()),
        S.ACTION: _list_column(out.action), S.PERTURBED: pa.array(out.perturbed),
        S.PROGRESS: pa.array(out.progress, pa.float32()),
        S.STATE: _state_column(n, out.perturbed, state),
    }, schema=S.SCHEMAS[S.SYNTHETIC])


def _state_column(n: int, perturbed: np.ndarray, state: np.ndarray | None) -> pa.Array:
    """The synthetic `state` column: ``state`` (the perturbed rows' states, in order) on the perturbed
    rows, null elsewhere (the source's state); all null when the kind leaves the state alone."""
    kind = S.SCHEMAS[S.SYNTHETIC].field(S.STATE).type
    if state is None:
        return pa.nulls(n, kind)
    counts = np.where(perturbed, state.shape[1], 0).astype(np.int32)
    offsets = pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, pa.array(state.reshape(-1), pa.float32()), mask=pa.array(~perturbed))


def _num_subtasks_filled(ds: Dataset) -> bool:
    """False if some episode has no num_subtasks (e.g. `carf ingest` rewrote its part since)."""
    return ds.read(S.EPISODES, [S.NUM_SUBTASKS])[S.NUM_SUBTASKS].null_count() == 0


def _fill_num_subtasks(ds: Dataset, k_by_id: dict[str, int]) -> None:
    """Rewrite the `episodes` parts whose num_subtasks is not K yet, each under its own name.

    Keeping the part names keeps the table as `carf ingest` laid it out (one part per source, which
    it checks to skip unchanged sources); each file is replaced atomically. One scan finds the parts
    to rewrite, so a relabel that leaves K unchanged rewrites none."""
    paths = ds.checked_part_paths(S.EPISODES)
    if not paths:
        return
    current = pl.scan_parquet([str(p) for p in paths], include_file_paths="_path", glob=False).collect()
    want = current[S.EPISODE_ID].replace_strict(k_by_id, return_dtype=pl.Int16)
    stale = set(current.filter(current[S.NUM_SUBTASKS].ne_missing(want))["_path"].to_list())
    if not stale:
        return
    filled = current.with_columns(want.alias(S.NUM_SUBTASKS)).filter(pl.col("_path").is_in(list(stale)))
    by_path = filled.partition_by("_path", as_dict=True, include_key=False)
    for part, path in zip(ds.parts(S.EPISODES), paths, strict=True):
        if str(path) in stale:
            ds.write_part(S.EPISODES, by_path[(str(path),)], part=part)


def _publish(ds: Dataset, tables: dict[str, pa.Table], k_by_id: dict[str, int], config: LabelConfig, fp: str,
             summary: LabelSummary) -> None:
    """Write the new parts, fill episodes.num_subtasks, then switch the three tables and the stage
    record in one manifest save (a crash before it leaves the previous labels listed)."""
    new = {t: ds.write_part(t, data) for t, data in tables.items()}
    _fill_num_subtasks(ds, k_by_id)
    for t, part in new.items():
        entry = ds.manifest["tables"].get(t, {})
        meta = {k: v for k, v in entry.items() if k not in ("parts", "updated")}
        ds.set_parts(t, [part], meta)
    ds.record_stage(STAGE, asdict(config), fp, outputs_changed=True, save=False, summary=summary.to_json())
    ds.save_manifest()
    for t in tables:
        ds.sweep(t, keep=[new[t]])
