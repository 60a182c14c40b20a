"""The segment viewer: scored episodes as Rerun recordings, logged by columns.

One recording per episode, all under one application (``ViewConfig.application_id``), so the
viewer's recording list steps through a hundred failed episodes with one click each and the one
default layout (``view/blueprint.py``) applies to every one of them. A second application
(``ViewConfig.dataset_application_id``) holds one recording of the dataset-level view: the
histogram of g with the thresholds, class counts per episode and the list of all segments, each
naming the episode (= the recording) it leads to. A view is a folder with one .rrd per recording
(``dataset.rrd``, ``0000_<episode>.rrd``, ...): the Rerun 0.41 viewer shows one recording per file.

Each episode recording has two timelines, ``step`` (sequence) and ``time`` (duration since the
episode's first step), and these entities:

    importance/g            g of the chunk starting at each step; line colour = its class
    importance/tau1, tau2   the thresholds, as horizontal lines
    importance/failure      the recorded failure step (when known), as a marker
    progress/predicted      the scorer's p̂_t (first value of the chunk starting at t)
    progress/label          the progress label (successful episodes)
    gripper/state           the gripper signal, 0 open .. 1 closed
    gripper/subtask_start   a marker at each subtask boundary
    classes/scorer, person  (with annotations) the scorer's class per chunk at y = 1, the person's
                            class of each annotated chunk at y = 0
    events                  a text event at each segment start (class, span, mean g), annotation
                            (the person's class and note), subtask start and the recorded failure
    camera/<name>           the frames, logged encoded (never decoded)
    world/path, world/arrows, world/ee, world/failure
                            the end-effector path coloured by class, arrows for the motion,
                            the current position, the failure position (when ee_pos is known)
    histogram/...           the dataset's histogram of g (static, the same in every recording)

Speed: every time-varying entity is sent with one ``send_columns`` call per episode (never one
``rr.log`` per step), its columns built straight from Arrow, and the episode files are written on
worker threads while the next episodes are logged; ``benchmarks/view.py`` measures the difference.
See ``docs/viewer.md``.

The package, one idea per file, imports running one way (each file imports only those above it)::

    paths       entity paths and timelines
    config      ViewConfig, the defaults
    colors      the class and series colours (RGB; no rerun: the review page reads them too)
    style       series styles, the colours as rerun's (paths, colors)
    arrow       component columns from Arrow          (paths)
    data        ViewData, EpisodeData: the arrays     (style)
    load        load_view: tables + thresholds        (config, data)
    recording   RecordingStream / ChunkRecording
    hist        the histogram of g                    (paths, style)
    episode     log_episode                           (arrow, data, recording, style)
    dataset     log_dataset                           (data, recording, style)
    blueprint   the default layouts                   (paths, hist)
    write       write_view: the folder of .rrd        (blueprint, episode, dataset, hist, recording)
    serve       native and web viewer                 (config)
    launch      show: write, then open                (load, write, serve)
    headless    screenshot: a PNG from a headless viewer (write, serve)

No module is named like a function it holds (the package re-exports the functions).
This module only re-exports the public names, so ``from carf_data import view`` gives all of them; it
imports a file on the first use of one of its names, so ``carf_data.view.config`` alone stays cheap (no rerun).

Reads: ``episodes``, ``steps``, ``labels``, ``frames/<camera>``, ``scores``, ``segments``, ``annotations``.
Writes: a folder of .rrd files (``--rrd``, or ``views/`` in the dataset).
May import: ``core``, ``annotate``, ``score``.
"""

from __future__ import annotations

import importlib

# name -> the file of the package that defines it
_EXPORTS: dict[str, str] = {
    "DEFAULTS": "config", "ViewConfig": "config",
    "EpisodeData": "data", "Frames": "data", "ViewData": "data",
    "log_dataset": "dataset",
    "log_episode": "episode", "log_world_static": "episode",
    "screenshot": "headless",
    "HIST_HEIGHT": "hist", "HIST_WIDTH": "hist", "Histogram": "hist", "histogram": "hist",
    "histogram_drawing": "hist",
    "ViewResult": "launch", "show": "launch",
    "load_view": "load", "resolve_thresholds": "load", "stored_thresholds": "load",
    "CAMERA": "paths", "DATASET": "paths", "DATASET_COUNTS": "paths", "DATASET_DISAGREEMENTS": "paths",
    "DATASET_SEGMENTS": "paths", "DATASET_SUMMARY": "paths", "EPISODE_TIMELINE": "paths", "EVENTS": "paths",
    "FAILURE_MARKER": "paths", "GRIPPER": "paths", "GRIPPER_STATE": "paths", "HISTOGRAM": "paths",
    "HISTOGRAM_AXIS": "paths", "HISTOGRAM_BARS": "paths", "HISTOGRAM_THRESHOLDS": "paths",
    "IMPORTANCE": "paths", "IMPORTANCE_G": "paths", "LANES": "paths", "LANE_PERSON": "paths",
    "LANE_SCORER": "paths", "PROGRESS": "paths", "PROGRESS_LABEL": "paths", "PROGRESS_PREDICTED": "paths",
    "STEP_TIMELINE": "paths", "SUBTASK_START": "paths", "TAU1_LINE": "paths", "TAU2_LINE": "paths",
    "TIME_TIMELINE": "paths", "WORLD": "paths", "WORLD_ARROWS": "paths", "WORLD_EE": "paths",
    "WORLD_FAILURE": "paths", "WORLD_PATH": "paths", "camera_entity": "paths",
    "ChunkRecording": "recording", "log_static": "recording", "stream_recording": "recording",
    "can_spawn_viewer": "serve", "rerun_binary": "serve", "serve_web": "serve", "spawn_viewer": "serve",
    "CLASS_COLORS": "style", "CLASS_NAMES": "style", "CODE_RGBA": "style", "FAILURE_COLOR": "style",
    "GRIPPER_COLOR": "style", "LABEL_COLOR": "style", "PREDICTED_COLOR": "style", "TAU1_COLOR": "style",
    "TAU2_COLOR": "style", "class_codes": "style", "class_colors": "style", "rgba": "style",
    "BLUEPRINT_FILE": "write", "DATASET_FILE": "write", "default_path": "write", "episode_file": "write",
    "write_view": "write",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
