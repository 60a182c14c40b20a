"""Pick-and-lift: grasp a red block and lift it to a marked target above the table (K = 2 subtasks:
reach-and-grasp, then lift with the gripper closed).

State: ``[ee(3), opening(1), block(7), target(3)]`` (14 numbers). Success: the block's centre is
within ``SUCCESS_RADIUS`` of the target marker.
"""

from __future__ import annotations

import numpy as np

from carf_train.sim.tasks import CarriageTask, TaskConfig

SUCCESS_RADIUS = 0.03


class PickLift(CarriageTask):
    name = "pick_lift"
    num_subtasks = 2
    max_steps = 160

    def __init__(self, render: bool = False, image_size: int | None = None, config: TaskConfig = TaskConfig()):
        self.target = np.array([0.0, 0.0, 0.15])
        super().__init__([("block", "red")], markers=("target",), render=render, image_size=image_size, config=config)

    def goals(self) -> list[np.ndarray]:
        return [self.target]

    def _randomise(self, rng: np.random.Generator) -> None:
        xy = rng.uniform([-0.12, -0.04], [0.12, 0.12])
        self._place_block(0, xy, yaw=rng.uniform(-0.3, 0.3))
        self.target = np.array([*(xy + rng.uniform(-0.06, 0.06, 2)), rng.uniform(0.12, 0.18)])
        self._place_mocap("target", self.target)

    def success(self) -> bool:
        return bool(np.linalg.norm(self.block_pos(0) - self.target) < SUCCESS_RADIUS)
