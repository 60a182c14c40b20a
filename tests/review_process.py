"""`carf review DS --port 0 --no-open ...` in a subprocess, stopped as Ctrl-C stops it: the one start-up the
tests of the review page share (tests/test_review_web.py, tests/test_cli_conventions.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def review_process(ds_path: Path, *args: str, columns: int = 400,
                   stderr: int = subprocess.STDOUT) -> Iterator[subprocess.Popen]:
    """The running server (text pipes; stderr into stdout unless ``stderr=subprocess.PIPE``); SIGINT on exit,
    killed if it has not stopped 10 s later."""
    proc = subprocess.Popen([sys.executable, "-m", "carf_cli.app", "review", str(ds_path), "--port", "0",
                             "--no-open", *args], stdout=subprocess.PIPE, stderr=stderr, text=True,
                            env={**os.environ, "COLUMNS": str(columns)})
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
