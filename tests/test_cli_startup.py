"""`carf --help` imports only what printing the help needs: no torch, rerun, matplotlib, polars or pyarrow (issue 30).

Each command module reads its defaults from its stage's config module (``ingest/config.py``, ``label/config.py``,
``score/config.py``, ``audit/config.py``, ``export/config.py``, ``carf_train.config``), which import none of them;
the stages themselves are imported when a command runs."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("torch", "rerun", "matplotlib", "polars", "pyarrow")

_PROBE = f"""
import json, sys
import typer
from carf_cli.app import app
from typer.testing import CliRunner
result = CliRunner().invoke(app, ["--help"])
print(json.dumps({{"code": result.exit_code, "help": result.output, "loaded": [m for m in {HEAVY!r} if m in sys.modules]}}))
"""


def test_help_imports_none_of_the_heavy_libraries():
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["code"] == 0
    for command in ("ingest", "label", "score", "export", "view", "train"):
        assert command in got["help"]  # every command was registered, with its help
    assert got["loaded"] == []


def test_a_stage_config_module_does_not_pull_its_stage():
    probe = ("import sys; import carf_data.ingest.config, carf_data.score.config, carf_data.audit.config, "
             "carf_data.export.config, carf_data.label.config; "
             f"print([m for m in {HEAVY!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_command_that_runs_does_not_load_the_help_formatter():
    """Typer's rich help formatter (typer.rich_utils, rich.markdown: ~0.08 s of CPU) is loaded to show help,
    not to run a command: carf's default string is set when help is formatted (cli/conventions.py)."""
    probe = ("import sys; from carf_cli.app import app; "
             "print([m for m in ('typer.rich_utils', 'rich.markdown') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
