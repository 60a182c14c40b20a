"""What the repulsion's margin saw, per cell (issue 28, item 1): a section and a picture for the report.

Each run of a method that trains on failed-episode chunks leaves, in its run folder's ``summary.json``,
the per-chunk flow-matching error of each class at the end of training (``carf_train.margin``) and the
failure-critical / progressive ratio per epoch. The repulsion R = ReLU(sg(L_suc|fail) - L_fail|fail) can
act only where the failure-critical chunks are fitted *better* than the progressive ones (ratio < 1).

Per cell and method, pooled over the seeds whose run folders are present: the mean of each run's final
ratio (and its range over seeds), the ratio over training's last epoch, and the share of batches with
R > 0. The picture shows, per cell, the distributions of the per-chunk errors of the
progressive and failure-critical chunks, method by method. Run folders are not committed (they are rebuilt
by ``carf experiment run``); where a run's folder is absent, its committed record's ``chunk_error`` (the
per-class summary the runner keeps, issue 28) gives the table's final ratio, not the picture. The section says
how many runs it read from each.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from carf_train.experiment.config import ExperimentConfig
from carf_train.experiment.plan import Run, cells, runs

CLASSES = ("progressive", "failure_critical")


def _read(path: Path) -> dict[str, Any] | None:
    try:
        s = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and isinstance(s.get("chunk_error"), dict) else None


def _summary(run: Run) -> dict[str, Any] | None:
    """The run folder's summary.json where it is present (the per-chunk errors too), else the committed record's
    ``chunk_error`` (per class n / mean / median and the ratio, no per-chunk errors: table only, no boxes), else
    None. A record is read only when its fingerprint is the run's: a stale record says nothing of this run."""
    s = _read(run.run_dir / "summary.json")
    if s is not None:
        return s
    rec = _read(run.record)
    if rec is None or rec.get("fingerprint") != run.fingerprint():
        return None
    return {"chunk_error": rec["chunk_error"], "repulsion_active": rec.get("repulsion_active"), "from_record": True}


def collect(exp: ExperimentConfig) -> dict[str, dict[str, list[tuple[Run, dict[str, Any]]]]]:
    """cell key -> method -> [(run, its summary)] for the runs whose folder holds the chunk errors."""
    out: dict[str, dict[str, list[tuple[Run, dict[str, Any]]]]] = {}
    for run in runs(exp):
        s = _summary(run)
        if s is not None:
            out.setdefault(run.cell.key, {}).setdefault(run.method, []).append((run, s))
    return out


def _fmt(x: float | None, digits: int = 2) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def section(exp: ExperimentConfig, found: dict | None = None) -> tuple[list[str], dict[str, Any]]:
    """The report's "What the margin sees" lines and their numbers (empty when no run folder has them)."""
    found = collect(exp) if found is None else found
    if not found:
        return [], {}
    n_recs = sum(1 for m in found.values() for v in m.values() for _, s in v if s.get("from_record"))
    n_dirs = sum(len(v) for m in found.values() for v in m.values()) - n_recs
    lines = ["", "## What the margin sees", "",
             "The repulsion R = ReLU(sg(L_suc|fail) − L_fail|fail) acts only while the failure-critical chunks are "
             "fitted better than the progressive ones: fail / progressive < 1. Per method, the mean of its runs' "
             "final ratio (range over seeds) under the weights `carf eval` runs, the ratio in training's last "
             "epoch, and the share of batches with R > 0 (methods with R). From the run folders present "
             f"({n_dirs} runs; they are not committed)"
             + (f" and, where a run's folder is absent, its record ({n_recs} runs: no last epoch, no per-chunk "
                "errors for the picture)" if n_recs else "") + ".", "",
             "| cell | method | runs | fail / progressive at the end | last epoch | batches with R > 0 |",
             "|---|---|---|---|---|---|"]
    numbers: dict[str, Any] = {}
    for c in cells(exp):
        for method, items in found.get(c.key, {}).items():
            final = [s["chunk_error"].get("fail_over_progressive") for _, s in items]
            final = [float(x) for x in final if x is not None]
            epochs = [s.get("margin", {}).get("fail_over_progressive") or [] for _, s in items]
            last = [float(e[-1]) for e in epochs if e and e[-1] is not None]
            active = []
            for _, s in items:
                if s.get("repulsion_active") is not None:
                    active.append(float(s["repulsion_active"]))
            mean = sum(final) / len(final) if final else None
            rng = f" ({min(final):.2f}–{max(final):.2f})" if len(final) > 1 else ""
            lines.append(f"| {c.task.name}, {c.setting} | {method} | {len(items)} | {_fmt(mean)}{rng} | "
                         f"{_fmt(sum(last) / len(last) if last else None)} | "
                         f"{_fmt(100 * sum(active) / len(active), 1) + ' %' if active else '–'} |")
            numbers.setdefault(c.key, {})[method] = {"runs": len(items), "fail_over_progressive": final,
                                                    "last_epoch": last, "repulsion_active": active}
    return lines, numbers


def plot(exp: ExperimentConfig, path: Path, found: dict | None = None) -> Path | None:
    """Per cell, the per-chunk error of progressive (light) and failure-critical (dark) chunks, method by
    method, pooled over seeds (log scale); None when no run folder has the errors."""
    found = collect(exp) if found is None else found
    found = {k: {m: kept for m, v in ms.items() if (kept := [x for x in v if not x[1].get("from_record")])}
             for k, ms in found.items()}  # a record keeps no per-chunk errors
    cs = [c for c in cells(exp) if found.get(c.key)]
    if not cs:
        return None
    from carf_train.experiment.figure import cell_axes, close

    fig, axes = cell_axes(len(cs))
    for ax, c in zip(axes, cs, strict=True):
        methods = [m for m in exp.methods if m in found[c.key]]
        for i, m in enumerate(methods):
            for j, cls in enumerate(CLASSES):
                errs = [e for _, s in found[c.key][m] for e in (s["chunk_error"].get(cls) or {}).get("errors", [])]
                errs = [e for e in errs if e > 0]
                if not errs:
                    continue
                box = ax.boxplot([errs], positions=[i + (j - 0.5) * 0.36], widths=0.3, showfliers=False,
                                 patch_artist=True)
                box["boxes"][0].set_facecolor("C1" if cls == "failure_critical" else "C0")
                box["boxes"][0].set_alpha(0.85 if cls == "failure_critical" else 0.4)
        ax.set_yscale("log")
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel("per-chunk flow-matching error")
        ax.set_title(f"{c.task.name}, {c.setting}")
        ax.plot([], [], "s", color="C0", alpha=0.4, label="progressive")
        ax.plot([], [], "s", color="C1", alpha=0.85, label="failure-critical")
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("What the margin sees:\nR can act only where failure-critical sits below progressive", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    close(fig)
    return path
