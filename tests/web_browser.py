"""Headless Chromium (Debian's package) on the Rerun web viewer: wait until a recording is drawn,
then save the page. Used by tests/test_view_web.py; also runnable to refresh docs/viewer-web.png:

    python tests/web_browser.py URL docs/viewer-web.png
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
# Software WebGL (SwiftShader through ANGLE): a headless machine has no GPU.
ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-sandbox"]
VIEWPORT = {"width": 1600, "height": 900}


def class_pixels(png: bytes, colors: list[tuple[int, int, int]], tol: int = 30) -> list[int]:
    """How many pixels of the image lie within ``tol`` (L1) of each colour."""
    import io

    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3).astype(int)
    return [int((np.abs(rgb - np.array(c)).sum(1) < tol).sum()) for c in colors]


def shoot(url: str, png: Path, colors: list[tuple[int, int, int]], min_pixels: int = 200, timeout_s: float = 90.0,
          settle_s: float = 3.0) -> list[int]:
    """Load ``url``, wait until every colour of ``colors`` covers ``min_pixels`` pixels (the recording is
    drawn: the class colours are on screen), wait ``settle_s`` more, save the page to ``png``; returns
    the pixel counts. Raises TimeoutError with the last counts if it never gets there."""
    import base64

    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            # Screenshots through the DevTools protocol: page.screenshot() first waits for
            # document.fonts.ready, which the busy wasm viewer can hold up for its whole timeout.
            cdp = page.context.new_cdp_session(page)

            def capture() -> bytes:
                return base64.b64decode(cdp.send("Page.captureScreenshot", {"format": "png"})["data"])

            page.goto(url, wait_until="load")
            deadline = time.monotonic() + timeout_s
            counts = [0] * len(colors)
            png.parent.mkdir(parents=True, exist_ok=True)
            while time.monotonic() < deadline:
                counts = class_pixels(capture(), colors)
                if min(counts) >= min_pixels:
                    time.sleep(settle_s)  # let the lazily loaded chunks and the layout finish
                    png.write_bytes(capture())
                    return class_pixels(png.read_bytes(), colors)
                time.sleep(1.0)
            png.write_bytes(capture())
            raise TimeoutError(f"the recording was not drawn within {timeout_s:.0f} s (class pixels {counts})")
        finally:
            browser.close()


if __name__ == "__main__":
    from carf_data.core import schema as S
    from carf_data.view.style import CLASS_COLORS

    print(shoot(sys.argv[1], Path(sys.argv[2]), [CLASS_COLORS[S.PROGRESSIVE], CLASS_COLORS[S.FAILURE_CRITICAL]]))
