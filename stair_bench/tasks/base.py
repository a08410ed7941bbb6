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
from typing import ClassVar, Literal

import mujoco
import numpy as np

from stair_bench.geometry import set_free_pose, tilt_angle
from stair_bench.robot import CONTROL_HZ, DualArm, load_platform
from stair_bench.tasks.plan import Insertion, Segment

Level = Literal["easy", "middle", "hard", "reference"]
LEVELS: tuple[str, ...] = ("easy", "middle", "hard")
#: A task's target (vase, base brick, safe, large bowl) counts as standing while its z axis is
#: within this of world z: a fit inside a knocked-over or upturned target is no success.
TARGET_TILT_TOL = np.deg2rad(10.0)
#: The objects that make up a finished goal rest: slower than this [m/s] and [rad/s] (a safe
#: tipping off the table turns at ~2 rad/s; a fit a hand holds still stays well under both).
REST_LINEAR, REST_ANGULAR = 0.02, 0.5
#: A contact deeper than this [m] is an interpenetrating state (constructed by hand, or left
#: by a blow-up), not a fit: the stiff contacts here settle within a fraction of a millimetre.
DEEPEST_CONTACT = 0.003
#: How far below the table top [m] an object's origin may sit and still be on the table.
TABLE_MARGIN = 0.02
#: MuJoCo's warnings that say the simulation blew up (it resets mjData when they fire): the
#: success path and the env's physics error both read them
INSTABILITY = {
    int(mujoco.mjtWarning.mjWARN_BADQPOS): "bad qpos (NaN, Inf or huge position)",
    int(mujoco.mjtWarning.mjWARN_BADQVEL): "bad qvel (NaN, Inf or huge velocity)",
    int(mujoco.mjtWarning.mjWARN_BADQACC): "bad qacc (NaN, Inf or huge acceleration)",
}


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
    #: The object the held one is fitted to (the camera footprint's "target part"); "" if none.
    target_body: ClassVar[str] = ""
    #: The key conditions the scripted plan makes true, in the order it intends (ties allowed);
    #: a test holds every task's demos to it. Conditions left out may or may not turn true
    #: (a clean insertion need not touch its target).
    key_order: ClassVar[tuple[str, ...]] = ()
    #: Key conditions that say an arm holds something -> that arm: each must first turn true
    #: while that arm's `grasp` segment runs.
    grasp_keys: ClassVar[dict[str, str]] = {}
    #: The objects that make up the finished goal: at success each rests, over the table
    #: (None: every one of `objects`; a part that may still roll inside a closed target is left out).
    resting: ClassVar[tuple[str, ...] | None] = None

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
        # a part is released only when no body of either arm touches it: fingers, palm or links
        # (a part left leaning on a hand is held by it)
        self.arm_bodies = frozenset(b for bodies in robot.bodies.values() for b in bodies)
        self._probes: dict[str, ContactProbe] = {}
        self._latched: dict[str, bool] = {}
        self.body_id = {n: model.body(n).id for n in self.objects}
        self.qpos_adr = {n: free_joint_qpos(model, n) for n in self.objects}
        self._dof_adr = {n: int(model.jnt_dofadr[model.body_jntadr[b]]) for n, b in self.body_id.items()}
        goal = self.objects if self.resting is None else self.resting
        self._rest_dofs = np.array([self._dof_adr[n] + np.arange(6) for n in goal], dtype=int).reshape(-1, 6)
        self._rest_bodies = np.array([self.body_id[n] for n in goal], dtype=int)
        self._object_pos = np.array([a + np.arange(3) for a in self.qpos_adr.values()], dtype=int).reshape(-1)
        self._origin = model.qpos0[self._object_pos].tolist()
        self._goal_geoms = np.flatnonzero(np.isin(model.geom_bodyid, self._rest_bodies))
        platform = load_platform()
        sx, sy, _ = platform.table_size
        cx = platform.table_center_x
        self._table = (cx - sx / 2, cx + sx / 2, -sy / 2, sy / 2)

    def untouched(self, data: mujoco.MjData, name: str) -> bool:
        """No body of either arm touches object `name`: a target that stands on its own, not
        one an arm lifts, props up or pins at the moment of success."""
        if name not in self._probes:
            self._probes[name] = ContactProbe(self.model, [self.body_id[name]])
        return not (self.arm_bodies & self._probes[name].touching(data))

    @abc.abstractmethod
    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (qpos only; the env runs mj_forward)."""

    # --- state queries -----------------------------------------------------------------
    @abc.abstractmethod
    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        """The task's own named conditions of success (its docstring's "Success"), as
        (name, holds) pairs, each worked out only when the caller reaches it: a control step
        that needs the success alone stops at the first that fails (`succeeds`). The
        decisive placement comes first, as it is the one that fails in most states."""

    def goal_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        """Every one of `goal_tests`, as a dict."""
        return dict(self.goal_tests(data))

    def evaluate(self, data: mujoco.MjData) -> Evaluation:
        """Success only when the physical goal is met and holds: the simulated state is sound
        (`sound`), every one of the task's `goal_tests` holds, and the objects that make up
        the goal rest over the table. The guard lives here, not only in the env, so that no
        caller reads a success off a blown-up, reset or interpenetrating state. Records this
        state's latched conditions (see `latched_conditions`)."""
        if not self.sound(data):
            return Evaluation(False, {"physics_ok": False})
        self.record_latches(data)
        return self.verdict(data, self._latched)

    def succeeds(self, data: mujoco.MjData) -> bool:
        """`evaluate(data).success`, stopping at the first condition that fails: all that a
        control step needs. It records the latched conditions as `evaluate` does."""
        if not self.sound(data):
            return False
        self.record_latches(data)
        return (
            all(self._latched.values())
            and self._at_rest(data)
            and self._on_table(data)
            and all(ok for _, ok in self.goal_tests(data))
        )

    def verdict(self, data: mujoco.MjData, latched: dict[str, bool]) -> Evaluation:
        """Every condition of a sound state, with `latched` as the episode's latch record so
        far; records nothing (the env's lazily read step conditions call it on a copy)."""
        cond = self.goal_conditions(data)
        cond.update(latched)
        cond["assembly_at_rest"] = self._at_rest(data)
        cond["on_table"] = self._on_table(data)
        return Evaluation(all(cond.values()), cond)

    def latches(self) -> dict[str, bool]:
        """A copy of this episode's latch record (name -> held at every step so far)."""
        return dict(self._latched)

    def record_latches(self, data: mujoco.MjData) -> None:
        """Latch this state's `latched_conditions`: false for good once violated."""
        for name, ok in self.latched_conditions(data).items():
            self.latch(name, ok)

    def _at_rest(self, data: mujoco.MjData) -> bool:
        # plain floats over the few goal objects: every control step asks
        lin, ang = REST_LINEAR**2, REST_ANGULAR**2
        return all(
            a * a + b * b + c * c < lin and d * d + e * e + f * f < ang
            for a, b, c, d, e, f in data.qvel[self._rest_dofs].tolist()
        )

    def _on_table(self, data: mujoco.MjData) -> bool:
        x0, x1, y0, y1 = self._table
        return all(
            z > -TABLE_MARGIN and x0 < x < x1 and y0 < y < y1 for x, y, z in data.xpos[self._rest_bodies].tolist()
        )

    def begin_episode(self) -> None:
        """Forget what the last episode's latched conditions recorded (`env.reset` calls it)."""
        self._latched = {}

    def latched_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        """Conditions that must hold at every evaluated step of an episode, not only at its
        end: once one is false, `evaluate` keeps it false until the next `begin_episode`
        (a lock smashed open stays smashed). Default: none."""
        return {}

    def watches(self, data: mujoco.MjData) -> bool:
        """Whether the next control step must be checked at every physics substep (`watch`):
        where a transient shorter than a control step could defeat a mechanism. Default: never."""
        return False

    def watch(self, data: mujoco.MjData) -> None:
        """Check one physics substep (joint positions only: the kinematics are not recomputed
        between substeps) and latch what it violates, as `latched_conditions` do. Default:
        the latched conditions themselves."""
        self.record_latches(data)

    def latch(self, name: str, ok: bool) -> None:
        """Record a latched condition's value now: false for good once false."""
        self._latched[name] = self._latched.get(name, True) and ok

    def sound(self, data: mujoco.MjData) -> bool:
        """Whether `data` is a state an episode can be in: finite, with no instability warning
        (MuJoCo resets a blown-up state to the model's origin pose), its objects placed off
        their model origin, and no part of the goal (`resting`) sunk deeper than DEEPEST_CONTACT
        into anything (a stand knocked to the floor may land hard: not the goal's concern)."""
        warnings = data.warning.number  # a view: no wrapper per warning
        if any(warnings[i] for i in INSTABILITY):
            return False
        if not (math.isfinite(float(data.qpos.sum())) and math.isfinite(float(data.qvel.sum()))):
            return False  # a NaN or an infinity anywhere makes its sum one
        if data.qpos[self._object_pos].tolist() == self._origin:
            return False  # every object where the model defines it: never placed (a reset mjData)
        if data.ncon:
            con = data.contact
            dist = con.dist
            if dist.min() < -DEEPEST_CONTACT and np.isin(con.geom[dist < -DEEPEST_CONTACT], self._goal_geoms).any():
                return False
        return True

    @abc.abstractmethod
    def in_alignment(self, data: mujoco.MjData) -> bool:
        """Whether this state is in the alignment phase: final approach and contact near the target."""

    @abc.abstractmethod
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        """Named booleans (grasped, in contact, inserted, ...); a key moment is a frame where one flips."""

    @abc.abstractmethod
    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        """Target-relative error (dx, dy, dz [m], angle [rad]) of the acting TCP or held object."""

    # --- the state track's privileged observation ----------------------------------------------
    #: Names of `state_scalars`, the task's phase-relevant numbers beyond poses (a lock's turn).
    scalar_names: ClassVar[tuple[str, ...]] = ()

    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """(4, 4) world pose the held object must reach (its insertion goal)."""
        return self.insertion(data).goal

    def state_scalars(self, data: mujoco.MjData) -> tuple[float, ...]:
        """Values of `scalar_names` in this state."""
        return ()

    def standing(self, data: mujoco.MjData, name: str) -> bool:
        """Whether a task object stands as the task intends (its z axis within TARGET_TILT_TOL
        of world z)."""
        return bool(tilt_angle(data.xmat[self.body_id[name]].reshape(3, 3)) < TARGET_TILT_TOL)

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
        v = self.velocity(data, name)
        return math.sqrt(float(v @ v))  # np.linalg.norm's own sum, without its overhead: every step asks

    def insertion(self, data: mujoco.MjData) -> Insertion:
        """The decisive motion from this state's object poses (see `Insertion`). Every paper
        task defines it; the contact-fidelity tests and scripted plans need it."""
        raise NotImplementedError(f"task {self.name!r} defines no insertion")

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """The scripted demonstration: a generator of `tasks.plan.Segment`s, resumed after each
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


def heading_from_base(side: str, xy) -> float:
    """Direction [rad] from an arm's base to a point on the table, about world z."""
    base = load_platform().arm_base_pos[side]
    return float(np.arctan2(xy[1] - base[1], xy[0] - base[0]))
