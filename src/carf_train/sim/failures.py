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

``failure_step`` is the first control step whose action differs from the unperturbed expert's.
Two episode modes follow the paper's two settings: ``continue`` (the episode runs on to the task's
time limit) and ``stop`` (it ends ``stop_after`` steps after the failure, like a teleoperator giving up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAILURE_KINDS = ("no_grasp", "slip", "offset", "wrong_object", "wrong_target", "wrong_order")
EPISODE_MODES = ("continue", "stop")

ELIGIBLE_STAGES = {
    "no_grasp": ("grasp",),
    "slip": ("lift", "transport"),
    "offset": ("approach", "align", "descend", "lift", "transport", "place"),
    "wrong_object": ("approach", "align"),
    "wrong_target": ("lift", "transport"),
    "wrong_order": ("approach", "align"),
}


@dataclass(frozen=True)
class FailureConfig:
    """Defaults of failure injection (the CLI reads them from here)."""

    mode: str = "continue"  # continue | stop
    stop_after: int = 20  # control steps kept after the failure in `stop` mode (1 s at 20 Hz)
    offset_min: float = 0.06  # m, horizontal offset magnitude range
    offset_max: float = 0.09
    slip_delay_max: int = 10  # slip happens 0..this many steps into its stage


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
    r = rng.uniform(config.offset_min, config.offset_max)
    return Failure(
        kind=kind,
        phase=phase,
        offset=(float(r * np.cos(angle)), float(r * np.sin(angle)), 0.0),
        delay=int(rng.integers(0, config.slip_delay_max + 1)),
        alternative=int(rng.integers(0, max(1, num_alternatives))),
    )
