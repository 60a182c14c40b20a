"""`carf experiment report`: the records of an experiment as the paper's tables and a figure.

- **Table II** (the paper's layout): one column per (task, setting), one row per method: the success
  rate pooled over seeds and scenes, and its relative change against success_only, (p - p0) / p0.
- **Intervals and spread**: per cell, the Wilson 95 % interval over all rollouts, the seed-to-seed
  spread (min..max of the per-seed rates), and the paired tests against success_only (difference
  in points with its paired-bootstrap 95 % interval, McNemar's exact p), and carf against attract_only.
- **Table III** (the ablation): success_only, attraction only, repulsion only, both.
- **Repulsion activity**: per method and cell, the share of batches with R > 0 and the mean of
  lambda2 R / L_suc.
- **Datasets** and **calibration**: what each cell trained on; success_only at other success counts.

Nothing here is typed by hand: every figure is computed from the records under ``<results>/records``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from carf_train.config import ALL_DATA, ATTRACT_ONLY, CARF, CGFM, METHODS, REPEL_ONLY, SUCCESS_ONLY
from carf_train.experiment.config import ExperimentConfig
from carf_train.experiment.plan import calibrations, cells, read_record, runs
from carf_train.experiment.stats import paired_test, wilson_interval

ABLATION = (SUCCESS_ONLY, ATTRACT_ONLY, REPEL_ONLY, CARF)
LABELS = {SUCCESS_ONLY: "Success-only IL", ALL_DATA: "All-data IL", CGFM: "CGFM", CARF: "CARF",
          ATTRACT_ONLY: "attraction only", REPEL_ONLY: "repulsion only",
          "carf_chunk": "carf_chunk (extension)", "carf_soft": "carf_soft (extension)"}


def collect(exp: ExperimentConfig) -> dict[tuple[str, str], dict[int, dict[str, Any]]]:
    """(cell key, method) -> {seed: record} for every finished record of ``exp``."""
    out: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for r in runs(exp):
        rec = read_record(r.record, r.fingerprint())
        if rec is not None:
            out.setdefault((r.cell.key, r.method), {})[r.seed] = rec
    return out


def _pooled(recs: dict[int, dict[str, Any]]) -> tuple[int, int]:
    return sum(r["successes"] for r in recs.values()), sum(r["scenes"] for r in recs.values())


def _paired(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]):
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    for s in seeds:
        if a[s]["initial_seeds_digest"] != b[s]["initial_seeds_digest"]:
            raise ValueError(f"seed {s}: the two runs were evaluated on different scenes")
    xa = np.concatenate([a[s]["outcomes"] for s in seeds])
    xb = np.concatenate([b[s]["outcomes"] for s in seeds])
    return paired_test(xa, xb)


def _methods(exp: ExperimentConfig) -> list[str]:
    order = [SUCCESS_ONLY, ALL_DATA, CGFM, CARF, ATTRACT_ONLY, REPEL_ONLY, *METHODS]
    return [m for m in dict.fromkeys(order) if m in exp.methods]


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def build(exp: ExperimentConfig) -> tuple[str, dict[str, Any]]:
    """The report's Markdown and the numbers behind it (for the figure and for tests)."""
    data = collect(exp)
    cs = cells(exp)
    methods = _methods(exp)
    nseeds = len(exp.seeds)
    lines = [f"# Experiment `{exp.name}`", "",
             f"From `{exp.path.name}`: {len(exp.methods)} methods x {nseeds} training seeds x {exp.scenes} evaluation "
             f"scenes per cell, {exp.steps} optimiser steps per run for every method"
             + "".join(f" ({t.name}: {t.steps})" for t in exp.tasks if t.steps)
             + "".join(f"; {t.name} trains with {', '.join(f'{k} = {v}' for k, v in sorted(t.train.items()))}"
                       for t in exp.tasks if t.train) + ", normalisation fitted on the "
             "successful episodes and shared by every method of a cell. Every figure below is computed by "
             "`carf experiment report` from the records in `records/`.", ""]
    done = sum(len(v) for v in data.values())
    total = len(cs) * len(methods) * nseeds
    lines += [f"Records: {done} of {total} runs finished.", ""]
    numbers: dict[str, Any] = {"cells": {}}

    # ---- Table II -------------------------------------------------------------------------------
    lines += ["## Table II: success rate (relative change against success-only)", ""]
    header = "| Dataset & methods | " + " | ".join(f"{c.task.name} ({c.setting})" for c in cs) + " |"
    lines += [header, "|" + " --- |" * (len(cs) + 1)]
    succ_row = ["Success data"] + [str(c.task.successes) for c in cs]
    fail_row = ["Failure data"] + [f"{c.task.injected} injected + {c.task.natural} natural" for c in cs]
    lines += ["| " + " | ".join(succ_row) + " |", "| " + " | ".join(fail_row) + " |"]
    for m in methods:
        row = [LABELS.get(m, m)]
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
            row.append(cell)
            numbers["cells"].setdefault(c.key, {})[m] = {"successes": k, "rollouts": n, "rate": p,
                                                         "seeds": sorted(recs)}
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")

    # ---- per cell: intervals, spread, paired tests --------------------------------------------------
    for c in cs:
        base = data.get((c.key, SUCCESS_ONLY), {})
        lines += [f"## {c.task.name}, {c.setting}: intervals, seed spread and paired tests", "",
                  "| method | successes / rollouts | rate % (Wilson 95 %) | per seed % | vs success-only: "
                  "diff, points (paired bootstrap 95 %) | McNemar p (A only / B only) | repulsion active % | "
                  "mean λ2·R / L_suc |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for m in methods:
            recs = data.get((c.key, m), {})
            if not recs:
                lines.append(f"| {m} | – | – | – | – | – | – | – |")
                continue
            k, n = _pooled(recs)
            lo, hi = wilson_interval(k, n)
            per_seed = ", ".join(_pct(recs[s]["success_rate"]) for s in sorted(recs))
            test = _paired(recs, base) if m != SUCCESS_ONLY else None
            num = numbers["cells"][c.key][m]
            num.update(wilson95=(lo, hi), per_seed=[recs[s]["success_rate"] for s in sorted(recs)])
            if test is not None:
                vs = f"{100 * test.diff:+.1f} ({100 * test.ci95[0]:+.1f} .. {100 * test.ci95[1]:+.1f})"
                mc = f"{test.p_mcnemar:.3g} ({test.a_only} / {test.b_only})"
                num["vs_success_only"] = test.__dict__
            else:
                vs = mc = "–"
            act = [r["repulsion_active"] for r in recs.values() if r.get("repulsion_active") is not None]
            ratio = [r["repulsion_ratio"] for r in recs.values() if r.get("repulsion_ratio") is not None]
            a_s = f"{100 * np.mean(act):.1f}" if act else "–"
            r_s = f"{np.mean(ratio):.2e}" if ratio else "–"
            num["repulsion_active"], num["repulsion_ratio"] = (float(np.mean(act)) if act else None,
                                                               float(np.mean(ratio)) if ratio else None)
            lines.append(f"| {m} | {k} / {n} | {_pct(k / n)} ({_pct(lo)} .. {_pct(hi)}) | {per_seed} | {vs} | {mc} | "
                         f"{a_s} | {r_s} |")
        carf, att = data.get((c.key, CARF), {}), data.get((c.key, ATTRACT_ONLY), {})
        t = _paired(carf, att) if carf and att else None
        if t is not None:
            lines += ["", f"CARF against attraction only (paired, {t.pairs} pairs): {100 * t.diff:+.1f} points "
                          f"({100 * t.ci95[0]:+.1f} .. {100 * t.ci95[1]:+.1f}), McNemar p = {t.p_mcnemar:.3g} "
                          f"({t.a_only} / {t.b_only} discordant)."]
            numbers["cells"][c.key]["carf_vs_attract_only"] = t.__dict__
        lines.append("")

    # ---- Table III ------------------------------------------------------------------------------------
    abl = [m for m in ABLATION if m in exp.methods]
    if len(abl) > 1:
        lines += ["## Table III: ablation of the attraction and repulsion terms", "",
                  "| Task | " + " | ".join(f"{c.task.name} ({c.setting})" for c in cs) + " |",
                  "|" + " --- |" * (len(cs) + 1)]
        for m in abl:
            row = [LABELS.get(m, m)]
            for c in cs:
                recs = data.get((c.key, m), {})
                row.append(f"{_pooled(recs)[0] / _pooled(recs)[1]:.3f}" if recs else "–")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")

    # ---- datasets -----------------------------------------------------------------------------------
    lines += ["## Datasets", "", "| cell | episodes (success / failed) | failure modes | curated chunks "
              "(success / progressive / failure-critical) | held-out recall | false alarms | post-failure "
              "progressive rate |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for c in cs:
        rec = read_record(c.dataset_record, c.fingerprint())
        if rec is None:
            lines.append(f"| {c.key} | – | – | – | – | – | – |")
            continue
        ep, cur = rec["episodes"], rec["curated_chunks"]
        metrics = _score_metrics({"m": rec.get("score_metrics", {}), "p": rec.get("failure_position") or {}})
        modes = ", ".join(f"{k} {v}" for k, v in ep["failure_modes"].items())
        lines.append(f"| {c.key} | {ep['success']} / {ep['failed']} | {modes} | {cur.get('success', 0)} / "
                     f"{cur.get('progressive', 0)} / {cur.get('failure_critical', 0)} | {metrics['recall']} | "
                     f"{metrics['false_alarm']} | {metrics['post_failure']} |")
        numbers.setdefault("datasets", {})[c.key] = rec
    lines.append("")

    # ---- calibration --------------------------------------------------------------------------------
    cal = [(c, read_record(c.record, c.fingerprint())) for c in calibrations(exp)]
    if cal:
        lines += ["## Calibration: success_only (seed 0) against the number of successful demonstrations", "",
                  "| task | successes | steps | epochs | success rate % (Wilson 95 %) |", "| --- | --- | --- | --- | --- |"]
        for c, rec in cal:
            if rec is None:
                lines.append(f"| {c.cell.task.name} | {c.successes} | {c.cell.steps} | – | – |")
                continue
            lo, hi = rec["wilson95"]
            lines.append(f"| {c.cell.task.name} | {c.successes} | {rec['steps']} | {rec['epochs']:.1f} | "
                         f"{_pct(rec['success_rate'])} ({_pct(lo)} .. {_pct(hi)}) |")
            numbers.setdefault("calibration", {}).setdefault(c.cell.task.name, {})[c.successes] = rec["success_rate"]
        lines.append("")
    machines = {json.dumps(r["machine"], sort_keys=True) for v in data.values() for r in v.values()}
    secs = sum(r["train_seconds"] + r["eval_seconds"] for v in data.values() for r in v.values())
    lines += ["## Provenance", "", f"Machines: {'; '.join(sorted(machines)) or '–'}. Training + evaluation time "
              f"summed over the finished runs: {secs / 3600:.2f} h of one core.", ""]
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
    as dots (four cells to a row)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cs = [c for c in cells(exp) if numbers["cells"].get(c.key)] or cells(exp)[:1]  # cells with records only
    methods = _methods(exp)
    ncol = min(4, len(cs))
    nrow = math.ceil(len(cs) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(5.5, 4.8 * ncol), 4.2 * nrow), squeeze=False)
    for ax in axes.flat[len(cs):]:
        ax.axis("off")
    for ax, c in zip(axes.flat, cs, strict=False):
        cell = numbers["cells"].get(c.key, {})
        for i, m in enumerate(methods):
            v = cell.get(m)
            if not v or "wilson95" not in v:
                continue
            lo, hi = v["wilson95"]
            color = "C2" if m == SUCCESS_ONLY else "C3" if m == CARF else "C0"
            ax.bar(i, 100 * v["rate"], color=color, alpha=0.6)
            err = [[100 * max(0.0, v["rate"] - lo)], [100 * max(0.0, hi - v["rate"])]]  # no -1e-17 at k = 0
            ax.errorbar(i, 100 * v["rate"], yerr=err, color="k", capsize=3)
            ax.plot([i] * len(v["per_seed"]), [100 * x for x in v["per_seed"]], "k.", ms=4)
        base = cell.get(SUCCESS_ONLY)
        if base:
            ax.axhline(100 * base["rate"], color="C2", lw=0.8, ls="--")
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_ylabel("success rate % (Wilson 95 %, dots: seeds)")
        ax.set_title(f"{c.task.name}, {c.setting}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(exp: ExperimentConfig, out: Path | None = None) -> tuple[Path, Path]:
    md, numbers = build(exp)
    out = Path(out) if out else exp.results / f"{exp.name}.md"  # named by experiment: several share a folder
    out.parent.mkdir(parents=True, exist_ok=True)
    png = out.with_suffix(".png")
    plot(exp, numbers, png)
    out.write_text(md + f"\n![the success rates per cell]({png.name})\n")
    (out.with_name(out.stem + ".json")).write_text(json.dumps(numbers, indent=1, default=float) + "\n")
    return out, png
