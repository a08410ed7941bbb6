"""InsertFlowers (paper Sec. 4.1, middle): put the flower's stem into the vase's narrow neck.

Task description
    A flower stands in a wide holder; a narrow-necked vase stands beside it. The right arm
    pinches the stem, lifts the flower out, carries it over the vase, threads the stem
    through the neck and lets go.
Objects
    Flower: stem 6 mm across, 130 mm long, head 24 mm across (~4 g). Vase: 46 mm across,
    70 mm tall, hollow, neck bore 11 mm across and 10 mm long (~0.12 kg). Holder: a tube of
    20 mm bore, 30 mm deep, on a heavy foot. Collision: capsule stem, sphere head; the neck is
    a ring of 16 boxes whose inner faces are the bore.
Tolerances (middle: millimetres)
    Radial clearance of the stem in the neck 2.5 mm (the stem's rounded end adds ~3 mm of
    lead-in); success asks for 30 mm insertion below the neck's top and < 15 deg tilt.
Randomisation
    Holder centre x in [0.26, 0.32] m, y in [-0.38, -0.32] m; vase x in [0.30, 0.36] m,
    y in [-0.18, -0.12] m. The flower starts in the holder and leans to rest during reset.
Success
    The stem's bottom is at least 30 mm below the top of the neck and inside the vase (above
    its floor, within its wall), the stem passes through the bore with its 3 mm radius (its
    axis within 2.5 mm of the neck's), tilt < 15 deg, the flower is at rest, no part of either
    arm touches it or the vase, and the vase stands (its axis within 10 deg of vertical). As
    on every task (`Task.evaluate`): the state is sound, and flower and vase rest over the table.
Alignment phase
    The stem's bottom is within 25 mm (horizontally) of the neck's axis and less than 40 mm
    above the neck's top, or the flower touches the vase.
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, flower, vase, holder, target (the flower fully in the neck):
    6 slots of 9, 54 numbers.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np

from stair_bench.geometry import (
    axial_radial,
    axis_frame,
    body_pose,
    frame_pose,
    pose_matrix,
    tilted_down,
    yaw_quat,
    z_angle,
)
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task, heading_from_base
from stair_bench.tasks.objects import CERAMIC, PLANT, Material, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

STEM_R, STEM_LEN, HEAD_R = 0.003, 0.13, 0.012
VASE_R, VASE_FLOOR, VASE_BODY_TOP, NECK_TOP = 0.023, 0.008, 0.060, 0.070
NECK_R = 0.0055
VASE_WALL = 0.003
HOLDER_R, HOLDER_FOOT, HOLDER_TOP = 0.005, 0.006, 0.036
HOLDER_X, HOLDER_Y = (0.26, 0.32), (-0.38, -0.32)
VASE_X, VASE_Y = (0.30, 0.36), (-0.18, -0.12)
DEPTH = 0.030  # required insertion below the neck top
GOAL_DEPTH = 0.035  # where the arm releases it
TILT_TOL = np.deg2rad(15.0)
GRASP_ON_STEM = 0.075  # TCP height above the stem's bottom
REST_SPEED = 0.01
FIT_TOL = 0.0005  # [m] contacts here settle this far into a surface; deeper is interpenetration
HEAD = Material(density=150.0, friction=(1.0, 0.005, 0.0001))  # petals: light


@register
class InsertFlowers(Task):
    name = "insert_flowers"
    env_name = "InsertFlowers"
    level = "middle"
    arms = ("right",)
    instruction = "insert the flower into the vase"
    max_episode_steps = 600
    settle_time = 1.0
    tolerances: ClassVar[dict[str, float]] = {
        "radial_clearance_mm": (NECK_R - STEM_R) * 1000,
        "insertion_depth_mm": DEPTH * 1000,
        "tilt_tolerance_deg": float(np.rad2deg(TILT_TOL)),
    }
    constructed_states = ("solved", "lying_beside", "in_holder")
    objects = ("flower", "vase", "holder")
    resting = ("flower", "vase")  # the holder it came from is not part of the goal
    target_body = "vase"
    key_order = ("grasped", "entered", "inserted")
    grasp_keys: ClassVar[dict[str, str]] = {"grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        flower = spec.worldbody.add_body(name="flower")
        flower.add_freejoint(name="flower_free")
        part = Part(spec, flower, "flower", PLANT, (0.25, 0.55, 0.2, 1.0))
        part.capsule(STEM_R, (STEM_LEN - 2 * STEM_R) / 2, pos=(0, 0, STEM_LEN / 2))
        part.finish()
        head = Part(spec, flower, "flower_head", HEAD, (0.9, 0.3, 0.45, 1.0))
        head.capsule(HEAD_R, 0.004, pos=(0, 0, STEM_LEN + HEAD_R * 0.6))
        head.finish()

        vase = spec.worldbody.add_body(name="vase")
        vase.add_freejoint(name="vase_free")
        part = Part(spec, vase, "vase", CERAMIC, (0.3, 0.6, 0.75, 1.0))
        part.cylinder(VASE_R, VASE_FLOOR / 2, pos=(0, 0, VASE_FLOOR / 2))
        part.ring(VASE_R - VASE_WALL, VASE_WALL, VASE_FLOOR, VASE_BODY_TOP)
        part.ring(NECK_R, VASE_R - NECK_R, VASE_BODY_TOP, NECK_TOP)
        part.finish()

        holder = spec.worldbody.add_body(name="holder")
        holder.add_freejoint(name="holder_free")
        part = Part(spec, holder, "holder", CERAMIC, (0.55, 0.5, 0.45, 1.0))
        part.cylinder(0.03, HOLDER_FOOT / 2, pos=(0, 0, HOLDER_FOOT / 2))
        part.ring(HOLDER_R, 0.004, HOLDER_FOOT, HOLDER_TOP, pieces=12)
        part.finish()

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._flower, self._vase, self._holder = (model.body(n).id for n in ("flower", "vase", "holder"))
        self._contacts = ContactProbe(model, [self._flower])
        self._fingers = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        holder = np.array([rng.uniform(*HOLDER_X), rng.uniform(*HOLDER_Y), 0.0])
        vase = np.array([rng.uniform(*VASE_X), rng.uniform(*VASE_Y), 0.0])
        self.place(data, "holder", pose_matrix(holder, yaw_quat(rng.uniform(-np.pi, np.pi))))
        self.place(data, "vase", pose_matrix(vase, yaw_quat(rng.uniform(-np.pi, np.pi))))
        flower = holder + np.array([0, 0, HOLDER_FOOT + 0.0005])
        self.place(data, "flower", pose_matrix(flower, yaw_quat(rng.uniform(-np.pi, np.pi))))

    # --- geometry of the goal -------------------------------------------------------------
    def _neck_top(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self._vase] + data.xmat[self._vase].reshape(3, 3)[:, 2] * NECK_TOP

    def _bottom_error(self, data: mujoco.MjData) -> np.ndarray:
        """Stem bottom relative to the neck's top centre, in the vase's axis frame (x towards world x)."""
        frame = axis_frame(data.xmat[self._vase].reshape(3, 3)[:, 2])
        return frame.T @ (data.xpos[self._flower] - self._neck_top(data))

    def _tilt(self, data: mujoco.MjData) -> float:
        return z_angle(data, self._vase, self._flower)

    def _through_bore(self, data: mujoco.MjData) -> bool:
        """The stem crosses the neck's top plane inside the bore, its radius and all (to within
        FIT_TOL), and its end lies inside the vase: above the floor, within the body's wall."""
        rot_v = data.xmat[self._vase].reshape(3, 3)
        bottom = rot_v.T @ (data.xpos[self._flower] - self._neck_top(data))
        axis = rot_v.T @ data.xmat[self._flower].reshape(3, 3)[:, 2]
        if axis[2] < 0.2 or bottom[2] > 0:
            return False
        at_top = bottom + axis * (-bottom[2] / axis[2])
        in_bore = np.hypot(at_top[0], at_top[1]) < NECK_R - STEM_R + FIT_TOL
        above_floor = bottom[2] > VASE_FLOOR - NECK_TOP - FIT_TOL
        within = np.hypot(bottom[0], bottom[1]) < VASE_R - VASE_WALL - STEM_R + FIT_TOL
        return bool(in_bore and above_floor and within)

    def _inserted(self, data: mujoco.MjData, depth: float = DEPTH) -> bool:
        height, off_axis = axial_radial(data, self._vase, self._flower, NECK_TOP)
        if height > -depth or off_axis > VASE_R - VASE_WALL - STEM_R + FIT_TOL:
            return False  # the stem's end not that deep, or outside the wall (the tests below)
        return bool(self._bottom_error(data)[2] <= -depth and self._through_bore(data))

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        touching = self._contacts.touching(data)
        return {
            "grasped": self._fingers <= touching,
            "contact": self._vase in touching,
            "entered": self._inserted(data, depth=0.0),
            "inserted": self._inserted(data),
        }

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "inserted", self._inserted(data)
        yield "upright", bool(self._tilt(data) < TILT_TOL)
        yield "vase_standing", self.standing(data, "vase")
        yield "vase_free", self.untouched(data, "vase")
        yield "released", not (self.arm_bodies & self._contacts.touching(data))
        yield "at_rest", self.speed(data, "flower") < REST_SPEED

    def in_alignment(self, data: mujoco.MjData) -> bool:
        if self._vase in self._contacts.touching(data):
            return True
        d = self._bottom_error(data)
        return bool(np.hypot(d[0], d[1]) < 0.025 and d[2] < 0.04)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([*self._bottom_error(data), self._tilt(data)])

    # --- decisive motion and constructed states ---------------------------------------------
    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        return pose_matrix(self._neck_top(data) - np.array([0, 0, GOAL_DEPTH]), [1, 0, 0, 0])

    def insertion(self, data: mujoco.MjData) -> Insertion:
        top = self._neck_top(data)
        goal = self.target_pose(data)
        tcp = np.eye(4)
        tcp[:3, :3] = tilted_down(heading_from_base("right", top[:2]))
        tcp[:3, 3] = goal[:3, 3] + np.array([0, 0, GRASP_ON_STEM])
        return Insertion(
            grip=Grip("right", "flower", np.linalg.inv(goal) @ tcp, width=2 * STEM_R),
            goal=goal,
            approach=np.array([0.0, 0.0, -1.0]),
            start_distance=GOAL_DEPTH + 0.02,
            clearance=NECK_R - STEM_R,
            offset_dir=np.array([1.0, 0.0, 0.0]),
            done="inserted",
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Pinch the stem, draw the flower up out of its holder, thread it into the neck, let go."""
        flower = body_pose(data, self._flower)
        tcp = frame_pose(
            tilted_down(heading_from_base("right", flower[:2, 3])), flower[:3, 3] + flower[:3, 2] * GRASP_ON_STEM
        )
        grip = Grip("right", "flower", np.linalg.inv(flower) @ tcp, width=2 * STEM_R)
        yield from plan.pick(grip, tcp, lift=HOLDER_TOP + 0.03)
        yield from plan.insert(data, self.insertion(data), grip, fold=0, speed=0.1, entry=GOAL_DEPTH)
        yield from plan.release(data, "right", [0.0, 0.0, 0.04])

    def construct(self, data: mujoco.MjData, state: str) -> None:
        if state == "solved":  # standing in the vase, bottom on its floor
            vase = body_pose(data, self._vase)
            self.place(data, "flower", pose_matrix(vase[:3, 3] + vase[:3, 2] * (VASE_FLOOR + 0.0005), [1, 0, 0, 0]))
        elif state == "lying_beside":  # on the table, stem along x, passing the vase
            pose = np.eye(4)
            pose[:3, :3] = [[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]]  # stem axis (body z) along world x
            pose[:3, 3] = data.xpos[self._vase] + [-0.06, -(VASE_R + HEAD_R + 0.003), HEAD_R + 0.001]
            self.place(data, "flower", pose)
        elif state == "in_holder":
            holder = data.xpos[self._holder]
            self.place(data, "flower", pose_matrix(holder + np.array([0, 0, HOLDER_FOOT + 0.0005]), [1, 0, 0, 0]))
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
