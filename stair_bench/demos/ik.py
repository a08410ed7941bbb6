"""Differential IK for both PiPER arms with mink: task-space TCP targets -> 14-D joint targets.

The solver runs on a robot-only copy of the platform (no task objects), so task scenes never
change the IK problem, and the joint targets it returns are exactly the env's action layout
(6 joints + gripper per arm, left then right).
"""

from __future__ import annotations

import dataclasses

import mink
import numpy as np

from stair_bench.errors import ShapeError, UnknownNameError
from stair_bench.robot import ARM_JOINTS, ARM_SIDES, build_platform_spec

#: QP solver used by mink (daqp: small dense QPs, fastest here).
QP_SOLVER = "daqp"


@dataclasses.dataclass(frozen=True)
class IKResult:
    joints: np.ndarray  # (12,) arm joint angles [rad], left then right
    pos_error_m: dict[str, float]  # per side, TCP position error after solving
    rot_error_rad: dict[str, float]  # per side, TCP orientation error after solving
    iterations: int


class DualArmIK:
    """mink IK over both arms: a FrameTask per TCP, a PostureTask, joint limits, and a
    collision-avoidance limit between the two arms (they share the workspace between them).

    `solve` iterates differential IK steps from a starting posture until both TCPs are
    within tolerance; `step` takes one step (what a closed-loop demonstrator calls at 30 Hz).
    """

    def __init__(
        self,
        position_cost: float = 1.0,
        orientation_cost: float = 0.5,
        posture_cost: float = 1e-3,
        damping: float = 1e-4,
        arm_clearance: float | None = 0.003,
    ) -> None:
        """`arm_clearance` [m]: the least distance kept between the arms' collision geoms
        (None: no collision limit)."""
        self.model = build_platform_spec(render_quality="fast").compile()
        self.configuration = mink.Configuration(self.model)
        self.frame_tasks = {
            side: mink.FrameTask(f"{side}/tcp", "site", position_cost=position_cost, orientation_cost=orientation_cost)
            for side in ARM_SIDES
        }
        self.posture_task = mink.PostureTask(self.model, cost=posture_cost)
        self.limits: list = [mink.ConfigurationLimit(self.model)]
        if arm_clearance is not None:
            pair = (self.arm_geoms("left"), self.arm_geoms("right"))
            self.limits.append(
                mink.CollisionAvoidanceLimit(
                    self.model,
                    [pair],
                    minimum_distance_from_collisions=arm_clearance,
                    collision_detection_distance=arm_clearance + 0.04,
                )
            )
        self.damping = damping
        names = [f"{side}/{j}" for side in ARM_SIDES for j in ARM_JOINTS]
        self._arm_qpos = np.array([self.model.jnt_qposadr[self.model.joint(n).id] for n in names])
        self.lower = self.model.jnt_range[[self.model.joint(n).id for n in names], 0].copy()
        self.upper = self.model.jnt_range[[self.model.joint(n).id for n in names], 1].copy()

    def arm_geoms(self, side: str) -> list[int]:
        """The collision geoms of one arm (its base's subtree)."""
        m = self.model
        ids = mink.get_subtree_geom_ids(m, m.body(f"{side}/base_link").id)
        return [g for g in ids if m.geom_contype[g] or m.geom_conaffinity[g]]

    def set_joints(self, joints: np.ndarray, posture: np.ndarray | None = None) -> None:
        """Start from these 12 arm joint angles; `posture` (12,) is the posture task's target."""
        joints = np.asarray(joints, float)
        if joints.shape != (12,):
            raise ShapeError(f"IK joint vector has shape {joints.shape}; expected (12,) (6 joints x 2 arms)")
        q = self.configuration.q.copy()
        q[self._arm_qpos] = joints
        self.configuration.update(q)
        target = q.copy()
        if posture is not None:
            target[self._arm_qpos] = posture
        self.posture_task.set_target(target)

    @property
    def joints(self) -> np.ndarray:
        return self.configuration.q[self._arm_qpos].copy()

    def set_target(self, side: str, pos: np.ndarray, rot: np.ndarray) -> None:
        """World-frame TCP target for one arm: position [m] and 3x3 rotation matrix."""
        if side not in self.frame_tasks:
            raise UnknownNameError("arm", side, ARM_SIDES)
        pose = mink.SE3.from_rotation_and_translation(
            mink.SO3.from_matrix(np.asarray(rot, float)), np.asarray(pos, float)
        )
        self.frame_tasks[side].set_target(pose)

    def tcp_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Current TCP pose of the IK model (position, rotation matrix)."""
        pose = self.configuration.get_transform_frame_to_world(f"{side}/tcp", "site")
        return pose.translation(), pose.rotation().as_matrix()

    def errors(self) -> tuple[dict[str, float], dict[str, float]]:
        pos, rot = {}, {}
        for side, task in self.frame_tasks.items():
            err = task.compute_error(self.configuration)  # twist: linear then angular
            pos[side] = float(np.linalg.norm(err[:3]))
            rot[side] = float(np.linalg.norm(err[3:]))
        return pos, rot

    def step(self, dt: float = 1.0, sides: tuple[str, ...] = ARM_SIDES) -> np.ndarray:
        """One differential-IK step toward the targets of `sides`; returns the 12 joint angles."""
        tasks = [self.frame_tasks[s] for s in sides] + [self.posture_task]
        velocity = mink.solve_ik(self.configuration, tasks, dt, QP_SOLVER, damping=self.damping, limits=self.limits)
        self.configuration.integrate_inplace(velocity, dt)
        return self.joints

    def solve(
        self,
        sides: tuple[str, ...] = ARM_SIDES,
        pos_tol_m: float = 5e-4,
        rot_tol_rad: float = np.deg2rad(0.5),
        max_iters: int = 200,
    ) -> IKResult:
        """Iterate IK steps until every TCP in `sides` is within tolerance (or max_iters)."""
        iterations = 0
        while iterations < max_iters:
            self.step(sides=sides)
            iterations += 1
            pos, rot = self.errors()
            if all(pos[s] < pos_tol_m and rot[s] < rot_tol_rad for s in sides):
                break
        return IKResult(self.joints, {s: pos[s] for s in sides}, {s: rot[s] for s in sides}, iterations)
