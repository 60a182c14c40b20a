"""Pick-and-place among distractors: put the red block (block 0) into the goal bin, one of two bins;
a green and a blue block are distractors (K = 3 subtasks: reach-and-grasp, carry-and-place,
release-and-retreat).

State: ``[ee(3), opening(1), red(7), green(7), blue(7), goal_bin(3), other_bin(3)]`` (31 numbers).
Success: the red block rests inside the goal bin and the gripper is not holding it.
"""

from __future__ import annotations

import numpy as np

from carf_train.sim.mjcf import Bin
from carf_train.sim.tasks import CarriageTask, TaskConfig, sample_separated

BIN_XY = (np.array([-0.15, 0.13]), np.array([0.15, 0.13]))
BIN = Bin("bin_a"), Bin("bin_b", rgba="0.35 0.45 0.55 1")


class PickPlace(CarriageTask):
    name = "pick_place"
    num_subtasks = 3
    max_steps = 260

    def __init__(self, render: bool = False, image_size: int | None = None, config: TaskConfig = TaskConfig()):
        self.goal = 0
        super().__init__([("red", "red"), ("green", "green"), ("blue", "blue")], bins=BIN, render=render,
                         image_size=image_size, config=config)

    def bin_pos(self, b: int) -> np.ndarray:
        return np.array([*BIN_XY[b], 0.0])

    def goals(self) -> list[np.ndarray]:
        return [self.bin_pos(self.goal), self.bin_pos(1 - self.goal)]

    def _randomise(self, rng: np.random.Generator) -> None:
        self.goal = int(rng.integers(0, 2))
        for b, xy in zip(BIN, BIN_XY, strict=True):
            self._place_mocap(b.name, [*xy, 0.0])
        pts = sample_separated(rng, 3, [-0.15, -0.12], [0.15, 0.0], min_dist=0.085)  # clear of the bins
        for i, xy in enumerate(pts):
            self._place_block(i, xy, yaw=rng.uniform(-0.3, 0.3))

    def in_bin(self, i: int, b: int) -> bool:
        p = self.block_pos(i)
        return bool(np.all(np.abs(p[:2] - BIN_XY[b]) < BIN[b].half) and p[2] < 0.03)

    def success(self) -> bool:
        return self.in_bin(0, self.goal) and not self._held(0)
