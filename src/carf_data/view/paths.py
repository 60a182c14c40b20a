"""Entity paths and timelines of the segment viewer's recordings (the blueprint and the tests read these)."""

from __future__ import annotations

STEP_TIMELINE = "step"
TIME_TIMELINE = "time"
EPISODE_TIMELINE = "episode"  # the dataset recording: one tick per episode

IMPORTANCE = "importance"
IMPORTANCE_G = "importance/g"
TAU1_LINE = "importance/tau1"
TAU2_LINE = "importance/tau2"
FAILURE_MARKER = "importance/failure"
PROGRESS = "progress"
PROGRESS_PREDICTED = "progress/predicted"
PROGRESS_LABEL = "progress/label"
GRIPPER = "gripper"
GRIPPER_STATE = "gripper/state"
SUBTASK_START = "gripper/subtask_start"
EVENTS = "events"
LANES = "classes"  # the class lanes: the scorer's and, under it, the person's (annotations)
LANE_SCORER = "classes/scorer"
LANE_PERSON = "classes/person"
CAMERA = "camera"
WORLD = "world"
WORLD_PATH = "world/path"
WORLD_ARROWS = "world/arrows"
WORLD_EE = "world/ee"
WORLD_FAILURE = "world/failure"
HISTOGRAM = "histogram"
HISTOGRAM_BARS = "histogram/bars"
HISTOGRAM_THRESHOLDS = "histogram/thresholds"
HISTOGRAM_AXIS = "histogram/axis"
DATASET = "dataset"
DATASET_COUNTS = "dataset/counts"  # dataset/counts/<class>
DATASET_SEGMENTS = "dataset/segments"
DATASET_SUMMARY = "dataset/summary"
DATASET_DISAGREEMENTS = "dataset/disagreements"  # where person and scorer disagree, per episode


def camera_entity(camera: str) -> str:
    return f"{CAMERA}/{camera}"
