"""Writing a view folder: ``dataset.rrd`` and one .rrd per episode, replaced atomically."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import polars as pl

from carf_data.core import outputs
from carf_data.core import schema as S
from carf_data.core.store import Dataset
from carf_data.view import blueprint
from carf_data.view.config import DEFAULTS, ViewConfig
from carf_data.view.data import ViewData
from carf_data.view.dataset import log_dataset
from carf_data.view.episode import log_episode
from carf_data.view.hist import histogram, histogram_drawing
from carf_data.view.recording import ChunkRecording, log_static, stream_recording

DATASET_FILE = "dataset.rrd"
BLUEPRINT_FILE = "carf.rbl"


def episode_file(index: int, episode_id: str) -> str:
    """File name of an episode's recording in a view folder: sorted like the episode list."""
    return f"{index:04d}_{safe_name(episode_id)}.rrd"


def write_view(data: ViewData, out_dir: Path, *, cfg: ViewConfig = DEFAULTS,
               on_episode: Callable[[int, int], None] | None = None, owned: bool = False) -> list[Path]:
    """Write a view folder: ``dataset.rrd`` plus one .rrd per episode. Returns the files.

    One file per recording because the Rerun viewer (0.41) shows one recording per .rrd file; a
    folder of them opens as one dataset whose segments are the episodes. The folder is replaced
    atomically (written aside, then renamed). The folder must be new, empty or an earlier view (core/outputs.py,
    checked before logging every episode, not after); ``owned``: carf's own DS/views/<name>/."""
    out_dir = Path(out_dir)
    outputs.recover(out_dir)
    target = outputs.claim(out_dir, "view", "--rrd", owned=owned)
    tmp = outputs.scratch(target)
    failed = data.scores.filter(pl.col(S.SEGMENT_CLASS) != S.SUCCESS_CLASS)
    hist = histogram(failed[S.IMPORTANCE].to_numpy(), failed[S.SEGMENT_CLASS].to_numpy().astype(object),
                     list(data.thresholds.values()), cfg.histogram_bins)
    drawing = histogram_drawing(hist)
    n_eps = len(data.episodes)
    files = [DATASET_FILE]
    try:
        rec, mem = stream_recording(cfg.dataset_application_id, f"dataset@{data.name}", f"dataset · {data.name}")
        rec.send_blueprint(blueprint.dataset_blueprint(has_annotations=data.has_annotations))
        log_dataset(rec, data, drawing)
        (tmp / DATASET_FILE).write_bytes(mem.drain_as_bytes())
        ep_bp = blueprint.episode_blueprint(cameras=data.cameras, has_world=data.has_ee, has_lanes=data.has_annotations)
        # The layout once per folder (~100 kB): in the first episode's recording, which the viewer
        # applies to every recording of the application, and as a .rbl for opening single files.
        ep_bp.save(cfg.application_id, tmp / BLUEPRINT_FILE)
        with _Writer(cfg.write_threads) as writer:
            for i, ep in enumerate(data.iter_episodes()):
                rid, title = f"{ep.episode_id}@{data.name}", f"{ep.episode_id} · {data.name}"
                files.append(episode_file(i, ep.episode_id))
                if i == 0:  # a stream: the blueprint can only be sent through one
                    rec, mem = stream_recording(cfg.application_id, rid, title)
                    rec.send_blueprint(ep_bp)
                else:
                    rec = ChunkRecording(title)
                log_static(rec, drawing)
                log_episode(rec, ep, cfg)
                if i == 0:
                    (tmp / files[-1]).write_bytes(mem.drain_as_bytes())
                else:
                    writer.submit(rec.write, tmp / files[-1], cfg.application_id, rid)
                if on_episode is not None:
                    on_episode(i + 1, n_eps)
        outputs.write_marker(tmp, "view", outputs.list_files(tmp))
        outputs.publish(tmp, target)
    except BaseException:
        outputs.discard(tmp)
        raise
    return [out_dir / f for f in files]


class _Writer:
    """Runs the episode files' `write_rrd` on worker threads while the next episodes are logged.

    Encoding and writing a file (~2 ms per episode, in rerun's Rust code, which releases the GIL)
    was as long as logging it; overlapped, the view takes about the longer of the two. At most
    two files per thread wait, so memory stays that of a few episodes. The first error is raised
    on leaving the block, after every submitted write has finished."""

    def __init__(self, threads: int):
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(max(1, threads), thread_name_prefix="carf-rrd") if threads > 0 else None
        self.limit = 2 * max(1, threads)
        self.pending: list = []

    def submit(self, fn: Callable, *args) -> None:
        if self.pool is None:
            fn(*args)
            return
        if len(self.pending) >= self.limit:
            self.pending.pop(0).result()
        self.pending.append(self.pool.submit(fn, *args))

    def __enter__(self) -> _Writer:
        return self

    def __exit__(self, *exc) -> None:
        try:
            for f in self.pending:
                f.result() if exc[0] is None else f.exception()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=True)


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name).strip("._") or DEFAULTS.default_name


def default_path(ds: Dataset, name: str, cfg: ViewConfig = DEFAULTS) -> Path:
    """DS/views/<name>/, the folder of a view's recordings."""
    return ds.subpath(cfg.views_dir, safe_name(name))
