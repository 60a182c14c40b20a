"""Scripted experts: a waypoint state machine per task, with action noise and failure injection.

A plan is a list of phases; each phase has a stage name (``approach``, ``align``, ``descend``,
``grasp``, ``lift``, ``transport``, ``place``, ``release``, ``retreat``, ``hold``), a target computed
from the scene when the phase starts, a gripper command and a completion rule (within ``tol`` of the
target after at least ``min_steps``, or ``max_steps`` elapsed). The action moves toward the target,

    delta = clip(gain * (target - ee), -vmax, vmax) + N(0, noise^2),

so the expert only uses what a policy could act with (the action layout of ``tasks.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from carf_train.sim import mjcf
from carf_train.sim.failures import Failure, FailureConfig, draw_failure
from carf_train.sim.tasks import CarriageTask

OPEN_CMD, CLOSE_CMD = -1.0, 1.0
GRASP_DZ = 0.004  # pad centre sits this far above the block centre when grasping
CLEAR_Z = 0.12  # transit height
ALIGN_DZ = 0.05  # pre-grasp height above the block centre


@dataclass(frozen=True)
class ExpertConfig:
    """Defaults of the scripted experts."""

    noise: float = 0.001  # std of the Gaussian added to each delta (m)
    waypoint_jitter: float = 0.002  # uniform jitter of each horizontal waypoint (m)
    gain: float = 0.5
    vmax: float = 0.007  # m per control step (0.14 m/s at 20 Hz)
    # A "natural" (near-miss) expert, as a hurried teleoperator: each pick cycle's grasp point and
    # each place point are off by N(0, sigma^2) per horizontal axis (0: the precise expert).
    grasp_sigma: float = 0.0
    place_sigma: float = 0.0


HOLDING_STAGES = ("lift", "transport", "place")  # the object must be in the gripper in these stages


@dataclass
class Phase:
    stage: str
    target: Callable[[CarriageTask], np.ndarray]
    grip: float
    obj: int | None = None
    min_steps: int = 0
    max_steps: int = 80
    tol: float = 0.004
    vmax: float | None = None
    relative: bool = False  # the target is relative to where the phase starts (no offset added)


class ScriptedExpert:
    """Runs a plan on a task. Subclasses define ``plan(task, choice)`` and ``default_choice(task)``;
    ``choice`` is what a wrong-object/target/order failure changes."""

    task_name = ""
    failure_kinds: tuple[str, ...] = ()  # the failures this task's plan can suffer (the default rotation)
    keypoint_kinds: tuple[str, ...] = ()  # keypoint perturbations it can suffer too (named, never by default)

    def __init__(self, seed: int | np.random.Generator = 0, noise: float | None = None,
                 failure: str | None = None, failure_config: FailureConfig = FailureConfig(),
                 config: ExpertConfig = ExpertConfig()):
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.config = config
        self.noise = config.noise if noise is None else float(noise)
        self.failure_kind = failure
        self.failure_config = failure_config
        self.failure: Failure | None = None
        self._task: CarriageTask | None = None

    # ---- what subclasses define ------------------------------------------------------------------
    def default_choice(self, task: CarriageTask) -> dict:
        return {}

    def plan(self, task: CarriageTask, choice: dict) -> list[Phase]:
        raise NotImplementedError

    def alternative_choice(self, task: CarriageTask, choice: dict, failure: Failure) -> dict:
        """The choice a wrong_* failure switches to."""
        raise ValueError(f"{self.task_name}: failure {failure.kind!r} does not apply to this task")

    def num_alternatives(self, task: CarriageTask) -> int:
        return 1

    def failure_stages(self, kind: str) -> list[str]:
        """The plan's stage names as failure drawing sees them ("" marks a phase ``kind`` cannot hit)."""
        if kind not in (*self.failure_kinds, *self.keypoint_kinds):
            raise ValueError(f"{self.task_name}: no failure {kind!r}; this task has "
                             f"{', '.join((*self.failure_kinds, *self.keypoint_kinds))}")
        return [p.stage for p in self.phases]

    # ---- running ----------------------------------------------------------------------------------
    def _start(self, task: CarriageTask) -> None:
        self._task = task
        self.choice = self.default_choice(task)
        self.phases = self.plan(task, self.choice)
        self.failure = None
        if self.failure_kind:
            self.failure = draw_failure(self.failure_kind, self.failure_stages(self.failure_kind), self.rng,
                                        self.failure_config, self.num_alternatives(task))
        self.failure_step: int | None = None
        self.index = -1
        self.steps = 0
        self._forced_open = False
        self._closed_early = False
        self._offset = np.zeros(3)
        self._grasp_err = np.zeros(2)
        self._place_err = np.zeros(2)
        self._enter(0)

    @property
    def done(self) -> bool:
        return self._task is not None and self.index >= len(self.phases)

    def _enter(self, i: int) -> None:
        self.index = i
        self.in_phase = 0
        if i >= len(self.phases):
            return
        f = self.failure
        p = self.phases[i]
        if f is not None and f.phase == i:
            self._inject_at_phase_start(f)
            p = self.phases[i]
        if p.stage == "grasp" and self._forced_open and not (f and f.kind == "no_grasp" and f.phase == i):
            self._forced_open = False  # a new grasp: a slip or missed grasp only spoils its own cycle
        if p.stage == "approach" and f is not None and f.kind in ("offset", "translation") and i > f.phase:
            self._offset = np.zeros(3)  # the offset spoils one pick/place cycle
        if f is not None and f.kind == "close_late" and i == f.phase + 1:
            self._mark_failure()  # the lift starts early: its first action is the first that differs
        target = np.asarray(p.target(self._task), dtype=float) + (0.0 if p.relative else self._offset)
        if p.stage in ("approach", "align", "transport", "place"):
            target[:2] += self.rng.uniform(-1, 1, 2) * self.config.waypoint_jitter
        target[:2] += self._natural_error(p.stage)
        self.target = np.clip(target, mjcf.WORKSPACE_LO, mjcf.WORKSPACE_HI)

    def _natural_error(self, stage: str) -> np.ndarray:
        """The near-miss expert's error of this phase's target (drawn once per pick / place; never drawn,
        so no random number is used, when the sigmas are 0: the precise expert's episodes are unchanged)."""
        c = self.config
        if stage == "approach" and c.grasp_sigma > 0:
            self._grasp_err = self.rng.normal(0.0, c.grasp_sigma, 2)
        if stage == "transport" and c.place_sigma > 0:
            self._place_err = self.rng.normal(0.0, c.place_sigma, 2)
        if stage in ("align", "descend"):
            return self._grasp_err
        if stage in ("transport", "place"):
            return self._place_err
        return np.zeros(2)

    def holding(self) -> int | None:
        """The object the plan expects in the gripper now (lift, transport, place with the gripper
        closed), or None."""
        if self.done or self._forced_open:
            return None
        p = self.phases[self.index]
        return p.obj if p.stage in HOLDING_STAGES and p.grip == CLOSE_CMD else None

    def _inject_at_phase_start(self, f: Failure) -> None:
        if f.kind == "no_grasp":
            self._forced_open = True
            self._mark_failure()
        elif f.kind in ("offset", "translation"):
            self._offset = np.array(f.offset)
            self._mark_failure()
        elif f.kind in ("wrong_object", "wrong_target", "wrong_order"):
            self.choice = self.alternative_choice(self._task, self.choice, f)
            self.phases[f.phase:] = self.plan(self._task, self.choice)[f.phase:]
            self._mark_failure()

    def _opens_early(self, task: CarriageTask) -> bool:
        """open_early: in its transport phase, the hand is within r (``offset``'s length) of the point
        over the goal, and the gripper has not opened yet."""
        f = self.failure
        if f is None or f.kind != "open_early" or f.phase != self.index or self._forced_open:
            return False
        return float(np.linalg.norm((self.target - task.ee_pos())[:2])) < float(np.hypot(*f.offset[:2]))

    def _mark_failure(self) -> None:
        if self.failure_step is None:
            self.failure_step = self.steps

    def act(self, task: CarriageTask) -> np.ndarray:
        """The action for the task's current state (the first call after a reset starts the plan)."""
        if self._task is not task or task.steps == 0 and self.steps != 0:
            self._start(task)
        f = self.failure
        while not self.done:
            p = self.phases[self.index]
            reached = np.linalg.norm(self.target - task.ee_pos()) < p.tol and self.in_phase >= p.min_steps
            cut = f is not None and f.kind == "close_late" and f.phase == self.index  # no grasp: lift at once
            if reached or cut or self.in_phase >= p.max_steps:
                self._enter(self.index + 1)
            else:
                break
        if self.done:
            p = self.phases[-1]
            delta = np.zeros(3)
        else:
            p = self.phases[self.index]
            at_delay = f is not None and f.phase == self.index and self.in_phase == f.delay
            if at_delay and f.kind == "slip" or self._opens_early(task):
                self._forced_open = True
                self._mark_failure()
            if at_delay and f.kind == "close_early":
                self._closed_early = True
                self._mark_failure()
            vmax = p.vmax or self.config.vmax
            delta = np.clip(self.config.gain * (self.target - task.ee_pos()), -vmax, vmax)
        delta = delta + self.rng.normal(0.0, self.noise, 3)
        grip = OPEN_CMD if self._forced_open else p.grip
        if f is not None and f.kind == "close_late" and self.index == f.phase + 1 and self.in_phase < f.delay:
            grip = OPEN_CMD  # close_late: still open this far into the lift
        if self._closed_early and not self.done and f is not None and self.index == f.phase:
            grip = CLOSE_CMD  # close_early: closed for the rest of the descent (the grasp closes anyway)
        self.in_phase += 1
        self.steps += 1
        return np.array([*delta, grip], dtype=np.float32)


def _above(i: int, dz: float) -> Callable[[CarriageTask], np.ndarray]:
    return lambda t: t.block_pos(i) + np.array([0.0, 0.0, dz])


def _at_height(i: int, z: float) -> Callable[[CarriageTask], np.ndarray]:
    return lambda t: np.array([*t.block_pos(i)[:2], z])


def _here(dz: float = 0.0) -> Callable[[CarriageTask], np.ndarray]:
    return lambda t: t.ee_pos() + np.array([0.0, 0.0, dz])


def _lift_to(z: float) -> Callable[[CarriageTask], np.ndarray]:
    return lambda t: np.array([*t.ee_pos()[:2], z])


def pick_phases(i: int) -> list[Phase]:
    """Approach block i from above, align, descend and grasp it."""
    return [
        Phase("approach", _at_height(i, CLEAR_Z), OPEN_CMD, obj=i, tol=0.01, min_steps=20),
        Phase("align", _above(i, ALIGN_DZ), OPEN_CMD, obj=i, tol=0.004, min_steps=4),
        Phase("descend", _above(i, GRASP_DZ), OPEN_CMD, obj=i, tol=0.003, min_steps=6, vmax=0.005),
        Phase("grasp", _here(), CLOSE_CMD, obj=i, min_steps=10, max_steps=10, tol=1.0, relative=True),
    ]


def place_phases(i: int, goal: Callable[[CarriageTask], np.ndarray], release_z: float) -> list[Phase]:
    """Lift block i, carry it over ``goal`` (xy), lower it to ``release_z``, release and retreat."""
    return [
        Phase("lift", _lift_to(CLEAR_Z), CLOSE_CMD, obj=i, tol=0.01, max_steps=40, relative=True),
        # a steadying pause over the goal (min_steps) also keeps short carries well over t0 = 30 steps
        Phase("transport", lambda t: np.array([*goal(t)[:2], CLEAR_Z]), CLOSE_CMD, obj=i, tol=0.006, min_steps=16),
        Phase("place", lambda t: np.array([*goal(t)[:2], release_z]), CLOSE_CMD, obj=i, tol=0.004, min_steps=4,
              vmax=0.005),
        Phase("release", _here(), OPEN_CMD, obj=i, min_steps=8, max_steps=8, tol=1.0, relative=True),
        Phase("retreat", _here(0.06), OPEN_CMD, obj=i, tol=0.01, max_steps=30, relative=True),
    ]


HOME = np.array([0.0, -0.10, 0.15])


def home_phase() -> Phase:
    return Phase("home", lambda t: HOME, OPEN_CMD, tol=0.01, min_steps=30, max_steps=60, relative=True)


class PickLiftExpert(ScriptedExpert):
    task_name = "pick_lift"
    failure_kinds = ("no_grasp", "slip", "offset")
    keypoint_kinds = ("translation", "close_early", "close_late")  # no transport stage: no open_early

    def plan(self, task, choice):
        goal = lambda t: t.target + np.array([0.0, 0.0, GRASP_DZ])  # noqa: E731
        return pick_phases(0) + [
            Phase("lift", goal, CLOSE_CMD, obj=0, tol=0.004, min_steps=20, vmax=0.005),
            Phase("hold", goal, CLOSE_CMD, obj=0, min_steps=16, max_steps=16, tol=1.0),
        ]


class PickPlaceExpert(ScriptedExpert):
    """Pick ``choice["object"]`` (the red block, 0) and drop it in bin ``choice["goal"]`` (the goal)."""

    task_name = "pick_place"
    failure_kinds = ("no_grasp", "slip", "offset", "wrong_object", "wrong_target")
    keypoint_kinds = ("translation", "close_early", "close_late", "open_early")
    RELEASE_Z = 0.036

    def default_choice(self, task):
        return {"object": 0, "goal": task.goal}

    def plan(self, task, choice):
        goal = choice["goal"]
        return pick_phases(choice["object"]) + place_phases(choice["object"], lambda t: t.bin_pos(goal),
                                                            self.RELEASE_Z) + [home_phase()]

    def num_alternatives(self, task):
        return 2

    def alternative_choice(self, task, choice, failure):
        if failure.kind == "wrong_object":
            return {**choice, "object": 1 + failure.alternative % 2}
        if failure.kind == "wrong_target":
            return {**choice, "goal": 1 - choice["goal"]}
        return super().alternative_choice(task, choice, failure)


class SequenceExpert(ScriptedExpert):
    """Stack the blocks on the pad in ``choice["order"]`` (the task's ORDER unless wrong_order)."""

    task_name = "sequence"
    failure_kinds = ("no_grasp", "slip", "offset", "wrong_order")
    keypoint_kinds = ("translation", "close_early", "close_late", "open_early")
    CLEARANCE = 0.006  # release this far above the resting height

    def default_choice(self, task):
        from carf_train.sim.sequence import ORDER

        return {"order": tuple(ORDER)}

    def plan(self, task, choice):
        phases: list[Phase] = []
        order = choice["order"]
        for level, i in enumerate(order):
            z = task.level_z(level) + GRASP_DZ + self.CLEARANCE
            # aim at the block below, not the pad, so placement errors do not add up the stack
            below = (lambda t: t.pad) if level == 0 else (lambda t, j=order[level - 1]: t.block_pos(j))
            phases += pick_phases(i) + place_phases(i, below, z)
        return phases + [home_phase()]

    def _slot_of_phase(self, i: int) -> int:
        return sum(1 for p in self.phases[: i + 1] if p.stage == "approach") - 1

    def failure_stages(self, kind):
        stages = super().failure_stages(kind)
        if kind == "wrong_order":  # the last block has nothing left to swap with
            last = len(self.choice["order"]) - 1
            stages = [s if self._slot_of_phase(i) < last else "" for i, s in enumerate(stages)]
        return stages

    def num_alternatives(self, task):
        return 2

    def alternative_choice(self, task, choice, failure):
        if failure.kind != "wrong_order":
            return super().alternative_choice(task, choice, failure)
        order = list(choice["order"])
        j = self._slot_of_phase(failure.phase)
        later = list(range(j + 1, len(order)))
        k = later[failure.alternative % len(later)]
        order[j], order[k] = order[k], order[j]
        return {"order": tuple(order)}


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "pick_lift": PickLiftExpert, "pick_place": PickPlaceExpert, "sequence": SequenceExpert,
}


def make_expert(task_name: str, seed: int | np.random.Generator = 0, noise: float | None = None,
                failure: str | None = None, failure_config: FailureConfig = FailureConfig(),
                config: ExpertConfig | None = None) -> ScriptedExpert:
    """The scripted expert of a task. ``failure``: a kind from ``failures.FAILURE_KINDS`` to inject;
    ``config``: the expert's settings (the near-miss expert's sigmas; default ExpertConfig())."""
    if task_name.startswith("metaworld/"):
        from carf_train.sim.metaworld_tasks import MetaWorldExpert

        return MetaWorldExpert(task_name.split("/", 1)[1], seed=seed, noise=noise, failure=failure,
                               failure_config=failure_config, config=config)
    if task_name not in EXPERTS:
        raise ValueError(f"no scripted expert for task {task_name!r}; known: {', '.join(EXPERTS)}")
    return EXPERTS[task_name](seed=seed, noise=noise, failure=failure, failure_config=failure_config,
                              config=config or ExpertConfig())
