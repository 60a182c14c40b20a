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
    style       class colours, series styles          (paths)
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
This module only re-exports the public names, so ``from carf_data import view`` gives all of them.
"""

from __future__ import annotations

from carf_data.view.config import DEFAULTS, ViewConfig
from carf_data.view.data import EpisodeData, Frames, ViewData
from carf_data.view.dataset import log_dataset
from carf_data.view.episode import log_episode, log_world_static
from carf_data.view.headless import screenshot
from carf_data.view.hist import HIST_HEIGHT, HIST_WIDTH, Histogram, histogram, histogram_drawing
from carf_data.view.launch import ViewResult, show
from carf_data.view.load import load_view, resolve_thresholds, stored_thresholds
from carf_data.view.paths import (
    CAMERA,
    DATASET,
    DATASET_COUNTS,
    DATASET_DISAGREEMENTS,
    DATASET_SEGMENTS,
    DATASET_SUMMARY,
    EPISODE_TIMELINE,
    EVENTS,
    FAILURE_MARKER,
    GRIPPER,
    GRIPPER_STATE,
    HISTOGRAM,
    HISTOGRAM_AXIS,
    HISTOGRAM_BARS,
    HISTOGRAM_THRESHOLDS,
    IMPORTANCE,
    IMPORTANCE_G,
    LANE_PERSON,
    LANE_SCORER,
    LANES,
    PROGRESS,
    PROGRESS_LABEL,
    PROGRESS_PREDICTED,
    STEP_TIMELINE,
    SUBTASK_START,
    TAU1_LINE,
    TAU2_LINE,
    TIME_TIMELINE,
    WORLD,
    WORLD_ARROWS,
    WORLD_EE,
    WORLD_FAILURE,
    WORLD_PATH,
    camera_entity,
)
from carf_data.view.recording import ChunkRecording, log_static, stream_recording
from carf_data.view.serve import can_spawn_viewer, rerun_binary, serve_web, spawn_viewer
from carf_data.view.style import (
    CLASS_COLORS,
    CLASS_NAMES,
    CODE_RGBA,
    FAILURE_COLOR,
    GRIPPER_COLOR,
    LABEL_COLOR,
    PREDICTED_COLOR,
    TAU1_COLOR,
    TAU2_COLOR,
    class_codes,
    class_colors,
    rgba,
)
from carf_data.view.write import BLUEPRINT_FILE, DATASET_FILE, default_path, episode_file, write_view

__all__ = [
    "BLUEPRINT_FILE",
    "CAMERA",
    "CLASS_COLORS",
    "CLASS_NAMES",
    "CODE_RGBA",
    "ChunkRecording",
    "DATASET",
    "DATASET_COUNTS",
    "DATASET_DISAGREEMENTS",
    "DATASET_FILE",
    "DATASET_SEGMENTS",
    "DATASET_SUMMARY",
    "DEFAULTS",
    "EPISODE_TIMELINE",
    "EVENTS",
    "EpisodeData",
    "FAILURE_COLOR",
    "FAILURE_MARKER",
    "Frames",
    "GRIPPER",
    "GRIPPER_COLOR",
    "GRIPPER_STATE",
    "HISTOGRAM",
    "HISTOGRAM_AXIS",
    "HISTOGRAM_BARS",
    "HISTOGRAM_THRESHOLDS",
    "HIST_HEIGHT",
    "HIST_WIDTH",
    "Histogram",
    "IMPORTANCE",
    "IMPORTANCE_G",
    "LABEL_COLOR",
    "LANES",
    "LANE_PERSON",
    "LANE_SCORER",
    "PREDICTED_COLOR",
    "PROGRESS",
    "PROGRESS_LABEL",
    "PROGRESS_PREDICTED",
    "STEP_TIMELINE",
    "SUBTASK_START",
    "TAU1_COLOR",
    "TAU1_LINE",
    "TAU2_COLOR",
    "TAU2_LINE",
    "TIME_TIMELINE",
    "ViewConfig",
    "ViewData",
    "ViewResult",
    "WORLD",
    "WORLD_ARROWS",
    "WORLD_EE",
    "WORLD_FAILURE",
    "WORLD_PATH",
    "camera_entity",
    "can_spawn_viewer",
    "class_codes",
    "class_colors",
    "default_path",
    "episode_file",
    "histogram",
    "histogram_drawing",
    "load_view",
    "log_dataset",
    "log_episode",
    "log_static",
    "log_world_static",
    "rerun_binary",
    "resolve_thresholds",
    "rgba",
    "screenshot",
    "serve_web",
    "show",
    "spawn_viewer",
    "stored_thresholds",
    "stream_recording",
    "write_view",
]
