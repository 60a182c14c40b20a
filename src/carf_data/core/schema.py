"""The dataset's tables and their columns: the one place that names them.

This module is the public contract of a carf dataset (documented column by column in
``docs/format.md``). ``carf_train`` and any other tool read the tables through these names,
never through ``carf_data`` internals.

Conventions that hold for every table:
- ``episode_id`` is a human-readable string derived from the source path, stable across re-ingests.
- ``step`` is the 0-based index of a step within its episode (int32).
- step spans (``start_step``, ``end_step``) are half-open: ``start_step <= step < end_step``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pyarrow as pa

FORMAT_VERSION = 1
MANIFEST = "carf.json"

# ---- table names -------------------------------------------------------------------------------
EPISODES = "episodes"
STEPS = "steps"
FRAMES = "frames"  # one table per camera: frames/<camera>
SUBTASKS = "subtasks"
LABELS = "labels"
SYNTHETIC = "synthetic"
SCORES = "scores"
SEGMENTS = "segments"
CURATED = "curated"
ANNOTATIONS = "annotations"  # a person's classes for step ranges of failed episodes (`carf annotate`)
REVIEWS = "reviews"  # failed episodes a person accepted as the scorer left them (`carf review`)


def frames_table(camera: str) -> str:
    """Table name of one camera's frames."""
    return f"{FRAMES}/{camera}"


# A name that becomes one folder or file name inside the dataset (a camera, each component of a table name,
# a part): letters, digits, ``_ . -``, not starting with a dot, so it can never climb out (``..``) or hide.
NAME_PATTERN = r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}"


# ---- column names ------------------------------------------------------------------------------
EPISODE_ID = "episode_id"
SOURCE = "source"
SOURCE_SHA256 = "source_sha256"
TASK = "task"
SUCCESS = "success"
NUM_STEPS = "num_steps"
FPS = "fps"
FAILURE_MODE = "failure_mode"
FAILURE_STEP = "failure_step"
NUM_SUBTASKS = "num_subtasks"
CAMERAS = "cameras"

STEP = "step"
TIMESTAMP_NS = "timestamp_ns"
STATE = "state"
ACTION = "action"
GRIPPER = "gripper"  # 0 = open .. 1 = closed, normalised with the mapping's convention
EE_POS = "ee_pos"

IMAGE = "image"  # encoded bytes, never decoded by carf
MEDIA_TYPE = "media_type"  # "image/jpeg" or "image/png"

SUBTASK = "subtask"
START_STEP = "start_step"
END_STEP = "end_step"
PROGRESS = "progress"

VARIANT_ID = "variant_id"
PERTURBED = "perturbed"

PROGRESS_PRED = "progress_pred"
IMPORTANCE = "importance"
SEGMENT_CLASS = "segment_class"
MEAN_IMPORTANCE = "mean_importance"
CLASS = "class"
LABEL_SOURCE = "label_source"  # curated: where a chunk's class came from (one of LABEL_SOURCES)

ANNOTATION_ID = "annotation_id"
AUTHOR = "author"
NOTE = "note"
TIME = "time"

# ---- chunk classes -----------------------------------------------------------------------------
SUCCESS_CLASS = "success"  # a chunk of a successful episode
PROGRESSIVE = "progressive"  # g >= tau1 in a failed episode
FAILURE_CRITICAL = "failure_critical"  # g <= tau2 in a failed episode
INDETERMINATE = "indeterminate"  # in between: dropped from `curated`
CLASSES = (SUCCESS_CLASS, PROGRESSIVE, FAILURE_CRITICAL, INDETERMINATE)
CURATED_CLASSES = (SUCCESS_CLASS, PROGRESSIVE, FAILURE_CRITICAL)
ANNOTATION_CLASSES = (PROGRESSIVE, FAILURE_CRITICAL, INDETERMINATE)  # what a person may call a step range

# ---- where a curated chunk's class came from ---------------------------------------------------
FROM_EPISODE = "episode"  # a chunk of a successful episode
FROM_SCORER = "scorer"  # the thresholds on g
FROM_ANNOTATION = "annotation"  # a person's annotation (it overrides the scorer)
LABEL_SOURCES = (FROM_EPISODE, FROM_SCORER, FROM_ANNOTATION)


# ---- schemas -----------------------------------------------------------------------------------
def _build_schemas() -> dict[str, pa.Schema]:
    """The Arrow schemas of the tables (built on first use: importing this module does not import pyarrow)."""
    import pyarrow as pa

    _f32_list = pa.list_(pa.float32())
    return {
        EPISODES: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(SOURCE, pa.string(), nullable=False),
                pa.field(SOURCE_SHA256, pa.string(), nullable=False),
                pa.field(TASK, pa.string()),
                pa.field(SUCCESS, pa.bool_()),  # null: no label found (reported by ingest)
                pa.field(NUM_STEPS, pa.int32(), nullable=False),
                pa.field(FPS, pa.float32()),
                pa.field(FAILURE_MODE, pa.string()),
                pa.field(FAILURE_STEP, pa.int32()),
                pa.field(CAMERAS, pa.list_(pa.string())),
                pa.field(NUM_SUBTASKS, pa.int16()),  # null until `carf label`
            ]
        ),
        STEPS: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(STEP, pa.int32(), nullable=False),
                pa.field(TIMESTAMP_NS, pa.int64(), nullable=False),
                pa.field(STATE, _f32_list, nullable=False),
                pa.field(ACTION, _f32_list, nullable=False),
                pa.field(GRIPPER, pa.float32()),  # null: the mapping names no gripper
                pa.field(EE_POS, _f32_list),  # null: the mapping names no end-effector position
            ]
        ),
        FRAMES: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(STEP, pa.int32(), nullable=False),
                pa.field(TIMESTAMP_NS, pa.int64(), nullable=False),
                pa.field(MEDIA_TYPE, pa.string(), nullable=False),
                pa.field(IMAGE, pa.binary(), nullable=False),
            ]
        ),
        SUBTASKS: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(SUBTASK, pa.int16(), nullable=False),  # 0-based k-1
                pa.field(START_STEP, pa.int32(), nullable=False),
                pa.field(END_STEP, pa.int32(), nullable=False),  # exclusive
            ]
        ),
        LABELS: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(STEP, pa.int32(), nullable=False),
                pa.field(SUBTASK, pa.int16(), nullable=False),
                pa.field(PROGRESS, pa.float32(), nullable=False),
            ]
        ),
        SYNTHETIC: pa.schema(
            [
                pa.field(VARIANT_ID, pa.string(), nullable=False),
                pa.field(EPISODE_ID, pa.string(), nullable=False),  # the source (successful) episode
                pa.field(STEP, pa.int32(), nullable=False),
                pa.field(GRIPPER, pa.float32(), nullable=False),  # perturbed gripper state
                pa.field(ACTION, _f32_list, nullable=False),  # action with the gripper command perturbed
                pa.field(PERTURBED, pa.bool_(), nullable=False),  # this step was flipped
                pa.field(PROGRESS, pa.float32(), nullable=False),
                pa.field(STATE, _f32_list),  # perturbed state (object_offset); null: the source's state
            ]
        ),
        SCORES: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(START_STEP, pa.int32(), nullable=False),
                pa.field(PROGRESS_PRED, _f32_list, nullable=False),  # H values
                pa.field(IMPORTANCE, pa.float32(), nullable=False),  # g = p[H-1] - p[0]
                pa.field(SEGMENT_CLASS, pa.string(), nullable=False),  # one of CLASSES
            ]
        ),
        SEGMENTS: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(START_STEP, pa.int32(), nullable=False),
                pa.field(END_STEP, pa.int32(), nullable=False),  # exclusive
                pa.field(SEGMENT_CLASS, pa.string(), nullable=False),
                pa.field(MEAN_IMPORTANCE, pa.float32(), nullable=False),
            ]
        ),
        CURATED: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),
                pa.field(START_STEP, pa.int32(), nullable=False),
                pa.field(CLASS, pa.string(), nullable=False),  # one of CURATED_CLASSES
                pa.field(IMPORTANCE, pa.float32()),  # null for chunks of successful episodes
                pa.field(LABEL_SOURCE, pa.string()),  # one of LABEL_SOURCES (null: scored before carf recorded it)
            ]
        ),
        ANNOTATIONS: pa.schema(
            [
                pa.field(ANNOTATION_ID, pa.int64(), nullable=False),  # 1, 2, ...: in the order added, never reused
                pa.field(EPISODE_ID, pa.string(), nullable=False),  # a failed episode
                pa.field(START_STEP, pa.int32(), nullable=False),
                pa.field(END_STEP, pa.int32(), nullable=False),  # exclusive
                pa.field(CLASS, pa.string(), nullable=False),  # one of ANNOTATION_CLASSES
                pa.field(AUTHOR, pa.string(), nullable=False),
                pa.field(NOTE, pa.string()),
                pa.field(TIME, pa.timestamp("us", tz="UTC"), nullable=False),  # when it was added
            ]
        ),
        REVIEWS: pa.schema(
            [
                pa.field(EPISODE_ID, pa.string(), nullable=False),  # a failed episode, at most one row each
                pa.field(AUTHOR, pa.string(), nullable=False),
                pa.field(TIME, pa.timestamp("us", tz="UTC"), nullable=False),  # when it was accepted
            ]
        ),
    }


_SCHEMAS: dict[str, pa.Schema] = {}


def __getattr__(name: str):
    if name == "SCHEMAS":  # SCHEMAS: dict[str, pa.Schema], table name -> schema
        if not _SCHEMAS:
            _SCHEMAS.update(_build_schemas())
        return _SCHEMAS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def schema_for(table: str) -> pa.Schema:
    """The schema of a table name (``frames/<camera>`` tables share one schema)."""
    base = FRAMES if table.startswith(FRAMES + "/") else table
    return __getattr__("SCHEMAS")[base]
