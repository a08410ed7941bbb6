"""LiftBlock: the reference task the foundation is tested on (not one of the paper's six).

Task description
    The right arm grasps a 40 mm wooden cube from the table and lifts it.
Tolerances
    Coarse: the open gripper (70 mm) spans the cube with 15 mm to spare on each side.
Randomisation
    Cube centre x in [0.25, 0.38] m, y in [-0.32, -0.18] m (in front of the right arm),
    yaw in [-45, 45] deg; it starts resting on the table.
Success
    The cube's bottom is at least 50 mm above the table and both right fingers touch it
    (a cube knocked onto something tall is not lifted; a cube in the air must be held).
Alignment phase
    The TCP is within 30 mm of the cube's vertical axis and less than 60 mm above its centre
    while the cube is still on the table.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np

from stair_bench.geometry import body_pose, yaw_quat
from stair_bench.tasks.base import ContactProbe, Task
from stair_bench.tasks.registry import register

HALF_SIZE_M = 0.02
MASS_KG = 0.05
LIFT_HEIGHT_M = 0.05
X_RANGE_M = (0.25, 0.38)
Y_RANGE_M = (-0.32, -0.18)
YAW_RANGE_RAD = (-np.pi / 4, np.pi / 4)


@register
class LiftBlock(Task):
    name = "lift_block"
    env_name = "LiftBlock"
    level = "reference"
    arms = ("right",)
    instruction = "pick up the block"
    max_episode_steps = 150
    tolerances: ClassVar[dict[str, float]] = {"gripper_margin_mm": 15.0, "lift_height_mm": LIFT_HEIGHT_M * 1000}
    objects = ("block",)

    def build(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name="block", pos=[0.3, -0.25, HALF_SIZE_M])
        body.add_freejoint(name="block_free")
        body.add_geom(
            name="block",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[HALF_SIZE_M] * 3,
            mass=MASS_KG,
            rgba=[0.85, 0.35, 0.2, 1.0],
            friction=[1.0, 0.01, 0.0001],
        )

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._qpos = self.qpos_adr["block"]
        self._body = model.body("block").id
        self._contacts = ContactProbe(model, [self._body])
        self._fingers = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y = rng.uniform(*X_RANGE_M), rng.uniform(*Y_RANGE_M)
        data.qpos[self._qpos : self._qpos + 3] = (x, y, HALF_SIZE_M)
        data.qpos[self._qpos + 3 : self._qpos + 7] = yaw_quat(rng.uniform(*YAW_RANGE_RAD))

    def _held(self, data: mujoco.MjData) -> bool:
        return self._fingers <= self._contacts.touching(data)

    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        grasped = self._held(data)
        lifted = data.xpos[self._body, 2] - HALF_SIZE_M > 0.5 * LIFT_HEIGHT_M
        return {"grasped": grasped, "lifted": bool(lifted)}

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "high", bool(data.xpos[self._body, 2] - HALF_SIZE_M >= LIFT_HEIGHT_M)
        yield "held", self._held(data)

    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The cube as it is, raised by the lift height."""
        pose = body_pose(data, self._body)
        pose[2, 3] += LIFT_HEIGHT_M
        return pose

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        tcp, tcp_rot = self.robot.tcp_pose(data, "right")
        block_rot = data.xmat[self._body].reshape(3, 3)
        dx, dy, dz = block_rot.T @ (tcp - data.xpos[self._body])
        # Yaw between the fingers' closing axis and the nearest pair of cube faces.
        closing = block_rot.T @ tcp_rot[:, 1]
        angle = np.arctan2(closing[1], closing[0]) % (np.pi / 2)
        return np.array([dx, dy, dz, min(angle, np.pi / 2 - angle)])

    def in_alignment(self, data: mujoco.MjData) -> bool:
        tcp, _ = self.robot.tcp_pose(data, "right")
        rel = tcp - data.xpos[self._body]
        on_table = data.xpos[self._body, 2] < HALF_SIZE_M + 0.01
        return bool(on_table and np.hypot(rel[0], rel[1]) < 0.03 and rel[2] < 0.06)
