"""The look of the viewer: the one class -> colour map, the series' names and widths, span text."""

from __future__ import annotations

import functools

import numpy as np
import polars as pl
import rerun as rr

from carf_data.core import schema as S
from carf_data.score.segments import (
    CODE as CLASS_CODE,  # the score stage's class codes (index into schema.CLASSES)
)
from carf_data.view.colors import (  # the colours themselves need no rerun: the review page reads them
    CLASS_COLORS,
    FAILURE_COLOR,
    GRIPPER_COLOR,
    LABEL_COLOR,
    PREDICTED_COLOR,
    TAU1_COLOR,
    TAU2_COLOR,
)
from carf_data.view.paths import (
    FAILURE_MARKER,
    GRIPPER_STATE,
    IMPORTANCE_G,
    LANE_PERSON,
    LANE_SCORER,
    PROGRESS_LABEL,
    PROGRESS_PREDICTED,
    SUBTASK_START,
    TAU1_LINE,
    TAU2_LINE,
)


def rgba(rgb: tuple[int, int, int], alpha: int = 255) -> int:
    """Rerun's packed 0xRRGGBBAA colour."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | alpha


CLASS_RGBA = {c: rgba(v) for c, v in CLASS_COLORS.items()}


CLASS_NAMES = np.asarray(S.CLASSES, dtype=object)
CODE_RGBA = np.array([CLASS_RGBA[c] for c in S.CLASSES], np.uint32)


def class_codes(classes) -> np.ndarray:
    """int8 code (index into ``schema.CLASSES``) per class name."""
    return (pl.Series(values=np.asarray(classes, dtype=object), dtype=pl.String)
            .replace_strict(CLASS_CODE, return_dtype=pl.Int8).to_numpy())


def class_colors(classes) -> np.ndarray:
    """Packed RGBA colour per class name."""
    return CODE_RGBA[class_codes(classes)]


def span(a: int, b: int) -> str:
    return f"steps {a}–{b - 1} ({b - a})"


@functools.lru_cache(maxsize=1024)
def series_style(path: str, value: float | None = None) -> rr.AsComponents:
    """The static look of a series (name, colour, width): built once, logged into every recording."""
    if path == IMPORTANCE_G:
        return rr.SeriesLines(names="g (line colour = class)", widths=3.0)
    if path in (TAU1_LINE, TAU2_LINE):
        label, color = ("τ1", TAU1_COLOR) if path == TAU1_LINE else ("τ2", TAU2_COLOR)
        return rr.SeriesLines(colors=rgba(color), names=f"{label} = {value:+.3f}", widths=1.5)
    if path == PROGRESS_PREDICTED:
        return rr.SeriesLines(colors=rgba(PREDICTED_COLOR), names="predicted p̂", widths=2.0)
    if path == PROGRESS_LABEL:
        return rr.SeriesLines(colors=rgba(LABEL_COLOR), names="label", widths=1.5)
    if path == GRIPPER_STATE:
        return rr.SeriesLines(colors=rgba(GRIPPER_COLOR), names="gripper (1 = closed)")
    if path == SUBTASK_START:
        return rr.SeriesPoints(colors=rgba((255, 255, 255)), markers="Down", marker_sizes=6.0, names="subtask boundary")
    if path == FAILURE_MARKER:
        return rr.SeriesPoints(colors=rgba(FAILURE_COLOR), markers="Cross", marker_sizes=8.0, names="recorded failure")
    if path in (LANE_SCORER, LANE_PERSON):  # one square per chunk, coloured by class; the colours are per point
        return rr.SeriesPoints(markers="Square", marker_sizes=3.0,
                               names="scorer (y = 1)" if path == LANE_SCORER else "person (y = 0)")
    raise KeyError(path)
