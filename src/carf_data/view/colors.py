"""The viewer's colours (RGB), apart from rerun: the segment viewer (``style``) and the review page use them."""

from __future__ import annotations

from carf_data.core import schema as S

# The one class -> colour map (RGB): green progressive, red failure-critical, grey indeterminate.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    S.PROGRESSIVE: (46, 160, 67),
    S.FAILURE_CRITICAL: (218, 54, 51),
    S.INDETERMINATE: (150, 150, 150),
    S.SUCCESS_CLASS: (66, 133, 244),
}
TAU1_COLOR = CLASS_COLORS[S.PROGRESSIVE]
TAU2_COLOR = CLASS_COLORS[S.FAILURE_CRITICAL]
FAILURE_COLOR = (255, 200, 0)
PREDICTED_COLOR = (66, 133, 244)
LABEL_COLOR = (255, 255, 255)
GRIPPER_COLOR = (200, 120, 255)
