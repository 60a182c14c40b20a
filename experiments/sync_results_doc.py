"""Copy sections of the generated reports into docs/results.md, so that no number there is typed by hand.

A region of docs/results.md between

    <!-- copied from experiments/results/table2.md: ## The paper's claims, per cell -->
    ...
    <!-- end of copy -->

is replaced by that section of that file (its heading line left out, up to the next heading of the same
level or higher; its relative image paths made relative to docs/). ``--check`` exits non-zero, naming the
region, where the page differs from the reports.

    python experiments/sync_results_doc.py [--check]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "results.md"
REGION = re.compile(r"(<!-- copied from (?P<file>\S+): (?P<head>#+ [^\n]*?) -->\n)(?P<body>.*?)(<!-- end of copy -->)",
                    re.S)


def section(text: str, head: str) -> str:
    """The lines under the heading ``head`` of ``text``, up to the next heading of its level or higher."""
    level = len(head) - len(head.lstrip("#"))
    lines = text.splitlines()
    try:
        start = lines.index(head)
    except ValueError:
        raise SystemExit(f"{head!r} is not a heading of the report: regenerate it, or fix the marker") from None
    out = []
    for line in lines[start + 1:]:
        m = re.match(r"(#+) ", line)
        if m and len(m.group(1)) <= level:
            break
        out.append(line)
    return "\n".join(out).strip("\n") + "\n"


IMAGE = re.compile(r"(!\[[^\]]*\]\()([^)\s]+)(\))")


def relink(text: str, report: str, doc: Path) -> str:
    """The report's relative image paths made relative to the page the section is copied into."""
    def repl(m: re.Match) -> str:
        path = m.group(2)
        if re.match(r"[a-z]+:|/|#", path):  # a URL, an absolute path or an anchor: as it is
            return m.group(0)
        target = (ROOT / report).parent / path
        return m.group(1) + os.path.relpath(target, doc.parent).replace(os.sep, "/") + m.group(3)

    return IMAGE.sub(repl, text)


def sync(doc: str, path: Path = DOC) -> tuple[str, list[str]]:
    changed: list[str] = []

    def repl(m: re.Match) -> str:
        body = "\n" + relink(section((ROOT / m.group("file")).read_text(), m.group("head")), m.group("file"),
                             path) + "\n"
        if body != m.group("body"):
            changed.append(f"{m.group('file')}: {m.group('head')}")
        return m.group(1) + body + m.group(5)

    return REGION.sub(repl, doc), changed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    new, changed = sync(DOC.read_text())
    if args.check:
        for c in changed:
            print(f"docs/results.md differs from {c}", file=sys.stderr)
        sys.exit(1 if changed else 0)
    DOC.write_text(new)
    print(f"docs/results.md: {len(changed)} region(s) updated" + "".join(f"\n  {c}" for c in changed))


if __name__ == "__main__":
    main()
