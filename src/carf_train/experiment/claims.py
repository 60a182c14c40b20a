"""The paper's claims, per cell, judged from an experiment's current records (`carf experiment report`).

Each claim is a paired comparison of two methods on the same (seed, scene) pairs (``report._paired``):
**supported** when the scene-clustered bootstrap 95 % interval of the difference lies on the claimed side
of 0 and McNemar's exact p < 0.05, **contradicted** when both put it on the other side, **cannot tell**
otherwise. Only current records count: a cell whose method has stale records only is "not run" here (the
tables above show those, marked †). The claims (the paper's Section IV):

- CARF beats success-only IL;
- all-data IL and CGFM fall below success-only (failures used naively hurt);
- the attraction and the repulsion terms are complementary: CARF beats attraction only *and* repulsion
  only (contradicted when it falls below either).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from carf_train.config import ALL_DATA, ATTRACT_ONLY, CARF, CGFM, REPEL_ONLY, SUCCESS_ONLY

ALPHA = 0.05
SUPPORTED, CONTRADICTED, UNCLEAR, NOT_RUN = "supported", "contradicted", "cannot tell", "not run"
# (column, method A, method B, the sign the claim gives A - B)
CLAIMS = (("CARF > success-only", CARF, SUCCESS_ONLY, +1),
          ("all-data < success-only", ALL_DATA, SUCCESS_ONLY, -1),
          ("CGFM < success-only", CGFM, SUCCESS_ONLY, -1))
COMPLEMENTARY = "attraction and repulsion complementary"


def verdict(test: Any, sign: int) -> str:
    """``test`` (a stats.PairedTest of A against B) judged for the claim sign * (A - B) > 0."""
    lo, hi = (sign * x for x in test.ci95)
    lo, hi = min(lo, hi), max(lo, hi)
    if test.p_mcnemar < ALPHA and lo > 0:
        return SUPPORTED
    if test.p_mcnemar < ALPHA and hi < 0:
        return CONTRADICTED
    return UNCLEAR


def _fmt(test: Any) -> str:
    return (f"{100 * test.diff:+.1f} ({100 * test.ci95[0]:+.1f} .. {100 * test.ci95[1]:+.1f}), "
            f"p = {test.p_mcnemar:.2g}")


def section(cells: list[Any], current: dict[tuple[str, str], dict[int, dict[str, Any]]],
            paired: Callable[[dict, dict], Any], nseeds: int) -> tuple[list[str], dict[str, Any]]:
    """The Markdown lines of the claims section and its numbers ({cell: {claim: verdict}}, and the counts).
    ``current``: (cell key, method) -> {seed: record} of current records only."""
    head = [c[0] for c in CLAIMS] + [COMPLEMENTARY]
    lines = ["## The paper's claims, per cell", "",
             "Judged from current records only: **supported** when the scene bootstrap 95 % interval of the paired "
             f"difference (points) lies on the claimed side of 0 and McNemar's p < {ALPHA}, **contradicted** when "
             "both put it on the other side, **cannot tell** otherwise (`src/carf_train/experiment/claims.py`). "
             "Complementary: CARF above attraction only and above repulsion only.", "",
             "| cell | " + " | ".join(head) + " |", "|" + " --- |" * (len(head) + 1)]
    numbers: dict[str, Any] = {"cells": {}, "counts": {h: {} for h in head}}
    for c in cells:
        row, got = [f"{c.task.name} `{c.setting}`"], {}

        def test(a: str, b: str, key: str = c.key) -> tuple[Any, str]:
            ra, rb = current.get((key, a), {}), current.get((key, b), {})
            t = paired(ra, rb) if ra and rb else None
            few = "" if t is None or len(set(ra) & set(rb)) >= nseeds else \
                f" [{len(set(ra) & set(rb))}/{nseeds} seeds]"
            return t, few

        for name, a, b, sign in CLAIMS:
            t, few = test(a, b)
            v = verdict(t, sign) if t is not None else NOT_RUN
            got[name] = v
            row.append(f"{v} ({_fmt(t)}){few}" if t is not None else v)
        ta, fa = test(CARF, ATTRACT_ONLY)
        tr, fr = test(CARF, REPEL_ONLY)
        if ta is None or tr is None:
            v, text = NOT_RUN, NOT_RUN
        else:
            va, vr = verdict(ta, +1), verdict(tr, +1)
            v = (SUPPORTED if va == vr == SUPPORTED else CONTRADICTED if CONTRADICTED in (va, vr) else UNCLEAR)
            act = [r["repulsion_active"] for r in current.get((c.key, CARF), {}).values()
                   if r.get("repulsion_active") is not None]
            active = f"; R > 0 in {100 * sum(act) / len(act):.1f} % of CARF's batches" if act else ""
            text = f"{v} (vs attraction only {_fmt(ta)}{fa}; vs repulsion only {_fmt(tr)}{fr}{active})"
        got[COMPLEMENTARY] = v
        row.append(text)
        lines.append("| " + " | ".join(row) + " |")
        numbers["cells"][c.key] = got
        for h in head:
            numbers["counts"][h][got[h]] = numbers["counts"][h].get(got[h], 0) + 1
    lines.append("")
    for h in head:
        n = numbers["counts"][h]
        run = sum(k for v, k in n.items() if v != NOT_RUN)
        lines.append(f"- {h}: " + (", ".join(f"{v} in {n[v]}" for v in (SUPPORTED, CONTRADICTED, UNCLEAR) if n.get(v))
                                   + f" of the {run} cells run" if run else "no cell run")
                     + (f"; {n[NOT_RUN]} not run" if n.get(NOT_RUN) else "") + ".")
    lines.append("")
    return lines, numbers
