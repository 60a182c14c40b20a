"""`show`: write the segment view of a dataset and open it where it can be opened."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.view.config import DEFAULTS, ViewConfig
from carf_data.view.load import load_view
from carf_data.view.serve import can_spawn_viewer, serve_web, spawn_viewer
from carf_data.view.write import DATASET_FILE, default_path, write_view


@dataclass
class ViewResult:
    """What `show` did: ``message`` is the line to print, ``path`` the folder of .rrd written."""

    message: str
    path: Path | None
    url: str | None = None
    recordings: int = 0
    pid: int | None = None  # the spawned viewer / web server, when one was started


def show(ds: Dataset, *, rrd: Path | None = None, serve: bool = False, include_success: bool = False,
         name: str | None = None, tau1: float | None = None, tau2: float | None = None,
         episodes: list[str] | None = None, on_episode: Callable[[int, int], None] | None = None,
         cfg: ViewConfig = DEFAULTS) -> ViewResult:
    """Write the segment view of ``ds`` and open it where it can be opened.

    The view is a folder of recordings (``dataset.rrd`` and one .rrd per episode). ``rrd``: write
    the folder there (and only write). ``serve``: also start the web viewer on 127.0.0.1. Otherwise a
    native viewer opens when a display is available, else the folder goes to DS/views/<name>/ and the
    message says how to open it. ``tau1``/``tau2`` re-classify the stored g (no scorer run); ``name``
    defaults to "tau1=<tau1>_tau2=<tau2>" (the thresholds in effect; "segments" if tasks differ).
    """
    data = load_view(ds, include_success=include_success, name=name, tau1=tau1, tau2=tau2, episodes=episodes)
    path = Path(rrd) if rrd is not None else default_path(ds, data.name)
    files = write_view(data, path, on_episode=on_episode, owned=rrd is None)
    ds.record_stage("view", {"name": data.name, "path": str(path), "include_success": include_success,
                             "thresholds": {k: list(v) for k, v in data.thresholds.items()},
                             "episodes": len(data.episodes)},
                    ds.table_fingerprint(S.SCORES, S.SEGMENTS), outputs_changed=False)
    what = f"{path}/ ({len(files) - 1} episode recordings + {DATASET_FILE})"
    note = ""
    if ds.is_stale("score"):  # shown anyway, but not silently
        note = " (note: the scores are stale, the labels changed since `carf score`; re-run `carf score DS`)"
    if serve:
        pid, url = serve_web(files, cfg)
        return ViewResult(f"wrote {what}; web viewer at {url} (stop it with `kill {pid}`){note}", path, url, len(files), pid)
    if rrd is None and can_spawn_viewer():
        pid = spawn_viewer(path)
        return ViewResult(f"wrote {what}; opened it in the Rerun viewer{note}", path, None, len(files), pid)
    return ViewResult(f"wrote {what}; open it with: rerun {path}{note}", path, None, len(files))
