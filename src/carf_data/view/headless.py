"""A PNG of the default layout of one episode of a view folder, from a headless viewer."""

from __future__ import annotations

import time
from pathlib import Path

import rerun as rr

from carf_data.core.errors import CarfError
from carf_data.view.paths import FAILURE_MARKER, IMPORTANCE_G, STEP_TIMELINE
from carf_data.view.serve import rerun_binary
from carf_data.view.write import DATASET_FILE


def screenshot(folder: Path, png: Path, *, episode: int = 0, step: int | None = None, port: int = 9877,
               settle_s: float = 4.0) -> Path:
    """PNG of the default layout of one episode of a view folder, from a headless viewer.

    Unlike `rerun --headless FOLDER --screenshot-to PNG` (which paints the first frame, before the
    lazily loaded chunks arrive, while playing), this waits for the data and pauses at ``step``
    (default: the recorded failure step, else the middle). Needs a Vulkan driver (e.g. Mesa lavapipe)."""
    from rerun.experimental import ViewerClient

    files = sorted(p for p in Path(folder).glob("*.rrd") if p.name != DATASET_FILE)
    if not files:
        raise CarfError("holds no episode recordings", path=str(folder), hint="write one with `carf view DS`")
    target = files[min(episode, len(files) - 1)]
    if step is None:
        store = rr.chunk.RrdReader(target).stream().collect()
        steps = [s for c in store.stream().to_chunks() if c.entity_path == f"/{FAILURE_MARKER}" and not c.is_static
                 for s in c.to_record_batch().column(STEP_TIMELINE).to_pylist()]
        if not steps:
            steps = [s for c in store.stream().to_chunks() if c.entity_path == f"/{IMPORTANCE_G}"
                     for s in c.to_record_batch().column(STEP_TIMELINE).to_pylist()]
            steps = [steps[len(steps) // 2]] if steps else [0]
        step = int(steps[0])
    viewer = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True, executable_path=rerun_binary())
    try:
        viewer.open([str(p) for p in files])
        viewer.open(str(target))
        time.sleep(settle_s / 2)
        viewer.set_time(STEP_TIMELINE, sequence=step, play_state="paused")
        time.sleep(settle_s / 2)
        png = Path(png).resolve()
        png.parent.mkdir(parents=True, exist_ok=True)
        viewer.save_screenshot(str(png))
    finally:
        viewer.quit()
    return png
