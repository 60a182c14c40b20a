"""docs/mapping.md's worked examples against the commands: a block after ``<!-- MARKER -->`` and what
`carf inspect` prints for a test file (``COLUMNS=110``, trailing blanks stripped), for the tests of each format."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "mapping.md"


def doc_block(marker: str) -> str:
    """The fenced block right after ``<!-- marker -->`` in docs/mapping.md."""
    block = re.search(rf"<!-- {re.escape(marker)} -->\n```(?:toml)?\n(.*?)```", DOC.read_text(), re.S)
    assert block, f"docs/mapping.md has no {marker} block"
    return block.group(1)


def inspect_output(cwd: Path, rel: str) -> str:
    """``$ carf inspect REL`` and what the command prints, run in ``cwd`` on 110 columns."""
    res = subprocess.run([sys.executable, "-m", "carf_cli.app", "inspect", rel], cwd=cwd, capture_output=True,
                         text=True, timeout=180, env={**os.environ, "COLUMNS": "110"})
    assert res.returncode == 0, res.stderr
    return f"$ carf inspect {rel}\n" + "".join(line.rstrip() + "\n" for line in res.stdout.splitlines())
