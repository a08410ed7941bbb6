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
import math
from collections.abc import Iterator
from typing import TYPE_CHECKING, ClassVar, Literal

import mujoco
import numpy as np

from stair_bench.robot import DualArm, load_platform

if TYPE_CHECKING:
    from stair_bench.demos.plan import Segment

Level = Literal["easy", "middle", "hard", "reference"]
LEVELS: tuple[str, ...] = ("easy", "middle", "hard")
CONTROL_HZ = 30


@dataclasses.dataclass(frozen=True)
class Grip:
    """An object held in one gripper, and how: what state construction and plans need."""

    side: str
    body: str
    tcp_in_object: np.ndarray  # (4, 4) TCP pose in the object's frame while held
    width: float  # object thickness between the finger pads [m]


@dataclasses.dataclass(frozen=True)
class Insertion:
    """The task's decisive motion, in the target's terms.

    The contact-fidelity tests drive the real arm through it (aligned, and offset by twice the
    capture range), and the scripted plans build their alignment segment on it.
    """

    grip: Grip
    goal: np.ndarray  # (4, 4) world pose of the held object once placed / fully inserted
    approach: np.ndarray  # (3,) world unit vector of the final motion (e.g. straight down)
    start_distance: float  # [m] before the goal along `approach`, where the final motion starts
    clearance: float  # [m] capture range: the largest lateral offset that still goes in (clearance + lead-in)
    offset_dir: np.ndarray  # (3,) world unit vector in which the capture range is smallest
    done: str  # the key condition that turns true once the object is in / placed
    overshoot: float = 0.005  # [m] the push commands this far past the goal
    angle_tolerance: float | None = None  # [rad] largest misorientation that still goes in, if tight
    angle_axis: np.ndarray | None = None  # (3,) world axis of that misorientation
    support: Grip | None = None  # an object the other arm holds still meanwhile
    support_pose: np.ndarray | None = None  # (4, 4) its world pose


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
    #: Control steps at CONTROL_HZ before an evaluation episode is cut: about 1.3x the longest
    #: deliberate demonstration, so a policy that learned the slow style has time to finish.
    max_episode_steps: ClassVar[int]
    #: Physics substeps per control step; the timestep is 1 / (CONTROL_HZ * substeps) = 0.98 ms.
    #: The stiff task contacts (time constant 4 ms, objects.py) need at least ~4 steps per time
    #: constant with light parts: at 2 ms a 14 g brick pinched by the gripper chatters and turns.
    physics_substeps: ClassVar[int] = 34
    #: The figures that make the task hard (clearances, depths, angles), for docs and `tasks`.
    tolerances: ClassVar[dict[str, float]] = {}
    #: States `construct` can build: "solved*" ones are successes once settled, the rest are
    #: near misses that must not be.
    constructed_states: ClassVar[tuple[str, ...]] = ("solved",)
    #: Seconds of physics run at reset, arms holding home, so objects placed by
    #: `initialize_episode` come to rest (a flower leaning in its holder) before step 0.
    settle_time: ClassVar[float] = 0.0
    #: The task's free-moving objects (bodies with a free joint): `bind` resolves them, and
    #: `object_poses` reports them in this order.
    objects: ClassVar[tuple[str, ...]] = ()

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
        self.body_id = {n: model.body(n).id for n in self.objects}
        self.qpos_adr = {n: free_joint_qpos(model, n) for n in self.objects}
        self._dof_adr = {n: int(model.jnt_dofadr[model.body_jntadr[b]]) for n, b in self.body_id.items()}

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

    def object_poses(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """World pose of each task object: (7,) position [m] + quaternion (w, x, y, z)."""
        return {n: data.qpos[a : a + 7].copy() for n, a in self.qpos_adr.items()}

    def place(self, data: mujoco.MjData, name: str, pose: np.ndarray) -> None:
        """Set a task object's (4, 4) world pose (reset and state construction only)."""
        set_free_pose(data, self.qpos_adr[name], pose)

    def velocity(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Linear velocity (3,) [m/s] of a task object."""
        dof = self._dof_adr[name]
        return data.qvel[dof : dof + 3]

    def speed(self, data: mujoco.MjData, name: str) -> float:
        """Linear speed [m/s] of a task object."""
        return float(np.linalg.norm(self.velocity(data, name)))

    def insertion(self, data: mujoco.MjData) -> Insertion:
        """The decisive motion from this state's object poses (see `Insertion`). Every paper
        task defines it; the contact-fidelity tests and scripted plans need it."""
        raise NotImplementedError(f"task {self.name!r} defines no insertion")

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """The scripted demonstration: a generator of `demos.plan.Segment`s, resumed after each
        one has run, so it plans from the object poses of that moment. Every paper task has one."""
        raise NotImplementedError(f"task {self.name!r} has no scripted plan")

    def construct(self, data: mujoco.MjData, state: str) -> None:
        """Set the objects' qpos to one of `constructed_states` (for tests and tools only:
        never during an episode). Arms stay where they are. Every paper task defines it."""
        raise NotImplementedError(f"task {self.name!r} constructs no states")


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


def pose_matrix(pos, quat) -> np.ndarray:
    """(4, 4) homogeneous transform from a position and a (w, x, y, z) quaternion."""
    t = np.eye(4)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, float))
    t[:3, :3] = m.reshape(3, 3)
    t[:3, 3] = pos
    return t


def frame_pose(rot: np.ndarray, pos) -> np.ndarray:
    """(4, 4) homogeneous transform from a 3x3 rotation and a position."""
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    return t


def z_angle(data: mujoco.MjData, body_a: int, body_b: int) -> float:
    """Angle [rad] between two bodies' z axes (how far a part is off its target's axis)."""
    a, b = data.xmat[body_a].reshape(3, 3)[:, 2], data.xmat[body_b].reshape(3, 3)[:, 2]
    return float(np.arccos(np.clip(a @ b, -1, 1)))


def matrix_quat(rot: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, float).ravel())
    return q


def body_pose(data: mujoco.MjData, body: int) -> np.ndarray:
    """(4, 4) world pose of a body."""
    t = np.eye(4)
    t[:3, :3] = data.xmat[body].reshape(3, 3)
    t[:3, 3] = data.xpos[body]
    return t


def set_free_pose(data: mujoco.MjData, qpos_adr: int, pose: np.ndarray) -> None:
    """Write a (4, 4) world pose into a free joint's qpos."""
    data.qpos[qpos_adr : qpos_adr + 3] = pose[:3, 3]
    data.qpos[qpos_adr + 3 : qpos_adr + 7] = matrix_quat(pose[:3, :3])


def tilt_angle(rot: np.ndarray, axis: int = 2) -> float:
    """Angle [rad] between a body axis (default z) and world z."""
    return float(np.arccos(np.clip(rot[2, axis], -1.0, 1.0)))


def heading_from_base(side: str, xy) -> float:
    """Direction [rad] from an arm's base to a point on the table, about world z."""
    base = load_platform().arm_base_pos[side]
    return float(np.arctan2(xy[1] - base[1], xy[0] - base[0]))


def tilted_down(heading: float, yaw: float = 0.0, pitch: float = np.deg2rad(-30.0)) -> np.ndarray:
    """TCP rotation of a gripper pointing at the table with its tip tilted away from the arm's
    base along `heading` (the PiPER's wrist reaches the table this way, see DESIGN), turned
    by `yaw` about its own axis. At yaw 0 the fingers close across the heading."""
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = np.cos(pitch), np.sin(pitch)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return yaw_matrix(heading) @ ry @ down @ yaw_matrix(yaw)


def axis_frame(z_axis: np.ndarray, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """3x3 frame with the given z axis and x as close to `x_hint` (world x) as it can be: the
    frame of a round target, whose own yaw means nothing, so pose errors are comparable.
    Plain float arithmetic: the tasks call it every control step."""
    zx, zy, zz = (float(v) for v in z_axis)
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    zx, zy, zz = zx / n, zy / n, zz / n
    hx, hy, hz = x_hint
    d = hx * zx + hy * zy + hz * zz
    xx, xy, xz = hx - d * zx, hy - d * zy, hz - d * zz
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / n, xy / n, xz / n
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


def yaw_matrix(a: float) -> np.ndarray:
    """3x3 rotation by `a` [rad] about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` [rad] about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
