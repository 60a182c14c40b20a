"""MetaWorld tasks behind the carf task interface (the ``metaworld`` extra; it pins mujoco==3.3.0).

``make_task("metaworld/pick-place-v3")`` wraps a MetaWorld v3 environment: the state is MetaWorld's
39-number observation (hand xyz, gripper opening normalised by MetaWorld, object poses, the
previous frame, the goal), the action its 4 numbers (hand delta, grab effort: ``-1`` open, ``+1``
close, as in carf). ``reset(seed)`` draws the object/goal randomisation from ``seed`` (MetaWorld's
own reset space), so every seed is a new scene. The expert is MetaWorld's own scripted policy
(``metaworld.policies``), its "open" effort mapped to -1 (a close keeps the policy's value, e.g. 0.6),
with the carf failure injections:

- ``no_grasp``: from the policy's first close, the gripper is held open (it never closes);
- ``slip``: once transport has begun (the object has risen ``LIFTED`` m, or ``SETTLE`` steps since the
  close), ``delay`` steps later the gripper opens for good;
- ``offset``: the object and goal positions the policy sees are shifted horizontally (by the
  configured range + ``EXTRA_OFFSET``), from a step drawn in the approach or in the transport stage
  (the policy then acts on a wrong scene);
- ``wrong_target``: in the transport stage, the goal the policy sees moves twice that far away.
"""

from __future__ import annotations

import numpy as np

from carf_train.sim.failures import FailureConfig

SUPPORTED = ("pick-place-v3", "assembly-v3")
EXTRA_OFFSET = 0.04  # m
HOLD = 15  # steps of success before the expert calls it done
LIFTED = 0.02  # m above its start height: the object is being carried ...
SETTLE = 12  # ... or this many steps have passed since the gripper closed
_POLICIES = {"pick-place-v3": "SawyerPickPlaceV3Policy", "assembly-v3": "SawyerAssemblyV3Policy"}
CAMERA = "corner"
_MIN_SEPARATION = {"pick-place-v3": 0.15, "assembly-v3": 0.1}  # object-goal distance MetaWorld's reset demands
_SUBTASKS = {"pick-place-v3": 2, "assembly-v3": 2}  # reach-and-grasp; carry (the policies never let go)


def _require():
    try:
        import metaworld  # noqa: F401
    except ImportError as e:  # the extra is optional
        raise ImportError("MetaWorld tasks need the extra: pip install 'carf[metaworld]' (it pins mujoco==3.3.0; "
                          "use a separate virtual environment)") from e


class MetaWorldTask:
    """One MetaWorld v3 environment with carf's task interface."""

    action_dim = 4
    state_dim = 39
    max_steps = 250
    gripper_closed = 0.0

    def state_fields(self) -> list[tuple[int, int, str | None]]:
        """MetaWorld's observation as (start, stop, role): hand xyz and gripper (``proprio``), the two
        object poses (``object``), the previous frame's 18 numbers (its hand part ``proprio`` too) and
        the goal."""
        return [(0, 4, "proprio"), (4, 11, "object"), (11, 18, "object"), (18, 22, "proprio"), (22, 36, None),
                (36, 39, None)]

    def __init__(self, env_name: str, render: bool = False, image_size: int = 96):
        _require()
        import metaworld

        if env_name not in SUPPORTED:
            raise ValueError(f"metaworld/{env_name} is not wrapped; choose from {', '.join(SUPPORTED)}")
        self.env_name = env_name
        self.name = f"metaworld/{env_name}"
        self.num_subtasks = _SUBTASKS[env_name]
        bench = metaworld.MT1(env_name, seed=0)
        self.env = bench.train_classes[env_name]()
        self.env.set_task(bench.train_tasks[0])
        self.env.max_path_length = max(self.env.max_path_length, self.max_steps + 1)
        self._renderer = None
        if render:
            import mujoco

            # our own renderer with shadows and reflections off: ~10x faster than gymnasium's on a CPU
            self.env.model.vis.quality.offsamples = 0  # no multisampling: rendering only, physics unchanged
            self._renderer = mujoco.Renderer(self.env.model, image_size, image_size)
        self.control_hz = float(1.0 / (self.env.model.opt.timestep * self.env.frame_skip))
        self.gripper_open = 0.1  # MetaWorld's own normalisation of the claw distance
        self._info: dict = {}
        self.steps = 0
        self._obs = np.zeros(self.state_dim)

    def reset(self, seed: int) -> np.ndarray:
        env = self.env
        rng = np.random.default_rng(seed)
        space = env._random_reset_space
        # MetaWorld's reset re-draws until object and goal are far enough apart; with the vector frozen
        # (so the seed decides the scene) it would loop for ever, so that rejection happens here
        while True:
            v = rng.uniform(space.low, space.high, size=space.low.size)
            if np.linalg.norm(v[:2] - v[-3:-1]) >= _MIN_SEPARATION[self.env_name]:
                break
        env._last_rand_vec = v
        env._freeze_rand_vec = True
        self._obs, _ = env.reset()
        self._info = {}
        self.steps = 0
        self.obj_start = self._obs[4:7].copy()
        return self.state()

    def step(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.action_dim or not np.all(np.isfinite(a)):
            raise ValueError(f"{self.name}: action must be {self.action_dim} finite numbers, got {a!r}")
        self._obs, _, _, _, self._info = self.env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        self.steps += 1
        return self.state()

    def state(self) -> np.ndarray:
        return np.asarray(self._obs, dtype=np.float32)

    def observation(self) -> np.ndarray:
        """MetaWorld's raw observation (float64), what its scripted policies read."""
        return np.asarray(self._obs, dtype=np.float64)

    def success(self) -> bool:
        return bool(self._info.get("success", 0.0) > 0.5)

    def ee_pos(self) -> np.ndarray:
        return np.asarray(self._obs[:3], dtype=np.float64)

    def gripper(self) -> float:
        """Claw distance in metres (MetaWorld's observation holds it divided by 0.1)."""
        d = self.env.data
        return float(np.linalg.norm(d.body("rightclaw").xpos - d.body("leftclaw").xpos))

    cameras = ("front",)  # the recordings' name for MetaWorld's corner camera (CAMERA), its only one here

    def render(self, camera: str | None = None) -> np.ndarray:
        if camera not in (None, *self.cameras):
            raise ValueError(f"{self.name} has no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        if self._renderer is None:
            raise RuntimeError(f"{self.name}: made with render=False; use make_task(..., render=True)")
        import mujoco

        r = self._renderer
        r.update_scene(self.env.data, camera=CAMERA)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        # MetaWorld's corner camera is mounted rolled by 180 degrees: turn the picture upright
        return np.ascontiguousarray(np.rot90(r.render(), 2))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


def make_metaworld_task(env_name: str, render: bool = False, image_size: int = 96) -> MetaWorldTask:
    return MetaWorldTask(env_name, render=render, image_size=image_size)


class MetaWorldExpert:
    """MetaWorld's scripted policy for the task, with carf's failure injections (see module docstring)."""

    failure_kinds = ("no_grasp", "slip", "offset", "wrong_target")

    def __init__(self, env_name: str, seed: int | np.random.Generator = 0, noise: float | None = None,
                 failure: str | None = None, failure_config: FailureConfig = FailureConfig(), config=None):
        _require()
        from metaworld import policies

        if failure is not None and failure not in self.failure_kinds:
            raise ValueError(f"metaworld/{env_name}: no failure {failure!r}; it has {', '.join(self.failure_kinds)}")
        self.policy = getattr(policies, _POLICIES[env_name])()
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.noise = 0.0 if noise is None else float(noise)  # in MetaWorld action units (1 = 1 cm)
        self.failure_kind = failure
        self.cfg = failure_config
        self.failure_step: int | None = None
        self.done = False  # reactive policies have no end: done once the task has held success HOLD steps
        self._held = 0
        self.steps = 0
        self._first_close: int | None = None
        self._lifted_at: int | None = None
        self._open_forever = False
        self._shift = np.zeros(3)
        self._goal_shift = np.zeros(3)
        angle = self.rng.uniform(0, 2 * np.pi)
        # MetaWorld counts a success within 7 cm of the goal: its offsets are EXTRA_OFFSET longer
        r = self.rng.uniform(failure_config.offset_min, failure_config.offset_max) + EXTRA_OFFSET
        self._offset = np.array([r * np.cos(angle), r * np.sin(angle), 0.0])
        self._delay = int(self.rng.integers(0, failure_config.slip_delay_max + 1))
        self._offset_stage = str(self.rng.choice(["approach", "transport"]))
        # the near-miss expert (ExpertConfig.grasp_sigma): the policy sees the object this far off, all episode
        sigma = 0.0 if config is None else float(config.grasp_sigma)
        self._natural_shift = np.zeros(3)
        if sigma > 0:
            self._natural_shift[:2] = self.rng.normal(0.0, sigma, 2)

    def holding(self) -> int | None:
        """MetaWorld's policies are reactive (no plan to compare with): natural failures get no failure step."""
        return None

    def _mark(self) -> None:
        if self.failure_step is None:
            self.failure_step = self.steps

    def act(self, task: MetaWorldTask) -> np.ndarray:
        self._held = self._held + 1 if task.success() else 0
        self.done = self._held >= HOLD
        obs = task.observation().copy()
        t = self.steps
        if self._lifted_at is None and self._first_close is not None and (
                obs[6] > task.obj_start[2] + LIFTED or t >= self._first_close + SETTLE):
            self._lifted_at = t  # transport has begun (a low goal may never see the object rise LIFTED)
        kind = self.failure_kind
        if kind == "offset" and self.failure_step is None:
            start = self._delay if self._offset_stage == "approach" else (
                None if self._lifted_at is None else self._lifted_at + self._delay)
            if start is not None and t >= start:
                self._shift, self._goal_shift = self._offset, self._offset
                self._mark()
        if kind == "wrong_target" and self.failure_step is None and self._lifted_at is not None \
                and t >= self._lifted_at + self._delay:
            self._goal_shift = 2.0 * self._offset
            self._mark()
        seen = obs.copy()
        seen[4:7] += self._shift + self._natural_shift
        seen[-3:] += self._goal_shift
        a = np.asarray(self.policy.get_action(seen), dtype=np.float64)
        # open is -1 as in carf; a close keeps the policy's own effort (assembly's 0.6: a full +1 crushes
        # the wrench out of the grasp)
        grip = float(a[3]) if a[3] > 0 else -1.0
        if grip > 0 and self._first_close is None:
            self._first_close = t
            if kind == "no_grasp":
                self._open_forever = True
                self._mark()
        if kind == "slip" and self._lifted_at is not None and t >= self._lifted_at + self._delay:
            self._open_forever = True
            self._mark()
        if self._open_forever:
            grip = -1.0
        delta = np.clip(a[:3] + self.rng.normal(0.0, self.noise, 3), -1.0, 1.0)
        self.steps += 1
        return np.array([*delta, grip], dtype=np.float32)
