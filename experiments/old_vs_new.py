"""The comparison before and after issue 23, cell by cell: what changed when every method saw the same successes.

Before issue 23 a class-aware method drew its batch of 64 chunks with a class quota (at least a quarter
from each class present), so it saw fewer successful chunks per step than success-only; after it, every
method draws 64 successful chunks per step and the class-aware ones 32 failed-episode chunks beside them
(`batch_class_counts` in the new records). This script reads the records of both eras — the old ones from
git at ``--old-commit`` (the last commit before the table was re-run), the new ones from the working tree —
and prints, per cell and method, the success rate and its paired difference against that era's
success-only (scene-clustered bootstrap 95 %, the report's statistics), as Markdown. Only the new records
that `carf experiment report` judges current are used; a cell without them is left out.

    python experiments/old_vs_new.py [--cells pick_place-continue,pick_place-stop] [--out FILE]

Nothing here is typed by hand: every figure is computed from the two sets of records.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from carf_train.config import SUCCESS_ONLY as SUCCESS
from carf_train.experiment import config as exp_config
from carf_train.experiment.report import _methods, _paired, statuses

HERE = Path(__file__).resolve().parent
OLD_COMMIT = "80632e1"  # main before the table's first re-run records (0f24c87)


def _old_records(commit: str, cell: str) -> dict[str, dict[int, dict]]:
    """{method: {seed: record}} of ``cell`` at ``commit`` (the records' folder as git holds it there)."""
    folder = f"experiments/results/records/{cell}"
    names = subprocess.run(["git", "-C", str(HERE.parent), "ls-tree", "--name-only", commit, f"{folder}/"],
                           capture_output=True, text=True, check=True).stdout.split()
    out: dict[str, dict[int, dict]] = {}
    for name in names:
        stem = Path(name).stem
        if "-s" not in stem or "+" in stem or stem.startswith("dataset"):
            continue
        rec = json.loads(subprocess.run(["git", "-C", str(HERE.parent), "show", f"{commit}:{name}"],
                                        capture_output=True, text=True, check=True).stdout)
        out.setdefault(rec["method"], {})[int(rec["seed"])] = rec
    return out


def _row(recs: dict[int, dict], base: dict[int, dict]) -> str:
    k = sum(r["successes"] for r in recs.values())
    n = sum(r["scenes"] for r in recs.values())
    t = None if recs is base else _paired(recs, base)  # the report's paired test: scenes as clusters
    if t is None:
        return f"{100 * k / n:.1f}"
    return f"{100 * k / n:.1f} ({100 * t.diff:+.1f}: {100 * t.ci95[0]:+.1f} .. {100 * t.ci95[1]:+.1f})"


def _per_step(recs: dict[int, dict]) -> str:
    """Successful chunks per optimiser step: the new records count them; the old ones are the quota's share."""
    counts = [r["batch_class_counts"]["per_step"]["success"]["mean"] for r in recs.values()
              if r.get("batch_class_counts")]
    return f"{np.mean(counts):.0f}" if counts else "–"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", type=Path, default=HERE / "table2.toml")
    ap.add_argument("--cells", default="", help="comma-separated cell keys (default: every cell with current records)")
    ap.add_argument("--old-commit", default=OLD_COMMIT)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "old-vs-new.md")
    args = ap.parse_args()
    exp = exp_config.load(args.experiment)
    current: dict[str, dict[str, dict[int, dict]]] = {}
    for (key, m, seed), (_, s) in statuses(exp).items():
        if s.current and s.record is not None:
            current.setdefault(key, {}).setdefault(m, {})[seed] = s.record
    cells = [c for c in (args.cells.split(",") if args.cells else current) if c]
    lines = [f"# {exp.name}: before issue 23 (records at {args.old_commit}) and after (current records)", "",
             "Success rate %, and in brackets the paired difference against the same era's success-only in points "
             "with its scene bootstrap 95 % interval. Written by `python experiments/old_vs_new.py`.", ""]
    for cell in cells:
        new = current.get(cell, {})
        old = _old_records(args.old_commit, cell)
        if SUCCESS not in new or SUCCESS not in old:
            lines += [f"## {cell}", "", "(success-only lacks current or old records here: left out)", ""]
            continue
        lines += [f"## {cell}", "", "| method | before | after | successful chunks per step, after |",
                  "| --- | --- | --- | --- |"]
        for m in _methods(exp):
            if m not in new and m not in old:
                continue
            o = _row(old[m], old[SUCCESS]) if m in old else "–"
            n = _row(new[m], new[SUCCESS]) if m in new else "–"
            lines.append(f"| {m} | {o} | {n} | {_per_step(new[m]) if m in new else '–'} |")
        lines.append("")
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
