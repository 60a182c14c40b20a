"""A PNG of the default layout of one episode of a view folder, from a headless viewer."""

from __future__ import annotations

import time
from pathlib import Path

import rerun as rr

from carf_data.core.errors import CarfError
from carf_data.view.paths import FAILURE_MARKER, IMPORTANCE_G, STEP_TIMELINE
from carf_data.view.serve import rerun_binary
from carf_data.view.write import DATASET_FILE


def default_step(rrd: Path) -> int:
    """The step a screenshot of one episode's recording pauses at: its recorded failure step, else the
    middle of its importance series (0 when it has none). Static chunks (styles, names) carry no step."""
    store = rr.chunk.RrdReader(rrd).stream().collect()
    temporal = [c for c in store.stream().to_chunks() if not c.is_static]

    def steps_of(entity: str) -> list[int]:
        return [int(s) for c in temporal if c.entity_path == f"/{entity}"
                for s in c.to_record_batch().column(STEP_TIMELINE).to_pylist()]

    failure = steps_of(FAILURE_MARKER)
    if failure:
        return failure[0]
    steps = sorted(steps_of(IMPORTANCE_G))
    return steps[len(steps) // 2] if steps else 0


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
        step = default_step(target)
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
