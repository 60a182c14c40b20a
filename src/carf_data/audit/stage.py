"""`carf audit`: calibrate tau1 / tau2 on held-out data instead of hand-tuning them (the paper names
hand-tuned thresholds as a limitation).

For each task, tau1 and tau2 are swept over a grid in units of 1/K (plus the pair in use and the
default pair); for each pair the audit reports the class fractions over the chunks of failed episodes
and the held-out detection measures of ``carf_data.score.detection``. The recommended pair, per task:

    tau2* = argmax recall            subject to false_alarm <= budget
            (ties: lower false alarm, then the larger |tau2|, the more conservative repulsion)
    tau1* = min tau1 > tau2*         subject to progressive_false_alarm <= budget
            (the smallest such tau1 keeps the most progressive chunks)

If no value meets the budget, the one with the lowest rate is taken and the report says so. Recall and
false alarm depend on tau2 only, the progressive measures on tau1 only; class fractions on both.

Where failed episodes record a ``failure_step``, the report also gives the class shares before /
spanning / after the failure per failure mode (``carf_data.score.failure_position``) at the pair in use and
at the recommended one: a pair can meet the false-alarm budget and still call post-failure chunks
progressive. The estimated blind spot (``carf_data.score.blind_spot``: how scorers trained without
one synthetic kind classify it) is given at the same two pairs, from the g `carf score` stored.

With annotations (`carf annotate`), every pair is also scored by its agreement with them on the
annotated chunks (Cohen's kappa, per-class precision / recall; ``agreement.py``), and
``target="annotations"`` (`--target annotations`) recommends instead the pair of highest kappa
within the false-alarm budget. The report says how many chunks were annotated and warns below
``min_annotated_chunks``.

Writes ``report.md`` with PNG plots (matplotlib, Agg): a histogram of g over all failed chunks per K
with the thresholds in use (solid) and recommended (dashed), and recall / false alarm against tau2.
Reads stored scores and the held-out table only: no model call.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from carf_data.annotate import annotations
from carf_data.audit import agreement
from carf_data.audit.config import GRID, TARGETS, AuditConfig  # noqa: F401 - GRID: audit.GRID
from carf_data.core import defaults, outputs
from carf_data.core import schema as S
from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset, atomic_write_bytes, fingerprint
from carf_data.score import blind_spot, detection, failure_position, segments, thresholds
from carf_data.score import checks as score_checks
from carf_data.score import stage as score

STAGE = "audit"
AUDIT_DIR = "audit"
REPORT = "report.md"
@dataclass
class AuditResult:
    table: pl.DataFrame  # one row per (task, tau1, tau2)
    recommended: dict[str, dict[str, Any]]  # task -> {"tau1", "tau2", "K", "budget_met", metrics...}
    current: dict[str, dict[str, Any]]  # task -> the pair in use with its metrics
    report: Path
    plots: list[Path] = field(default_factory=list)
    notices: list[str] = field(default_factory=list)
    # "in use" / "recommended" -> failure_position.summary at that pair (None: no failure_step recorded)
    failure_position: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    annotated: dict[str, dict[str, int]] = field(default_factory=dict)  # task -> annotated chunks, episodes
    # "in use" / "recommended" -> blind_spot.summary at that pair (None: `carf score` never estimated it)
    blind_spot: dict[str, dict[str, Any] | None] = field(default_factory=dict)


def _grid(k: int, grid: tuple[float, ...], sign: float, extra: list[float]) -> list[float]:
    return sorted({round(sign * x / k, 6) for x in grid} | {round(v, 6) for v in extra})


def sweep(failed_g: np.ndarray, heldout: pl.DataFrame | None, tau1s: list[float], tau2s: list[float],
          horizon: int) -> pl.DataFrame:
    """Class fractions of ``failed_g`` and held-out measures for every pair with tau2 < tau1."""
    empty = {"recall": None, "recall_drop": None, "false_alarm": None, "progressive_false_alarm": None,
             "progressive_recall": None}
    h = heldout if heldout is not None and len(heldout) else None
    # Held-out measures split by threshold: tau2-only and tau1-only, computed once per value.
    by_t2 = {t2: (detection.heldout_metrics(h, np.inf, t2, horizon) if h is not None else empty) for t2 in tau2s}
    by_t1 = {t1: (detection.heldout_metrics(h, t1, -np.inf, horizon) if h is not None else empty) for t1 in tau1s}
    n = max(len(failed_g), 1)
    rows = []
    for t1 in tau1s:
        prog = float((failed_g >= t1).sum()) / n if len(failed_g) else None
        for t2 in tau2s:
            if not t2 < t1:
                continue
            fc = float((failed_g <= t2).sum()) / n if len(failed_g) else None
            rows.append({"tau1": t1, "tau2": t2, "progressive": prog, "failure_critical": fc,
                         "indeterminate": None if prog is None else 1.0 - prog - fc,
                         "recall": by_t2[t2]["recall"], "recall_drop": by_t2[t2]["recall_drop"],
                         "false_alarm": by_t2[t2]["false_alarm"],
                         "progressive_false_alarm": by_t1[t1]["progressive_false_alarm"],
                         "progressive_recall": by_t1[t1]["progressive_recall"]})
    return pl.DataFrame(rows, schema={"tau1": pl.Float64, "tau2": pl.Float64, **{
        c: pl.Float64 for c in ("progressive", "failure_critical", "indeterminate", "recall", "recall_drop",
                                "false_alarm", "progressive_false_alarm", "progressive_recall")}})


def recommend(table: pl.DataFrame, budget: float) -> dict[str, Any]:
    """The recommended pair from one task's sweep (rule in the module docstring)."""
    t2 = table.group_by("tau2").agg(pl.col("recall").first(), pl.col("false_alarm").first())
    if t2["false_alarm"].null_count() == len(t2):
        return {"tau1": None, "tau2": None, "budget_met": False, "reason": "no held-out data"}
    ok2 = t2.filter(pl.col("false_alarm") <= budget)
    met2 = len(ok2) > 0
    pick2 = (ok2.sort(["recall", "false_alarm", "tau2"], descending=[True, False, False], nulls_last=True) if met2
             else t2.sort(["false_alarm", "tau2"]))
    tau2 = float(pick2["tau2"][0])
    t1 = table.filter(pl.col("tau2") == tau2).select("tau1", "progressive_false_alarm").unique().sort("tau1")
    ok1 = t1.filter(pl.col("progressive_false_alarm") <= budget)
    met1 = len(ok1) > 0
    tau1 = float(ok1["tau1"][0]) if met1 else float(t1.sort(["progressive_false_alarm", "tau1"])["tau1"][0])
    return {"tau1": tau1, "tau2": tau2, "budget_met": met1 and met2}


def _row(table: pl.DataFrame, tau1: float, tau2: float) -> dict[str, Any]:
    r = table.filter((pl.col("tau1") - tau1).abs() < 1e-9, (pl.col("tau2") - tau2).abs() < 1e-9)
    return r.row(0, named=True) if len(r) else {"tau1": tau1, "tau2": tau2}


def audit_dataset(ds: Dataset, config: AuditConfig = AuditConfig(), out: Path | None = None) -> AuditResult:
    """Sweep, recommend, plot and write the report (to ``out``, default ``DS/audit/``)."""
    st = ds.stage(score.STAGE)
    if st is None or not ds.has(S.SCORES):
        raise CarfError("has no scores to audit", path=str(ds.path), hint="run `carf score DS` first")
    if not 0 <= config.false_alarm_budget <= 1:
        raise CarfError(f"--budget (the false-alarm budget) must lie in [0, 1], got {config.false_alarm_budget}")
    if config.target not in TARGETS:
        raise CarfError(f"--target must be one of {', '.join(TARGETS)}, got {config.target!r}")
    target = (outputs.claim(out, "audit", "--out") if out is not None  # before the sweep: never a user's folder
              else outputs.claim(ds.subpath(AUDIT_DIR), "audit", "DS/audit", owned=True))
    notices = []
    if ds.is_stale("score"):
        notices.append("the scores are stale (labels changed since `carf score`): re-run `carf score DS`")
    horizon = int(st["config"].get("horizon", defaults.CHUNK_HORIZON))
    current = score.stored_thresholds(ds) or {}
    episodes = ds.read(S.EPISODES).select(S.EPISODE_ID, pl.col(S.TASK).fill_null(""), S.SUCCESS, S.FAILURE_MODE,
                                          S.FAILURE_STEP)
    failed = ds.read(S.SCORES, [S.EPISODE_ID, S.START_STEP, S.IMPORTANCE]).join(
        episodes.filter(pl.col(S.SUCCESS) == False), on=S.EPISODE_ID)  # noqa: E712
    heldout = score.read_heldout(ds)
    if heldout is None or not len(heldout):
        notices.append("no held-out data (fewer than 2 successful episodes, or --val-share 0): "
                       "recall and false alarm cannot be measured")
    n_failed = int((episodes[S.SUCCESS] == False).sum())  # noqa: E712
    if not len(failed):
        notices += score_checks.sample_warnings(n_failed, int(episodes[S.SUCCESS].sum()), {}, "the audit") or [
            "no failed episodes: class fractions are empty"]

    tables, recommended, at_current, at_default, annotated = [], {}, {}, {}, {}
    ann = annotations.read(ds)
    for task, th in sorted(current.items()):
        k = int(th["K"])
        d1, d2 = thresholds.default_thresholds(k)
        tau1s = _grid(k, config.tau1_grid, 1.0, [th["tau1"], d1])
        tau2s = _grid(k, config.tau2_grid, -1.0, [th["tau2"], d2])
        h = None if heldout is None else heldout.filter(pl.col(S.TASK) == task)
        g = failed.filter(pl.col(S.TASK) == task)[S.IMPORTANCE].to_numpy()
        t = sweep(g, h, tau1s, tau2s, horizon)
        chunks = agreement.annotated_chunks(failed.filter(pl.col(S.TASK) == task), ann)
        t = t.join(agreement.sweep(chunks[S.IMPORTANCE].to_numpy(), agreement.person_codes(chunks), tau1s, tau2s),
                   on=["tau1", "tau2"], how="left", maintain_order="left")
        annotated[task] = {"chunks": len(chunks), "episodes": chunks[S.EPISODE_ID].n_unique()}
        notices += _annotation_notices(task, len(chunks), config)
        rec = {"K": k, **recommend(t, config.false_alarm_budget)}
        if config.target == "annotations" and (by_kappa := agreement.recommend(t, config.false_alarm_budget)):
            rec = {"K": k, **by_kappa}
        if rec["tau1"] is None:
            rec.update(tau1=round(d1, 6), tau2=round(d2, 6))
            notices.append(f"task {task or '(none)'}: nothing held out, the recommendation is the default pair")
        elif t["recall"].null_count() == len(t):
            notices.append(f"task {task or '(none)'}: no held-out synthetic failures, so recall is unmeasured; "
                           "tau2 is chosen by false alarm alone (run `carf label` with --variants > 0)")
        elif not rec["budget_met"]:
            notices.append(f"task {task or '(none)'}: no threshold keeps the false-alarm rates within "
                           f"{config.false_alarm_budget:g}; the lowest-rate values are recommended")
        rec.update({k2: v for k2, v in _row(t, rec["tau1"], rec["tau2"]).items() if k2 not in ("tau1", "tau2")})
        notices += _sample_notices(task, h, rec)
        recommended[task] = rec
        at_current[task] = {"K": k, **_row(t, round(th["tau1"], 6), round(th["tau2"], 6))}
        at_default[task] = {"K": k, **_row(t, round(d1, 6), round(d2, 6))}
        tables.append(t.with_columns(pl.lit(task).alias(S.TASK), pl.lit(k).alias("K")).select(
            S.TASK, "K", *t.columns))
    table = pl.concat(tables) if tables else pl.DataFrame()
    position = {name: _position(failed, episodes, pairs, horizon)
                for name, pairs in (("in use", at_current), ("recommended", recommended))}
    blind = {name: score.blind_spot_at(ds, pairs) for name, pairs in (("in use", at_current),
                                                                      ("recommended", recommended))}

    out = target.path
    outputs.begin(target)
    plots = _plots(out, failed, current, recommended, table, config, horizon)
    report = out / REPORT
    atomic_write_bytes(report, _markdown(ds, table, current, {"default": at_default, "in use": at_current,
                                                              "recommended": recommended}, plots, config, notices,
                                         out, position, annotated, blind).encode())
    outputs.finish(target, [REPORT, *(Path(p).relative_to(out).as_posix() for p in plots)])
    ds.manifest.setdefault("metrics", {})[STAGE] = {"recommended": recommended, "current": at_current,
                                                    "default": at_default,
                                                    "false_alarm_budget": config.false_alarm_budget,
                                                    failure_position.KEY: position, blind_spot.KEY: blind,
                                                    "target": config.target, "annotated": annotated,
                                                    "report": str(report)}
    ds.record_stage(STAGE, asdict(config), fingerprint({"score": st.get("fingerprint"), "audit": asdict(config)}),
                    outputs_changed=False)
    return AuditResult(table, recommended, at_current, report, plots, notices, position, annotated, blind)


def _position(failed: pl.DataFrame, episodes: pl.DataFrame, pairs: dict[str, dict[str, Any]],
              horizon: int) -> dict[str, Any] | None:
    """failure_position.summary of the failed chunks classified with each task's pair in ``pairs``."""
    t1 = failed[S.TASK].replace_strict({t: v["tau1"] for t, v in pairs.items()}, default=np.inf,
                                       return_dtype=pl.Float64).to_numpy()
    t2 = failed[S.TASK].replace_strict({t: v["tau2"] for t, v in pairs.items()}, default=-np.inf,
                                       return_dtype=pl.Float64).to_numpy()
    scores = failed.with_columns(pl.Series(S.SEGMENT_CLASS, segments.classify(failed[S.IMPORTANCE].to_numpy(), t1, t2),
                                           dtype=pl.String))
    return failure_position.summary(scores, episodes, horizon)

def _sample_notices(task: str, heldout: pl.DataFrame | None, rec: dict[str, Any]) -> list[str]:
    """The recommended pair's recall and false alarm judged by how many held-out samples they rest on."""
    if heldout is None or not len(heldout):
        return []
    syn = heldout.filter((pl.col(detection.KIND) == detection.KIND_SYNTHETIC) & pl.col(detection.ONSET).is_not_null())
    counts = {"heldout_failures": syn[detection.SEQUENCE].n_unique(),
              "heldout_success_chunks": int((heldout[detection.KIND] == detection.KIND_SUCCESS).sum()),
              "recall": rec.get("recall"), "false_alarm": rec.get("false_alarm")}
    name = task or "(none)"
    out = [f"task {name}: the recommended pair's {w[len('held-out '):]}" if w.startswith("held-out ") else w
           for w in score_checks.sample_warnings(1, 0, counts)]
    if rec.get("recall") == 0 and counts["heldout_failures"]:
        out.append(f"task {name}: the recommended pair detects none of the {counts['heldout_failures']} held-out "
                   "synthetic failures (recall 0): it is chosen by false alarm alone; look at the segments "
                   "(`carf view DS`) before applying it")
    return out


def _annotation_notices(task: str, n: int, config: AuditConfig) -> list[str]:
    name = task or "(none)"
    if n == 0:
        return [f"task {name}: no annotated chunks, so the pairs are recommended by detection (annotate with "
                "`carf annotate`)"] if config.target == "annotations" else []
    if n < config.min_annotated_chunks:
        return [f"task {name}: only {n} annotated chunk(s) (fewer than {config.min_annotated_chunks}): the agreement "
                "with the annotations is too few to trust"]
    return []


def _plots(out: Path, failed: pl.DataFrame, current, recommended, table: pl.DataFrame,
           config: AuditConfig, horizon: int) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    by_k: dict[int, list[str]] = {}
    for task, th in current.items():
        by_k.setdefault(int(th["K"]), []).append(task)
    for k, tasks in sorted(by_k.items()):
        g = failed.filter(pl.col(S.TASK).is_in(tasks))[S.IMPORTANCE].to_numpy()
        fig, ax = plt.subplots(figsize=(7, 3.5))
        if len(g):
            ax.hist(g, bins=config.bins, color="0.55")
        for task in tasks:
            for v, style, name in ((current[task]["tau1"], "-", "tau1"), (current[task]["tau2"], "-", "tau2"),
                                   (recommended[task]["tau1"], "--", "tau1*"), (recommended[task]["tau2"], "--", "tau2*")):
                color = "tab:green" if name.startswith("tau1") else "tab:red"
                ax.axvline(v, color=color, linestyle=style, label=f"{name} = {v:.3g}")
        ax.set(xlabel="importance g = p[t+H-1] - p[t]", ylabel="chunks of failed episodes",
               title=f"K = {k} ({', '.join(t or '(no task)' for t in tasks)}): {len(g)} chunks")
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles, strict=True))
        ax.legend(uniq.values(), uniq.keys(), fontsize=8)
        fig.tight_layout()
        p = out / f"importance_K{k}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    if len(table) and table["false_alarm"].null_count() < len(table):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for task in sorted(current):
            t2 = table.filter(pl.col(S.TASK) == task).group_by("tau2").agg(
                pl.col("recall").first(), pl.col("false_alarm").first()).sort("tau2")
            x = t2["tau2"].to_numpy() * current[task]["K"]
            ax.plot(x, t2["recall"].to_numpy(), "o-", label=f"recall {task}")
            ax.plot(x, t2["false_alarm"].to_numpy(), "s--", label=f"false alarm {task}")
        ax.axhline(config.false_alarm_budget, color="0.5", linewidth=0.8, label="false-alarm budget")
        ax.set(xlabel="tau2 x K", ylabel="share", ylim=(-0.02, 1.02),
               title=f"held-out detection (first failure-critical chunk within H = {horizon} steps)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = out / "detection.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _fmt(v) -> str:
    return "–" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


def _position_markdown(position: dict[str, dict[str, Any] | None]) -> list[str]:
    lines = ["", "## Classes before / spanning / after the recorded failure_step", "",
             "Chunks of failed episodes that record a `failure_step` f, by where they lie: before (ends before f), "
             "spans (contains f), after (starts at or after f). Recall: share of episodes whose first "
             "failure-critical chunk starts within H steps of f.", ""]
    for name, summ in position.items():
        lines.append(f"- {name}: {failure_position.headline(summ)}")
    lines += ["", "| pair | failure mode | position | chunks | progressive | failure-critical | indeterminate | recall |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, summ in position.items():
        for mode, per in (summ or {}).get("modes", {}).items():
            for pos in failure_position.POSITIONS:
                if pos in per:
                    v = per[pos]
                    lines.append(f"| {name} | {mode} | {pos} | {v['chunks']} | " + " | ".join(
                        _fmt(v[c]) for c in failure_position.FAILED_CLASSES) + f" | {_fmt(per.get('recall'))} |")
    return lines


def _blind_spot_markdown(blind: dict[str, dict[str, Any] | None]) -> list[str]:
    lines = ["", "## Estimated blind spot (no failure_step needed)", "",
             "Each synthetic kind held out in turn: a scorer trained on the other kinds scores the held-out "
             "successful episodes' variants of that kind; the share of their post-perturbation chunks called "
             "progressive, per kind, and its mean over kinds (docs/method.md §2.7).", ""]
    lines += [f"- {name}: {blind_spot.headline(summ)}" for name, summ in blind.items()]
    kinds = list(dict.fromkeys(k for summ in blind.values() for k in (summ or {}).get("kinds", {})))
    if kinds:
        lines += ["", "| pair | estimate | " + " | ".join(kinds) + " |", "| --- | --- |" + " --- |" * len(kinds)]
        for name, summ in blind.items():
            per = (summ or {}).get("kinds", {})
            lines.append(f"| {name} | {_fmt((summ or {}).get(blind_spot.ESTIMATE))} | " + " | ".join(
                _fmt(per.get(k, {}).get(S.PROGRESSIVE)) for k in kinds) + " |")
    return lines


def _markdown(ds, table, current, pairs: dict[str, dict], plots, config, notices, out: Path,
              position: dict[str, dict[str, Any] | None], annotated: dict[str, dict[str, int]],
              blind: dict[str, dict[str, Any] | None]) -> str:
    cols = ["tau1", "tau2", "progressive", "failure_critical", "indeterminate", "recall", "recall_drop",
            "false_alarm", "progressive_false_alarm", "progressive_recall", *agreement.COLUMNS]
    lines = [f"# Threshold audit: `{ds.path}`", "",
             f"False-alarm budget: {config.false_alarm_budget:g}. Recall: share of held-out synthetic failures "
             "whose first failure-critical chunk starts within H steps of the first perturbation. False alarm: "
             "share of held-out successful chunks called failure-critical. Class fractions: over the chunks "
             "of failed episodes.", ""]
    lines += [f"> {n}" for n in notices] + ([""] if notices else [])
    lines += _agreement_lines(config, annotated)
    lines += ["| task | K | pair | tau1 | tau2 | recall | false alarm | progressive | failure-critical | indeterminate "
              "| kappa |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for task in sorted(current):
        for name, per_task in pairs.items():
            r = per_task[task]
            lines.append(f"| {task or '(none)'} | {current[task]['K']} | {name} | " + " | ".join(
                _fmt(r.get(c)) for c in ("tau1", "tau2", "recall", "false_alarm", "progressive",
                                         "failure_critical", "indeterminate", "kappa")) + " |")
    if len(current) == 1:
        r = next(iter(pairs["recommended"].values()))
        lines += ["", f"Apply: `carf score {ds.path} --tau1 {r['tau1']:g} --tau2 {r['tau2']:g}` "
                      "(re-classifies from the stored scores; no retraining)."]
    if any(position.values()):
        lines += _position_markdown(position)
    if any(blind.values()):
        lines += _blind_spot_markdown(blind)
    lines += [""] + [f"![{p.stem}]({p.relative_to(out)})" for p in plots]
    for task in sorted(current):
        t = table.filter(pl.col(S.TASK) == task)
        lines += ["", f"## Sweep: task {task or '(none)'} (K = {current[task]['K']})", "",
                  "| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
        lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in t.iter_rows(named=True)]
    return "\n".join(lines) + "\n"


def _agreement_lines(config: AuditConfig, annotated: dict[str, dict[str, int]]) -> list[str]:
    """How many chunks were annotated, and what the recommendation optimised."""
    n = sum(a["chunks"] for a in annotated.values())
    if not n:
        return ["Annotations: none (`carf annotate` adds them; kappa below is then empty).", ""]
    per = "; ".join(f"{task or '(none)'}: {a['chunks']} chunks in {a['episodes']} episodes"
                    for task, a in sorted(annotated.items()))
    aim = ("the recommended pair maximises kappa within the false-alarm budget (`--target annotations`)"
           if config.target == "annotations" else "the recommendation is by detection (`--target annotations` "
           "would maximise kappa)")
    return [f"Annotations: {n} annotated chunks ({per}). Kappa: Cohen's kappa of the pair's classes against the "
            f"person's on those chunks; {aim}. Per-class precision and recall are in the sweep tables.", ""]
