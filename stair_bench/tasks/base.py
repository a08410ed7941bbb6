"""The task interface: everything about one task lives in one subclass, in one file.

A task adds its objects to the platform's MjSpec, randomises them from the env's generator,
and answers questions about a simulator state: is it solved, is it in the alignment phase
(paper Sec. 3.1), which key conditions hold (their flips are the key moments of Eq. 2), and
what the target-relative pose error is (the coverage analysis of paper Fig. 4).
Stepping, cameras, styles and recording are shared and live outside tasks/.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, Literal

import mujoco
import numpy as np

from stair_bench.robot import DualArm

Level = Literal["easy", "middle", "hard", "reference"]
LEVELS: tuple[str, ...] = ("easy", "middle", "hard")
CONTROL_HZ = 30


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """A task's verdict on one state: success, and the named sub-conditions behind it."""

    success: bool
    conditions: dict[str, bool]


class Task(abc.ABC):
    """One manipulation task on the dual-arm platform.

    Subclasses set the class attributes and implement the hooks. The docstring of each
    subclass is its specification: description, tolerances, randomisation, success.
    """

    name: ClassVar[str]  # snake_case, e.g. "insert_pen_cap"
    env_name: ClassVar[str]  # CamelCase for the env id "StairBench/<env_name>-v0"
    level: ClassVar[Level]
    arms: ClassVar[tuple[str, ...]]  # the arms that act, e.g. ("right",) or ("left", "right")
    instruction: ClassVar[str]
    max_episode_steps: ClassVar[int]  # control steps at CONTROL_HZ
    #: Physics substeps per control step; the timestep is 1 / (CONTROL_HZ * substeps).
    physics_substeps: ClassVar[int] = 17
    #: The figures that make the task hard (clearances, depths, angles), for docs and `tasks`.
    tolerances: ClassVar[dict[str, float]] = {}

    def __init__(self) -> None:
        self.model: mujoco.MjModel | None = None
        self.robot: DualArm | None = None

    @classmethod
    def env_id(cls) -> str:
        return f"StairBench/{cls.env_name}-v0"

    @classmethod
    def timestep(cls) -> float:
        return 1.0 / (CONTROL_HZ * cls.physics_substeps)

    # --- scene -------------------------------------------------------------------------
    @abc.abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects (bodies, geoms, joints) to the platform spec."""

    def bind(self, model: mujoco.MjModel, robot: DualArm) -> None:
        """Resolve names to ids once, after compiling. Subclasses extend it, calling super()."""
        self.model = model
        self.robot = robot

    @abc.abstractmethod
    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (qpos only; the env runs mj_forward)."""

    # --- state queries -----------------------------------------------------------------
    @abc.abstractmethod
    def evaluate(self, data: mujoco.MjData) -> Evaluation:
        """Success only when the physical goal is met and holds."""

    @abc.abstractmethod
    def in_alignment(self, data: mujoco.MjData) -> bool:
        """Whether this state is in the alignment phase: final approach and contact near the target."""

    @abc.abstractmethod
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        """Named booleans (grasped, in contact, inserted, ...); a key moment is a frame where one flips."""

    @abc.abstractmethod
    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        """Target-relative error (dx, dy, dz [m], angle [rad]) of the acting TCP or held object."""

    @abc.abstractmethod
    def object_poses(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """World pose of each task object: (7,) position [m] + quaternion (w, x, y, z)."""


# --- shared helpers for tasks ----------------------------------------------------------------
def free_joint_qpos(model: mujoco.MjModel, body: str) -> int:
    """qpos address of a body's free joint."""
    b = model.body(body)
    if model.body_jntnum[b.id] != 1 or model.jnt_type[model.body_jntadr[b.id]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {body!r} has no single free joint")
    return int(model.jnt_qposadr[model.body_jntadr[b.id]])


class ContactProbe:
    """Which bodies touch a group of bodies' geoms. Built once in `bind`, queried every step.

    Every contact MuJoCo reports is an active constraint, so it counts as touching. A plain
    Python loop over the contact pairs: for the few contacts of a manipulation scene it is ~6x
    faster than numpy's small-array indexing, and it runs inside the env's time budget.
    """

    def __init__(self, model: mujoco.MjModel, bodies: list[int]) -> None:
        self.geoms = frozenset(np.flatnonzero(np.isin(model.geom_bodyid, bodies)).tolist())
        self._body_of = model.geom_bodyid.tolist()

    def touching(self, data: mujoco.MjData) -> set[int]:
        """Ids of the bodies in contact with the probe's geoms."""
        out: set[int] = set()
        if data.ncon:
            geoms, body_of = self.geoms, self._body_of
            for g1, g2 in data.contact.geom.tolist():
                if g1 in geoms:
                    out.add(body_of[g2])
                elif g2 in geoms:
                    out.add(body_of[g1])
        return out


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` [rad] about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
