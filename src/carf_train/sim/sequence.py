"""Long-horizon sequence: stack the red, green and blue blocks on the marked pad, in that order
(red at the bottom). Each block is one pick and one place, so K = 2 * 3 + 1 = 7 subtasks.

State: ``[ee(3), opening(1), red(7), green(7), blue(7), pad(3)]`` (28 numbers).
Success: every block is within ``XY_TOL`` of the pad horizontally and at its level of the stack
(``z = (2 k + 1) * BLOCK_HALF`` for the k-th block of the order), and none is held.
"""

from __future__ import annotations

import numpy as np

from carf_train.sim.mjcf import BLOCK_HALF
from carf_train.sim.tasks import CarriageTask, TaskConfig, sample_separated

ORDER = (0, 1, 2)  # red, green, blue: bottom to top
XY_TOL = 0.015
Z_TOL = 0.008


class Sequence(CarriageTask):
    name = "sequence"
    num_subtasks = 2 * len(ORDER) + 1
    max_steps = 600

    def __init__(self, render: bool = False, image_size: int | None = None, config: TaskConfig = TaskConfig()):
        self.pad = np.zeros(3)
        super().__init__([("red", "red"), ("green", "green"), ("blue", "blue")], markers=("pad",), render=render,
                         image_size=image_size, config=config)

    def goals(self) -> list[np.ndarray]:
        return [self.pad]

    def _randomise(self, rng: np.random.Generator) -> None:
        pts = sample_separated(rng, 4, [-0.15, -0.10], [0.15, 0.10], min_dist=0.085)
        self.pad = np.array([*pts[0], 0.0])
        self._place_mocap("pad", [*pts[0], 0.001])
        for i, xy in enumerate(pts[1:]):
            self._place_block(i, xy, yaw=rng.uniform(-0.3, 0.3))

    def level_z(self, level: int) -> float:
        return (2 * level + 1) * BLOCK_HALF

    def success(self) -> bool:
        for level, i in enumerate(ORDER):
            p = self.block_pos(i)
            if np.linalg.norm(p[:2] - self.pad[:2]) > XY_TOL or abs(p[2] - self.level_z(level)) > Z_TOL:
                return False
            if self._held(i):
                return False
        return True
