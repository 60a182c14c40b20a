"""MuJoCo tasks for carf: scenes, scripted experts, failure injection and the MCAP recorder.

    from carf_train.sim import make_task, make_expert, TASKS
    task = make_task("pick_lift", render=False, image_size=96)
    state = task.reset(seed)
    expert = make_expert("pick_lift", seed, noise=0.001)
    state = task.step(expert.act(task))

See ``docs/sim.md`` for the state and action layouts, the experts and the failure modes.
"""

from __future__ import annotations

import os
import sys

# Offscreen rendering. mujoco reads MUJOCO_GL once, when it is first imported, and every module of this
# package that imports mujoco (or metaworld) is imported after this line: setting it in a task's
# constructor would come too late.
if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from carf_train.sim.failures import EPISODE_MODES, FAILURE_KINDS, FailureConfig

TASKS = ("pick_lift", "pick_place", "sequence")
METAWORLD_PREFIX = "metaworld/"


def _task_class(name: str):
    if name == "pick_lift":
        from carf_train.sim.pick_lift import PickLift

        return PickLift
    if name == "pick_place":
        from carf_train.sim.pick_place import PickPlace

        return PickPlace
    if name == "sequence":
        from carf_train.sim.sequence import Sequence

        return Sequence
    raise KeyError(name)


def make_expert(task_name: str, seed=0, noise: float | None = None, failure: str | None = None,
                failure_config: FailureConfig = FailureConfig()):
    """The scripted expert of a task (``experts.make_expert``); ``expert.act(task) -> action``."""
    from carf_train.sim import experts

    return experts.make_expert(task_name, seed, noise=noise, failure=failure, failure_config=failure_config)


def make_task(name: str, render: bool = False, image_size: int = 96):
    """A task by name: one of ``TASKS``, or ``"metaworld/<env>-v3"`` with the metaworld extra."""
    if name.startswith(METAWORLD_PREFIX):
        from carf_train.sim.metaworld_tasks import make_metaworld_task

        return make_metaworld_task(name[len(METAWORLD_PREFIX):], render=render, image_size=image_size)
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)} or metaworld/<env>")
    return _task_class(name)(render=render, image_size=image_size)


__all__ = ["TASKS", "FAILURE_KINDS", "EPISODE_MODES", "FailureConfig", "make_task", "make_expert"]
