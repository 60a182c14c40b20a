"""`carf experiment report`: the records of an experiment as the paper's tables and a figure.

- **Table II** (the paper's layout): one column per (task, setting), one row per method: the success
  rate pooled over seeds and scenes, and its relative change against success_only, (p - p0) / p0.
- **Intervals and spread**: per cell, the Wilson 95 % interval over all rollouts, the per-seed rates,
  and the paired comparison against success_only: the difference in points with its scene-clustered
  bootstrap 95 % interval (all seeds of a scene resampled together), the per-seed paired differences
  and their standard deviation, and McNemar's exact p as a secondary figure; carf against attract_only.
- **Seeds**: which seeds trained, which scenes tested and which calibrated (disjoint from the test's).
- **Records**: current, stale (with the reasons) and without provenance. A (cell, method) shows its
  current records only; one with none shows its stale records, marked †, and says so.
- **Table III** (the ablation): success_only, attraction only, repulsion only, both.
- **The paper's claims, per cell** (``claims``): supported / contradicted / cannot tell, from current records only.
- **Repulsion activity**: per method and cell, the share of batches with R > 0 and the mean of
  lambda2 R / L_suc.
- **What the margin sees** (``margin_report``, from the run folders present): per method and cell, the
  failure-critical / progressive error ratio at the end and in the last epoch, and a picture of the
  per-chunk errors per class.
- **Datasets** and **calibration**: what each cell trained on; success_only at other success counts.

Nothing here is typed by hand: every figure is computed from the records under ``<results>/records``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from carf_data.core.errors import CarfError
from carf_train.config import ALL_DATA, ATTRACT_ONLY, CARF, CGFM, METHODS, REPEL_ONLY, SUCCESS_ONLY
from carf_train.experiment import claims, margin_report
from carf_train.experiment.config import ExperimentConfig, own_options
from carf_train.experiment.plan import baseline_runs, calibrations, cells, digest, read_record, runs
from carf_train.experiment.provenance import Status, judge_calibration, judge_run, read
from carf_train.experiment.stats import paired_test, wilson_interval

ABLATION = (SUCCESS_ONLY, ATTRACT_ONLY, REPEL_ONLY, CARF)
LABELS = {SUCCESS_ONLY: "Success-only IL", ALL_DATA: "All-data IL", CGFM: "CGFM", CARF: "CARF",
          ATTRACT_ONLY: "attraction only", REPEL_ONLY: "repulsion only",
          "ra_bc": "RA-BC", "carf_chunk": "carf_chunk (extension)", "carf_soft": "carf_soft (extension)"}
STALE_MARK = "†"


def statuses(exp: ExperimentConfig) -> dict[tuple[str, str, int], tuple[str, Status]]:
    """(cell key, method, seed) -> (record path, its status) for every run of ``exp`` and the success_only
    runs it pairs against (its own, or its ``baseline``'s)."""
    digests: dict[str, str | None] = {}
    out = {(r.cell.key, r.method, r.seed): (str(r.record), judge_run(r, digests)) for r in runs(exp)}
    if exp.baseline_from is not None:
        for (key, seed), r in baseline_runs(exp).items():
            out[(key, SUCCESS_ONLY, seed)] = (str(r.record), judge_run(r, digests))
    return out


def collect(exp: ExperimentConfig, st: dict | None = None) -> tuple[dict[tuple[str, str], dict[int, dict[str, Any]]],
                                                                   dict[tuple[str, str], int]]:
    """(cell key, method) -> {seed: record}: its current records, or where it has none its stale ones; and
    (cell key, method) -> how many stale records it has beside what is shown (shown stale: -n)."""
    st = statuses(exp) if st is None else st
    cur: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    old: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for (key, m, seed), (_, s) in st.items():
        if s.record is not None and s.state != "missing":
            (cur if s.current else old).setdefault((key, m), {})[seed] = s.record
    data, stale = {}, {}
    for km in dict.fromkeys([*cur, *old]):
        if km in cur:
            data[km] = cur[km]
            if km in old:
                stale[km] = len(old[km])
        else:
            data[km] = old[km]
            stale[km] = -len(old[km])
    return data, stale


def _pooled(recs: dict[int, dict[str, Any]]) -> tuple[int, int]:
    return sum(r["successes"] for r in recs.values()), sum(r["scenes"] for r in recs.values())


def _paired(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]):
    """A against B on the seeds both have: (seeds x scenes) tables when every seed saw the same scenes (the
    experiment's design: the scenes are the bootstrap's clusters), else every (seed, scene) its own."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    for s in seeds:
        if a[s]["initial_seeds_digest"] != b[s]["initial_seeds_digest"]:
            raise CarfError(f"seed {s}: two runs were evaluated on different scenes, so they do not pair",
                            hint="check eval_seed and scenes of the experiment (and of its baseline)")
    xa = [a[s]["outcomes"] for s in seeds]
    xb = [b[s]["outcomes"] for s in seeds]
    if len({a[s]["initial_seeds_digest"] for s in seeds}) == 1:
        return paired_test(np.array(xa), np.array(xb))
    return paired_test(np.concatenate(xa), np.concatenate(xb))


def _methods(exp: ExperimentConfig) -> list[str]:
    """The paper's methods in its order, the other training methods, then the file's own [method] ones."""
    order = [SUCCESS_ONLY, ALL_DATA, CGFM, CARF, ATTRACT_ONLY, REPEL_ONLY, *METHODS, *exp.methods]
    return [m for m in dict.fromkeys(order) if m in exp.methods]


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _options(opts: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in sorted(opts.items()))


def _variants(exp: ExperimentConfig) -> list[str]:
    """One line per (task, setting, method) whose options are not its cell's defaults."""
    out = []
    for c in cells(exp):
        for m in exp.methods:
            v = c.variant(m)
            if v:
                out.append(f"{c.task.name} ({c.setting}) {m}: {_options(v)}")
    return out


def _seeds_section(exp: ExperimentConfig) -> list[str]:
    from carf_train.evaluate import episode_seeds

    test = episode_seeds(exp.eval_seed, exp.scenes)
    lines = ["## Seeds: which did what", "",
             f"- **Training**: seeds {', '.join(map(str, exp.seeds))}: every method of a cell once per seed.",
             f"- **Test scenes**: `eval_seed = {exp.eval_seed}`, {exp.scenes} scenes (initial conditions and "
             f"sampling noise; digest {digest(test)}), the same for every run of every cell: the paired "
             "comparisons resample these scenes.",
             f"- **Recordings**: `record_seed = {exp.record_seed}` (success i has seed record_seed + i)."]
    if any(t.calibrate for t in exp.tasks):
        cal = exp.calibration_scenes_seed
        shared = len(set(episode_seeds(cal, exp.scenes)) & set(test))
        lines.append(f"- **Calibration** (the success count per task): success_only at training seed 0, on the "
                     f"calibration scenes `calibration_seed = {cal}` ({exp.scenes} scenes, {shared} shared with "
                     "the test scenes).")
    if exp.baseline_from is not None:
        lines.append(f"- **Baseline**: success_only's records come from `{exp.baseline_from.name}` (its runs at "
                     "the same cells, seeds and scenes), not trained again here.")
    return [*lines, ""]


def build(exp: ExperimentConfig) -> tuple[str, dict[str, Any]]:
    """The report's Markdown and the numbers behind it (for the figure and for tests)."""
    st = statuses(exp)
    data, stale = collect(exp, st)
    cs = cells(exp)
    methods = _methods(exp)
    shown_methods = methods if SUCCESS_ONLY in methods else [SUCCESS_ONLY, *methods]
    nseeds = len(exp.seeds)
    lines = [f"# Experiment `{exp.name}`", "",
             f"From `{exp.path.name}`: {len(exp.methods)} methods x {nseeds} training seeds x {exp.scenes} evaluation "
             f"scenes per cell, {exp.steps} optimiser steps per run for every method"
             + "".join(f" ({t.name}: {t.steps})" for t in exp.tasks if t.steps)
             + "".join(f"; {t.name} trains with {_options(c)}" for t in exp.tasks
                       if (c := own_options(t.train)))
             + ", normalisation fitted on the successful episodes and shared by every method of a cell. Every "
             "figure below is computed by `carf experiment report` from the records in `records/`.", ""]
    var = _variants(exp)
    if var:
        lines += ["Variants (options that are not their cell's defaults; each has records of its own):", "",
                  *[f"- {v}" for v in var], ""]
    lines += _seeds_section(exp)
    own = [s for (k, m, _), (_, s) in st.items() if m in exp.methods]
    n_cur = sum(s.current for s in own)
    n_stale = sum(s.stale for s in own)
    n_noprov = sum(1 for s in own if s.record is not None and not s.provenance)
    lines += [f"Records: {n_cur} of {len(own)} runs current, {n_stale} stale, {len(own) - n_cur - n_stale} missing"
              + (f"; {n_noprov} carry no provenance (written before records did)" if n_noprov else "")
              + f". A method's current records only are shown in a cell; where it has none, its stale ones, "
              f"marked {STALE_MARK}.", ""]
    numbers: dict[str, Any] = {"cells": {}, "records": {"current": n_cur, "stale": n_stale, "total": len(own),
                                                        "without_provenance": n_noprov}}

    def mark(key: str, m: str) -> str:
        n = stale.get((key, m), 0)
        return f" {STALE_MARK}" if n < 0 else ""

    # ---- Table II -------------------------------------------------------------------------------
    lines += ["## Table II: success rate (relative change against success-only)", ""]
    header = "| Dataset & methods | " + " | ".join(f"{c.task.name} ({c.setting})" for c in cs) + " |"
    lines += [header, "|" + " --- |" * (len(cs) + 1)]
    succ_row = ["Success data"] + [str(c.task.successes) for c in cs]
    fail_row = ["Failure data"] + [f"{c.task.injected} injected + {c.task.natural} natural" for c in cs]
    lines += ["| " + " | ".join(succ_row) + " |", "| " + " | ".join(fail_row) + " |"]
    for m in shown_methods:
        row = [LABELS.get(m, m) + (" (baseline)" if m not in exp.methods else "")]
        for c in cs:
            recs = data.get((c.key, m), {})
            base = data.get((c.key, SUCCESS_ONLY), {})
            if not recs:
                row.append("–")
                continue
            k, n = _pooled(recs)
            p = k / n
            cell = f"{p:.3f}"
            if m != SUCCESS_ONLY and base:
                k0, n0 = _pooled({s: base[s] for s in recs if s in base}) if set(recs) & set(base) else _pooled(base)
                p0 = k0 / n0 if n0 else float("nan")
                cell += f" ({100 * (p - p0) / p0:+.1f}%)" if p0 > 0 else " (n/a)"
            if len(recs) < nseeds:
                cell += f" [{len(recs)}/{nseeds} seeds]"
            row.append(cell + mark(c.key, m))
            numbers["cells"].setdefault(c.key, {})[m] = {"successes": k, "rollouts": n, "rate": p,
                                                         "seeds": sorted(recs), "stale": stale.get((c.key, m), 0) < 0}
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")

    # ---- per cell: intervals, spread, paired tests --------------------------------------------------
    for c in cs:
        base = data.get((c.key, SUCCESS_ONLY), {})
        base_stale = stale.get((c.key, SUCCESS_ONLY), 0) < 0
        lines += [f"## {c.task.name}, {c.setting}: intervals, seed spread and paired tests", "",
                  "| method | successes / rollouts | rate % (Wilson 95 %) | per seed % | vs success-only: "
                  "diff, points (scene bootstrap 95 %) | per-seed diffs, points (sd) | McNemar p (A only / B only) "
                  "| repulsion active % | mean λ2·R / L_suc |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for m in shown_methods:
            recs = data.get((c.key, m), {})
            if not recs:
                lines.append(f"| {m} | – | – | – | – | – | – | – | – |")
                continue
            k, n = _pooled(recs)
            lo, hi = wilson_interval(k, n)
            per_seed = ", ".join(_pct(recs[s]["success_rate"]) for s in sorted(recs))
            test = _paired(recs, base) if m != SUCCESS_ONLY else None
            num = numbers["cells"][c.key][m]
            num.update(wilson95=(lo, hi), per_seed=[recs[s]["success_rate"] for s in sorted(recs)])
            if test is not None:
                against = f" {STALE_MARK}" if base_stale != (stale.get((c.key, m), 0) < 0) else ""
                vs = f"{100 * test.diff:+.1f} ({100 * test.ci95[0]:+.1f} .. {100 * test.ci95[1]:+.1f}){against}"
                sd = f" ({100 * test.seed_sd:.1f})" if not math.isnan(test.seed_sd) else ""
                spread = ", ".join(f"{100 * d:+.1f}" for d in test.seed_diffs) + sd
                mc = f"{test.p_mcnemar:.3g} ({test.a_only} / {test.b_only})"
                num["vs_success_only"] = test.__dict__
            else:
                vs = spread = mc = "–"
            act = [r["repulsion_active"] for r in recs.values() if r.get("repulsion_active") is not None]
            ratio = [r["repulsion_ratio"] for r in recs.values() if r.get("repulsion_ratio") is not None]
            a_s = f"{100 * np.mean(act):.1f}" if act else "–"
            r_s = f"{np.mean(ratio):.2e}" if ratio else "–"
            num["repulsion_active"], num["repulsion_ratio"] = (float(np.mean(act)) if act else None,
                                                               float(np.mean(ratio)) if ratio else None)
            lines.append(f"| {m}{mark(c.key, m)} | {k} / {n} | {_pct(k / n)} ({_pct(lo)} .. {_pct(hi)}) | {per_seed} | "
                         f"{vs} | {spread} | {mc} | {a_s} | {r_s} |")
        carf, att = data.get((c.key, CARF), {}), data.get((c.key, ATTRACT_ONLY), {})
        t = _paired(carf, att) if carf and att else None
        if t is not None:
            lines += ["", f"CARF against attraction only (paired, {t.pairs} pairs on {t.scenes} scenes): "
                          f"{100 * t.diff:+.1f} points ({100 * t.ci95[0]:+.1f} .. {100 * t.ci95[1]:+.1f}), per seed "
                          f"{', '.join(f'{100 * d:+.1f}' for d in t.seed_diffs)}; McNemar p = {t.p_mcnemar:.3g} "
                          f"({t.a_only} / {t.b_only} discordant)."]
            numbers["cells"][c.key]["carf_vs_attract_only"] = t.__dict__
        for m in exp.methods:  # a [method] variant against the method whose loss it trains with, scene for scene
            loss = exp.loss(m)
            mine, theirs = data.get((c.key, m), {}), data.get((c.key, loss), {})
            t = _paired(mine, theirs) if loss != m and mine and theirs else None
            if t is not None:
                lines += ["", f"{m} against {loss}, whose loss it trains with (paired, {t.pairs} pairs on {t.scenes} "
                              f"scenes): {100 * t.diff:+.1f} points ({100 * t.ci95[0]:+.1f} .. {100 * t.ci95[1]:+.1f}), "
                              f"per seed {', '.join(f'{100 * d:+.1f}' for d in t.seed_diffs)}; McNemar p = "
                              f"{t.p_mcnemar:.3g} ({t.a_only} / {t.b_only} discordant)."]
                numbers["cells"][c.key][f"{m}_vs_{loss}"] = t.__dict__
        hidden = {m: n for (k, m), n in stale.items() if k == c.key and n > 0}
        if hidden:
            lines += ["", "Not shown, stale beside current records: "
                      + ", ".join(f"{m} {n}" for m, n in sorted(hidden.items())) + " (see Records)."]
        lines.append("")

    # ---- Table III ------------------------------------------------------------------------------------
    abl = [m for m in ABLATION if m in shown_methods]
    if len(abl) > 1:
        lines += ["## Table III: ablation of the attraction and repulsion terms", "",
                  "| Task | " + " | ".join(f"{c.task.name} ({c.setting})" for c in cs) + " |",
                  "|" + " --- |" * (len(cs) + 1)]
        for m in abl:
            row = [LABELS.get(m, m)]
            for c in cs:
                recs = data.get((c.key, m), {})
                row.append(f"{_pooled(recs)[0] / _pooled(recs)[1]:.3f}{mark(c.key, m)}" if recs else "–")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")

    # ---- the paper's claims ---------------------------------------------------------------------------
    current: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for (key, m, seed), (_, s_) in st.items():
        if s_.current and s_.record is not None:
            current.setdefault((key, m), {})[seed] = s_.record
    claim_lines, numbers["claims"] = claims.section(cs, current, _paired, nseeds)
    lines += claim_lines

    # ---- datasets -----------------------------------------------------------------------------------
    lines += ["## Datasets", "", "| cell | episodes (success / failed) | failure modes | curated chunks "
              "(success / progressive / failure-critical) | held-out recall | false alarms | post-failure "
              "progressive rate | digest |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in cs:
        rec = read_record(c.dataset_record, c.fingerprint())
        old = rec is None and read(c.dataset_record) is not None
        rec = rec or read(c.dataset_record)
        if rec is None:
            lines.append(f"| {c.key} | – | – | – | – | – | – | – |")
            continue
        ep, cur = rec["episodes"], rec["curated_chunks"]
        metrics = _score_metrics({"m": rec.get("score_metrics", {}), "p": rec.get("failure_position") or {}})
        modes = ", ".join(f"{k} {v}" for k, v in ep["failure_modes"].items())
        lines.append(f"| {c.key}{f' {STALE_MARK}' if old else ''} | {ep['success']} / {ep['failed']} | {modes} | "
                     f"{cur.get('success', 0)} / {cur.get('progressive', 0)} / {cur.get('failure_critical', 0)} | "
                     f"{metrics['recall']} | {metrics['false_alarm']} | {metrics['post_failure']} | "
                     f"{rec.get('dataset_digest') or '–'} |")
        numbers.setdefault("datasets", {})[c.key] = rec
    lines.append("")

    # ---- calibration --------------------------------------------------------------------------------
    cals = calibrations(exp)
    if cals:
        from carf_train.evaluate import episode_seeds

        test_digest = digest(episode_seeds(exp.eval_seed, exp.scenes))
        lines += [f"## Calibration: success_only (seed 0) against the number of successful demonstrations, on "
                  f"the calibration scenes (seed {exp.calibration_scenes_seed})", "",
                  "| task | successes | steps | epochs | scenes (eval seed) | success rate % (Wilson 95 %) | record |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for cal in cals:
            s_ = judge_calibration(cal)
            rec, what = s_.record, "current" if s_.current else f"{STALE_MARK} stale: {'; '.join(s_.reasons)}"
            if rec is None and (legacy := read(cal.legacy_record)) is not None:
                rec = legacy
                what = (f"{STALE_MARK} before issue 23, " + ("on the test scenes" if legacy.get(
                    "initial_seeds_digest") == test_digest else "on other scenes"))
            if rec is None:
                lines.append(f"| {cal.cell.task.name} | {cal.successes} | {cal.cell.steps} | – | – | – | missing |")
                continue
            lo, hi = rec["wilson95"]
            lines.append(f"| {cal.cell.task.name} | {cal.successes} | {rec['steps']} | {rec['epochs']:.1f} | "
                         f"{rec['scenes']} ({rec.get('eval_seed', '–')}) | {_pct(rec['success_rate'])} "
                         f"({_pct(lo)} .. {_pct(hi)}) | {what} |")
            if s_.current:
                numbers.setdefault("calibration", {}).setdefault(cal.cell.task.name, {})[cal.successes] = \
                    rec["success_rate"]
        lines.append("")

    # ---- records and provenance -----------------------------------------------------------------------
    shown = [r for v in data.values() for r in v.values()]
    reasons: dict[str, int] = {}
    for _key, (_, s_) in st.items():
        for why in s_.reasons:
            reasons[why] = reasons.get(why, 0) + 1
    lines += ["## Records", ""]
    if reasons:
        lines += ["Stale records by reason (`carf experiment run` redoes those made from another configuration; "
                  "`--rerun-stale` redoes them all):", "", "| reason | records |", "| --- | --- |",
                  *[f"| {why} | {n} |" for why, n in sorted(reasons.items(), key=lambda x: -x[1])], ""]
    else:
        lines += ["No stale records.", ""]
    prov = [r["provenance"] for r in shown if r.get("provenance")]
    commits = sorted({f"{(p.get('git_commit') or 'unknown')[:10]}{' (dirty)' if p.get('git_dirty') else ''}"
                      for p in prov})
    vers = sorted({", ".join(f"{k} {v}" for k, v in sorted((p.get("versions") or {}).items())) for p in prov})
    machines = {json.dumps(r["machine"], sort_keys=True) for r in shown if "machine" in r}
    secs = sum(r["train_seconds"] + r["eval_seconds"] for r in shown)
    lines += ["## Provenance", "",
              f"Of the {len(shown)} records shown, {len(prov)} carry provenance"
              + (f": commits {', '.join(commits)}; versions {'; '.join(vers)}." if prov else "."),
              f"Machines: {'; '.join(sorted(machines)) or '–'}. Training + evaluation time summed over the records "
              f"shown: {secs / 3600:.2f} h of one core.", ""]
    return "\n".join(lines), numbers


def _score_metrics(stage: dict[str, Any]) -> dict[str, str]:
    """Held-out recall, false alarms and the post-failure progressive rate from the score stage record
    (whatever keys it holds: '–' where a figure is absent)."""
    flat: dict[str, Any] = {}

    def walk(d: Any, prefix: str = "") -> None:
        if isinstance(d, dict):
            for k, v in d.items():
                walk(v, f"{prefix}{k}.")
        else:
            flat[prefix[:-1]] = d

    walk(stage)

    def find(*names: str) -> str:
        for key, v in flat.items():
            if key.split(".")[-1] in names and isinstance(v, int | float):
                return f"{v:.3f}"
        return "–"

    return {"recall": find("recall"), "false_alarm": find("false_alarm"),
            "post_failure": find("post_failure_progressive_rate")}


def plot(exp: ExperimentConfig, numbers: dict[str, Any], path: Path) -> None:
    """Per cell with records, each method's pooled rate with its Wilson interval, and its per-seed rates
    as dots (four cells to a row); a method shown from stale records only is hatched and its cell's title says so."""
    from carf_train.experiment.figure import cell_axes, close

    cs = [c for c in cells(exp) if numbers["cells"].get(c.key)] or cells(exp)[:1]  # cells with records only
    methods = _methods(exp)
    methods = methods if SUCCESS_ONLY in methods else [SUCCESS_ONLY, *methods]
    fig, axes = cell_axes(len(cs))
    for ax, c in zip(axes, cs, strict=True):
        cell = numbers["cells"].get(c.key, {})
        for i, m in enumerate(methods):
            v = cell.get(m)
            if not v or "wilson95" not in v:
                continue
            lo, hi = v["wilson95"]
            color = "C2" if m == SUCCESS_ONLY else "C3" if m == CARF else "C0"
            ax.bar(i, 100 * v["rate"], color=color, alpha=0.3 if v.get("stale") else 0.6,
                   hatch="//" if v.get("stale") else None, edgecolor="0.4" if v.get("stale") else None)
            err = [[100 * max(0.0, v["rate"] - lo)], [100 * max(0.0, hi - v["rate"])]]  # no -1e-17 at k = 0
            ax.errorbar(i, 100 * v["rate"], yerr=err, color="k", capsize=3)
            ax.plot([i] * len(v["per_seed"]), [100 * x for x in v["per_seed"]], "k.", ms=4)
        base = cell.get(SUCCESS_ONLY)
        if base:
            ax.axhline(100 * base["rate"], color="C2", lw=0.8, ls="--")
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success rate % (Wilson 95 %, dots: seeds)")
        n_stale = sum(1 for m in methods if (cell.get(m) or {}).get("stale"))
        ax.set_title(f"{c.task.name}, {c.setting}" + (f"\n{STALE_MARK} hatched: stale records only ({n_stale} of "
                                                      f"{sum(1 for m in methods if cell.get(m))} methods)"
                                                      if n_stale else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    close(fig)


def write_report(exp: ExperimentConfig, out: Path | None = None) -> tuple[Path, Path]:
    md, numbers = build(exp)
    out = Path(out) if out else exp.results / f"{exp.name}.md"  # named by experiment: several share a folder
    out.parent.mkdir(parents=True, exist_ok=True)
    png = out.with_suffix(".png")
    plot(exp, numbers, png)
    found = margin_report.collect(exp)
    lines, numbers["margin"] = margin_report.section(exp, found)
    margin_png = margin_report.plot(exp, out.with_name(out.stem + "-margin.png"), found)
    if margin_png is not None:
        lines.append(f"\n![the per-chunk errors per class]({margin_png.name})")
    out.write_text(md + f"\n![the success rates per cell]({png.name})\n" + "\n".join(lines) + ("\n" if lines else ""))
    (out.with_name(out.stem + ".json")).write_text(json.dumps(numbers, indent=1, default=float) + "\n")
    return out, png
