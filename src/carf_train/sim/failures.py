"""Failure injection, after the AHA / FailGen protocol the paper cites.

A failure is injected into a scripted expert's plan at a *stage* (a phase of its waypoint state
machine) drawn at random among the stages where that failure can happen:

| kind | effect | eligible stages |
| --- | --- | --- |
| ``no_grasp`` | the gripper never closes on the object (stays open until the next grasp) | grasp |
| ``slip`` | the gripper opens during transport, ``delay`` steps into the stage (released) | lift, transport |
| ``offset`` | every waypoint of the current pick/place cycle is shifted by a horizontal offset | approach .. place |
| ``wrong_object`` | the expert switches to a distractor (pick-and-place) | approach, align |
| ``wrong_target`` | the expert carries the object to the other bin (pick-and-place) | lift, transport |
| ``wrong_order`` | the remaining objects are stacked in a wrong order (sequence) | approach, align |

**Keypoint perturbations** (AHA / FailGen style, issue 28): near-success failures at the expert's
keyframes, each a small change of one decision of the plan. They are not in a task's default rotation
(``carf sim record --failure-kinds`` names them), so the recordings of the default kinds stay as they were:

| kind | effect | eligible stages (keyframes) |
| --- | --- | --- |
| ``translation`` | the keyframe's target and the rest of its pick/place cycle shifted by r in a random horizontal direction, r ~ U(``translation_min``, ``translation_max``) (0.5-3 cm: down to a near miss) | align (pre-grasp), descend (grasp), transport, place |
| ``close_early`` | the gripper closes ``delay`` steps into the descent, before the fingers are around the object | descend |
| ``close_late`` | the grasp is skipped: the lift starts at once and the gripper closes only ``delay`` (1..``close_late_max``) steps into it | grasp |
| ``open_early`` | the gripper opens on the way to the goal, at transit height, when the hand is within r of the point over the goal, r ~ U(``open_early_min``, ``open_early_max``) | transport |

Rotation perturbations have no counterpart: the tasks' action is an end-effector translation and a
gripper command (``tasks.py``), with no orientation to perturb. The grasp itself (``no_grasp``) and the
order (``wrong_order``) are the kinds above. A keypoint perturbation that still succeeds is dropped by
the recorder like any injected failure that succeeded (``RecordSummary.failures_that_succeeded``).

``failure_step`` is the first control step whose action differs from the unperturbed expert's.
Two episode modes follow the paper's two settings: ``continue`` (the episode runs on to the task's
time limit) and ``stop`` (it ends ``stop_after`` steps after the failure, like a teleoperator giving up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KEYPOINT_KINDS = ("translation", "close_early", "close_late", "open_early")
FAILURE_KINDS = ("no_grasp", "slip", "offset", "wrong_object", "wrong_target", "wrong_order", *KEYPOINT_KINDS)
EPISODE_MODES = ("continue", "stop")

ELIGIBLE_STAGES = {
    "no_grasp": ("grasp",),
    "slip": ("lift", "transport"),
    "offset": ("approach", "align", "descend", "lift", "transport", "place"),
    "wrong_object": ("approach", "align"),
    "wrong_target": ("lift", "transport"),
    "wrong_order": ("approach", "align"),
    "translation": ("align", "descend", "transport", "place"),
    "close_early": ("descend",),
    "close_late": ("grasp",),
    "open_early": ("transport",),
}


@dataclass(frozen=True)
class FailureConfig:
    """Defaults of failure injection (the CLI reads them from here)."""

    mode: str = "continue"  # continue | stop
    stop_after: int = 20  # control steps kept after the failure in `stop` mode (1 s at 20 Hz)
    offset_min: float = 0.06  # m, horizontal offset magnitude range
    offset_max: float = 0.09
    slip_delay_max: int = 10  # slip happens 0..this many steps into its stage
    translation_min: float = 0.005  # m, the keypoint translation's magnitude range (near miss .. clear miss)
    translation_max: float = 0.03
    close_late_max: int = 6  # close_late: the gripper closes 1..this many steps into the lift
    open_early_min: float = 0.02  # m, open_early: how far short of the point over the goal the gripper opens
    open_early_max: float = 0.08


@dataclass(frozen=True)
class Failure:
    """One injected failure: which kind, at which phase of the plan, with its drawn parameters."""

    kind: str
    phase: int  # index into the expert's plan
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay: int = 0  # slip: steps into the phase
    alternative: int = 0  # wrong_object / wrong_target / wrong_order: which alternative (task-specific)


def draw_failure(kind: str, stages: list[str], rng: np.random.Generator, config: FailureConfig = FailureConfig(),
                 num_alternatives: int = 1) -> Failure:
    """Draw where and how ``kind`` strikes, given the plan's stage names (one per phase)."""
    if kind not in FAILURE_KINDS:
        raise ValueError(f"unknown failure kind {kind!r}; choose from {', '.join(FAILURE_KINDS)}")
    eligible = [i for i, s in enumerate(stages) if s in ELIGIBLE_STAGES[kind]]
    if not eligible:
        raise ValueError(f"failure {kind!r} cannot happen in a plan with stages {sorted(set(stages))}")
    phase = int(rng.choice(eligible))
    angle = rng.uniform(0, 2 * np.pi)
    # the same four draws for every kind (a kind's ranges rescale them), so adding a kind changes no
    # other kind's episodes
    u = rng.uniform(0.0, 1.0)
    lo, hi = {"translation": (config.translation_min, config.translation_max),
              "open_early": (config.open_early_min, config.open_early_max)}.get(kind, (config.offset_min,
                                                                                     config.offset_max))
    r = lo + (hi - lo) * u
    delay = int(rng.integers(0, config.slip_delay_max + 1))
    if kind == "close_late":
        delay = 1 + delay % config.close_late_max
    return Failure(
        kind=kind,
        phase=phase,
        offset=(float(r * np.cos(angle)), float(r * np.sin(angle)), 0.0),
        delay=delay,
        alternative=int(rng.integers(0, max(1, num_alternatives))),
    )
