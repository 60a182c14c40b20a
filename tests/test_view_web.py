"""The web viewer in a real browser (issue 15, item 6): `carf view DS --serve` as a user runs it, the
page loaded in headless Chromium from Debian's packages, waited on until the recording is drawn,
and the screenshot checked to hold the class colours (not a blank or welcome page).

Needs `apt-get install chromium` and `pip install playwright` (no browser download: Debian's
chromium is used); skipped without them."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from view_factory import make_scored_dataset
from web_browser import CHROMIUM, shoot

from carf_data.annotate import annotations
from carf_data.core import schema as S
from carf_data.view.style import CLASS_COLORS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason="needs Debian's chromium (apt-get install chromium)"),
]


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def test_served_view_is_drawn_in_chromium(tmp_path):
    pytest.importorskip("playwright.sync_api", reason="needs playwright (pip install playwright)")
    ds = make_scored_dataset(tmp_path / "ds", n_failed=2)
    failed = sorted(e for e, ok in ds.read(S.EPISODES).select(S.EPISODE_ID, S.SUCCESS).iter_rows() if not ok)
    annotations.add(ds, failed[0], 30, 45, S.FAILURE_CRITICAL, note="slips here", author="test")
    web, grpc = _free_ports(2)
    proc = subprocess.run([sys.executable, "-m", "carf_cli.app", "view", str(ds.path), "--serve", "--rrd",
                           str(tmp_path / "view"), "--web-port", str(web), "--grpc-port", str(grpc)],
                          capture_output=True, text=True, timeout=120, env={**os.environ, "COLUMNS": "400"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    url = re.search(r"web viewer at (\S+)", proc.stdout).group(1)
    pid = int(re.search(r"kill (\d+)", proc.stdout).group(1))
    assert url.startswith(f"http://127.0.0.1:{web}/")
    try:
        png = Path(os.environ.get("CARF_WEB_SCREENSHOT", tmp_path / "web.png"))
        green, red = shoot(url, png, [CLASS_COLORS[S.PROGRESSIVE], CLASS_COLORS[S.FAILURE_CRITICAL]])
        assert green >= 200 and red >= 200  # drawn: both class colours fill part of the page
        from PIL import Image

        img = Image.open(png)
        assert img.size == (1600, 900)
        assert len(img.convert("RGB").getcolors(maxcolors=1 << 20)) > 50  # not one flat colour
    finally:
        os.kill(pid, signal.SIGTERM)
