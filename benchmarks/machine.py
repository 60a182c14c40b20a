"""One line on the machine a benchmark ran on: its cores and load (ratios measured on a loaded shared
machine are noisy: every benchmark prints this beside them)."""

from __future__ import annotations

import os


def machine_line() -> str:
    one, five, fifteen = os.getloadavg()
    return f"machine: {os.cpu_count()} cores, load average {one:.1f} / {five:.1f} / {fifteen:.1f} (1 / 5 / 15 min)"
