"""The common body of the carf MuJoCo tasks: the carriage, its action, its state vector, rendering.

Action (``action_dim = 4``): ``(dx, dy, dz, g)``. The first three are an end-effector target delta in
metres, relative to the *measured* end-effector position (so the observation alone determines the
next target), each clipped to ``±TaskConfig.max_delta``; ``g`` is the gripper command, ``-1`` open,
``+1`` close (the fingers close when ``g > 0``).

State (``state_dim = 4 + 7 * num_blocks + 3 * num_goals``), float32, exactly what ``/carf/state`` holds::

    [ee_x, ee_y, ee_z, gripper_opening_m,
     block_0 (x, y, z, qw, qx, qy, qz), block_1 (...), ...,
     goal_0 (x, y, z), goal_1 (...), ...]

Each control step runs ``round(1 / (control_hz * TIMESTEP))`` physics steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from carf_train.sim import mjcf


@dataclass(frozen=True)
class TaskConfig:
    """Defaults shared by the carriage tasks."""

    control_hz: float = 20.0
    max_delta: float = 0.02  # m per control step, per axis
    image_size: int = 96
    camera: str = "front"


class CarriageTask:
    """Base class: a scene of blocks (+ bins, markers) and the carriage. Subclasses set the scene,
    randomise it in ``_randomise(rng)``, and define ``success()``, ``goals()`` and ``num_subtasks``."""

    name = "carriage"
    num_subtasks = 1
    max_steps = 200
    action_dim = 4
    gripper_open = mjcf.OPEN  # raw opening (m) of the open and closed gripper, for the mapping file
    gripper_closed = mjcf.CLOSED

    def __init__(self, blocks: list[tuple[str, str]], bins=(), markers=(), render: bool = False,
                 image_size: int | None = None, config: TaskConfig = TaskConfig()):
        self.config = config
        self.control_hz = float(config.control_hz)
        self.block_names = [b for b, _ in blocks]
        self.model = mujoco.MjModel.from_xml_string(mjcf.scene_xml(blocks, tuple(bins), tuple(markers)))
        self.data = mujoco.MjData(self.model)
        self._substeps = max(1, round(1.0 / (self.control_hz * self.model.opt.timestep)))
        m = self.model
        self._jnt = {n: m.joint(n).qposadr[0] for n in ("x", "y", "z", "finger_left", "finger_right")}
        self._act = {n: m.actuator(n).id for n in ("x", "y", "z", "finger_left", "finger_right")}
        self._block_qadr = np.array([m.joint(b).qposadr[0] for b in self.block_names], dtype=int)
        self._block_vadr = np.array([m.joint(b).dofadr[0] for b in self.block_names], dtype=int)
        self._mocap = {n: m.body(n).mocapid[0] for n in [b.name for b in bins] + list(markers)}
        self._lo = np.array(mjcf.WORKSPACE_LO)
        self._hi = np.array(mjcf.WORKSPACE_HI)
        self.rng = np.random.default_rng(0)
        self._renderer = None
        if render:
            size = int(image_size or config.image_size)
            self._renderer = mujoco.Renderer(self.model, size, size)
        self.steps = 0

    # ---- the interface every task shares --------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return 4 + 7 * len(self.block_names) + 3 * len(self.goals())

    def state_fields(self) -> list[tuple[int, int, str | None]]:
        """The state vector's parts as (start, stop, role): the carriage (end effector and gripper
        opening: ``proprio``), each block's pose (``object``: x, y, z first) and the goals (no role)."""
        n = len(self.block_names)
        return [(0, 4, "proprio"), *((4 + 7 * i, 11 + 7 * i, "object") for i in range(n)),
                *([(4 + 7 * n, self.state_dim, None)] if self.goals() else [])]

    def reset(self, seed: int) -> np.ndarray:
        """Put the scene in the initial condition of ``seed`` (same seed, same scene)."""
        self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        start = np.array([0.0, -0.12, 0.15]) + self.rng.uniform(-0.02, 0.02, 3)
        self._set_carriage(start, opening_cmd=-1.0)
        self._randomise(self.rng)
        mujoco.mj_forward(self.model, self.data)
        # let blocks settle on the table before the first observation
        for _ in range(20):
            mujoco.mj_step(self.model, self.data)
        self.steps = 0
        self._after_reset()
        return self.state()

    def step(self, action) -> np.ndarray:
        """Apply one action for one control period; return the new state."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.action_dim or not np.all(np.isfinite(a)):
            raise ValueError(f"{self.name}: action must be {self.action_dim} finite numbers, got {a!r}")
        d = self.config.max_delta
        target = np.clip(self.ee_pos() + np.clip(a[:3], -d, d), self._lo, self._hi)
        ctrl = self.data.ctrl
        ctrl[self._act["x"]], ctrl[self._act["y"]], ctrl[self._act["z"]] = target
        finger = 0.0 if a[3] > 0 else mjcf.FINGER_TRAVEL
        ctrl[self._act["finger_left"]] = finger
        ctrl[self._act["finger_right"]] = finger
        mujoco.mj_step(self.model, self.data, nstep=self._substeps)
        self.steps += 1
        self._after_step()
        return self.state()

    def state(self) -> np.ndarray:
        q = self.data.qpos
        blocks = np.stack([q[a:a + 7] for a in self._block_qadr]).reshape(-1) if len(self.block_names) else []
        goals = np.asarray(self.goals(), dtype=np.float64).reshape(-1)
        return np.concatenate([self.ee_pos(), [self.gripper()], blocks, goals]).astype(np.float32)

    def ee_pos(self) -> np.ndarray:
        q = self.data.qpos
        return np.array([q[self._jnt["x"]], q[self._jnt["y"]], q[self._jnt["z"]]])

    def gripper(self) -> float:
        """Raw opening between the finger pads, metres (``mjcf.OPEN`` open .. ``mjcf.CLOSED``)."""
        q = self.data.qpos
        return float(q[self._jnt["finger_left"]] + q[self._jnt["finger_right"]])

    cameras = mjcf.CAMERAS  # what render() can show, by name

    def render(self, camera: str | None = None) -> np.ndarray:
        """The scene from ``camera`` (one of ``cameras``; default ``config.camera``), (S, S, 3) uint8."""
        if self._renderer is None:
            raise RuntimeError(f"{self.name}: made with render=False; use make_task(..., render=True)")
        camera = camera or self.config.camera
        if camera not in self.cameras:
            raise ValueError(f"{self.name} has no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- for subclasses, experts and failure checks ----------------------------------------------
    def block_pos(self, i: int) -> np.ndarray:
        a = self._block_qadr[i]
        return self.data.qpos[a:a + 3].copy()

    def goals(self) -> list[np.ndarray]:
        return []

    def success(self) -> bool:
        raise NotImplementedError

    def _randomise(self, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def _after_reset(self) -> None:
        pass

    def _after_step(self) -> None:
        pass

    def _set_carriage(self, pos, opening_cmd: float) -> None:
        q = self.data.qpos
        q[self._jnt["x"]], q[self._jnt["y"]], q[self._jnt["z"]] = pos
        self.data.ctrl[self._act["x"]], self.data.ctrl[self._act["y"]], self.data.ctrl[self._act["z"]] = pos
        finger = 0.0 if opening_cmd > 0 else mjcf.FINGER_TRAVEL
        q[self._jnt["finger_left"]] = q[self._jnt["finger_right"]] = finger
        self.data.ctrl[self._act["finger_left"]] = self.data.ctrl[self._act["finger_right"]] = finger

    def _place_block(self, i: int, xy, yaw: float = 0.0) -> None:
        a = self._block_qadr[i]
        self.data.qpos[a:a + 3] = [xy[0], xy[1], mjcf.BLOCK_HALF]
        self.data.qpos[a + 3:a + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        v = self._block_vadr[i]
        self.data.qvel[v:v + 6] = 0.0

    def _place_mocap(self, name: str, pos) -> None:
        self.data.mocap_pos[self._mocap[name]] = pos

    def _held(self, i: int) -> bool:
        """Block i is between the finger pads and the gripper is closed on it."""
        rel = self.block_pos(i) - self.ee_pos()
        closed_on = self.gripper() < 2 * mjcf.BLOCK_HALF + 0.01
        return bool(closed_on and abs(rel[0]) < 0.02 and abs(rel[1]) < 0.02 and abs(rel[2]) < 0.025)


def sample_separated(rng: np.random.Generator, n: int, lo, hi, min_dist: float, avoid=()) -> np.ndarray:
    """n points in the box [lo, hi] (xy) at least ``min_dist`` apart from each other and from ``avoid``
    (rejection sampling; deterministic given ``rng``)."""
    pts: list[np.ndarray] = [np.asarray(a, dtype=float)[:2] for a in avoid]
    out = []
    for _ in range(10_000):
        p = rng.uniform(lo, hi)
        if all(np.linalg.norm(p - q) >= min_dist for q in pts):
            pts.append(p)
            out.append(p)
            if len(out) == n:
                return np.array(out)
    raise RuntimeError("could not place objects; widen the sampling region")
