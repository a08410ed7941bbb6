"""InsertPenCap (paper Sec. 4.1 and Fig. 1, middle, two arms): cap the pen.

Task description
    A pen stands in a pen cup in front of the left arm; its cap stands open end down in
    front of the right arm. The left arm lifts the pen out and holds it upright between the
    arms; the right arm picks the cap, brings it over the pen, pushes it on and lets go.
Objects
    Pen: 10 mm across, 140 mm long, rounded end (~12 g). Cap: 38 mm long, bore 11.2 mm across
    and 35 mm deep, 1.5 mm wall (~3 g): a ring of 16 boxes whose inner faces are the bore, and
    a closed roof. Pen cup: 14 mm bore, 30 mm deep, heavy foot.
Tolerances (middle: millimetres)
    Radial clearance 0.6 mm; the pen's rounded end (5 mm radius) leads the cap in from up to
    ~5 mm off axis; past ~2 deg the cap jams on the 0.6 mm clearance before it is fully on.
    Success asks for 15 mm overlap with the axes within 5 deg.
Randomisation
    Pen cup centre x in [0.26, 0.32] m, y in [0.14, 0.20] m; cap x in [0.28, 0.34] m,
    y in [-0.20, -0.14] m; both at any yaw. The pen leans to rest in its cup during reset.
Success
    The cap is on the pen: the pen's end inside the bore, between 15 mm of overlap and the
    bore's 35 mm depth, the mouth within 1.6 mm of the pen's axis (the 0.6 mm clearance, the
    tilt it allows and the contacts' give), axes within 5 deg; no part of either arm touches
    the cap and it is at rest on the pen. As on every task (`Task.evaluate`): the state is
    sound, and pen and cap rest (held still) over the table.
Alignment phase
    The cap's mouth is within 25 mm (across the pen axis) and 40 mm (along it) of the pen's
    end, or the cap touches the pen.
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, pen, cap, pen_cup, target (the cap seated on the held pen):
    6 slots of 9, 54 numbers.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np

from stair_bench.geometry import axis_frame, body_pose, frame_pose, pose_matrix, tilted_down, yaw_quat, z_angle
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task, heading_from_base
from stair_bench.tasks.objects import CERAMIC, PLASTIC, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

PEN_R, PEN_LEN = 0.005, 0.140
CAP_BORE, CAP_WALL, CAP_DEPTH, CAP_LEN = 0.0056, 0.0015, 0.035, 0.038
CUP_R, CUP_FOOT, CUP_TOP = 0.007, 0.006, 0.036
CUP_X, CUP_Y = (0.26, 0.32), (0.14, 0.20)
CAP_X, CAP_Y = (0.28, 0.34), (-0.20, -0.14)
MEET = np.array([0.32, 0.0, 0.015])  # where the left arm holds the pen's bottom end
OVERLAP = 0.015
#: [m] how far off the pen's axis the mouth of a cap on it may sit beyond the radial clearance:
#: the tilt the 0.6 mm clearance allows over the bore's depth, and the contacts' give
MOUTH_TOL = 0.001
GOAL_OVERLAP = 0.025
COAXIAL_TOL = np.deg2rad(5.0)
PEN_GRASP = 0.05  # left TCP above the pen's bottom
CAP_GRASP = 0.026  # right TCP above the cap's mouth
REST_SPEED = 0.01


@register
class InsertPenCap(Task):
    name = "insert_pen_cap"
    env_name = "InsertPenCap"
    level = "middle"
    arms = ("left", "right")
    instruction = "put the cap on the pen"
    max_episode_steps = 900
    settle_time = 1.0
    tolerances: ClassVar[dict[str, float]] = {
        "radial_clearance_mm": (CAP_BORE - PEN_R) * 1000,
        "lead_in_mm": PEN_R * 1000,
        "overlap_mm": OVERLAP * 1000,
        "coaxial_tolerance_deg": float(np.rad2deg(COAXIAL_TOL)),
    }
    constructed_states = ("solved", "cap_beside", "cap_lying")
    objects = ("pen", "cap", "pen_cup")
    resting = ("pen", "cap")  # held aloft over the table; the cup is not part of the goal
    target_body = "pen"
    key_order = ("pen_grasped", "cap_grasped", "entered", "capped")
    grasp_keys: ClassVar[dict[str, str]] = {"pen_grasped": "left", "cap_grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        pen = spec.worldbody.add_body(name="pen")
        pen.add_freejoint(name="pen_free")
        part = Part(spec, pen, "pen", PLASTIC, (0.95, 0.95, 0.92, 1.0))
        part.capsule(PEN_R, (PEN_LEN - 2 * PEN_R) / 2, pos=(0, 0, PEN_LEN / 2))
        part.finish()

        cap = spec.worldbody.add_body(name="cap")
        cap.add_freejoint(name="cap_free")
        part = Part(spec, cap, "cap", PLASTIC, (0.1, 0.25, 0.75, 1.0))
        part.ring(CAP_BORE, CAP_WALL, 0.0, CAP_DEPTH)
        part.cylinder(CAP_BORE + CAP_WALL, (CAP_LEN - CAP_DEPTH) / 2, pos=(0, 0, (CAP_LEN + CAP_DEPTH) / 2))
        part.box((0.0015, 0.002, 0.012), pos=(CAP_BORE + CAP_WALL + 0.0015, 0, CAP_LEN - 0.014), collide=False)
        part.finish()

        cup = spec.worldbody.add_body(name="pen_cup")
        cup.add_freejoint(name="pen_cup_free")
        part = Part(spec, cup, "pen_cup", CERAMIC, (0.35, 0.35, 0.38, 1.0))
        part.cylinder(0.03, CUP_FOOT / 2, pos=(0, 0, CUP_FOOT / 2))
        part.ring(CUP_R, 0.004, CUP_FOOT, CUP_TOP, pieces=12)
        part.finish()

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._pen, self._cap, self._cup = (model.body(n).id for n in ("pen", "cap", "pen_cup"))
        self._cap_contacts = ContactProbe(model, [self._cap])
        self._pen_contacts = ContactProbe(model, [self._pen])
        self._left = set(robot.finger_bodies["left"])
        self._right = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        cup = np.array([rng.uniform(*CUP_X), rng.uniform(*CUP_Y), 0.0])
        cap = np.array([rng.uniform(*CAP_X), rng.uniform(*CAP_Y), 0.0])
        self.place(data, "pen_cup", pose_matrix(cup, yaw_quat(rng.uniform(-np.pi, np.pi))))
        self.place(data, "cap", pose_matrix(cap, yaw_quat(rng.uniform(-np.pi, np.pi))))
        pen = cup + np.array([0, 0, CUP_FOOT + 0.0005])
        self.place(data, "pen", pose_matrix(pen, yaw_quat(rng.uniform(-np.pi, np.pi))))

    # --- geometry of the goal -------------------------------------------------------------
    def _mouth_error(self, data: mujoco.MjData) -> np.ndarray:
        """The cap's mouth centre relative to the pen's end, in the pen's axis frame (z along
        it, x towards world x)."""
        axis = data.xmat[self._pen].reshape(3, 3)[:, 2]
        tip = data.xpos[self._pen] + axis * PEN_LEN
        return axis_frame(axis).T @ (data.xpos[self._cap] - tip)

    def _axis_angle(self, data: mujoco.MjData) -> float:
        return z_angle(data, self._pen, self._cap)

    def _overlap(self, data: mujoco.MjData) -> float:
        """How far the pen's end reaches into the bore [m]; 0 unless the end is inside the bore:
        the mouth around the pen's axis, below the end, and no deeper than the bore (a cap
        beyond the pen's far end, or under a pen held above it, is coaxial but not on it)."""
        d = self._mouth_error(data)
        if np.hypot(d[0], d[1]) > CAP_BORE - PEN_R + MOUTH_TOL or d[2] > 0 or -d[2] > CAP_DEPTH + 0.001:
            return 0.0  # off the pen's axis by more than the bore lets a cap on it be
        return float(-d[2])

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        cap_touch = self._cap_contacts.touching(data)
        pen_touch = self._pen_contacts.touching(data)
        overlap = self._overlap(data)
        return {
            "pen_grasped": self._left <= pen_touch,
            "cap_grasped": self._right <= cap_touch,
            "contact": self._pen in cap_touch,
            "entered": overlap > 0.002,
            "capped": overlap >= OVERLAP and self._axis_angle(data) < COAXIAL_TOL,
        }

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "overlap", self._overlap(data) >= OVERLAP
        yield "coaxial", bool(self._axis_angle(data) < COAXIAL_TOL)
        yield "released", not (self.arm_bodies & self._cap_contacts.touching(data))
        relative = self.velocity(data, "cap") - self.velocity(data, "pen")
        yield "at_rest", math.sqrt(float(relative @ relative)) < REST_SPEED

    def in_alignment(self, data: mujoco.MjData) -> bool:
        if self._pen in self._cap_contacts.touching(data):
            return True
        d = self._mouth_error(data)
        return bool(np.hypot(d[0], d[1]) < 0.025 and -CAP_DEPTH < d[2] < 0.04)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([*self._mouth_error(data), self._axis_angle(data)])

    # --- decisive motion and constructed states ---------------------------------------------
    def pen_grip(self) -> Grip:
        """The left arm holds the pen upright at MEET, fingers across its axis."""
        pen = pose_matrix(MEET, [1, 0, 0, 0])
        tcp = np.eye(4)
        tcp[:3, :3] = tilted_down(heading_from_base("left", MEET[:2]))
        tcp[:3, 3] = MEET + np.array([0, 0, PEN_GRASP])
        return Grip("left", "pen", np.linalg.inv(pen) @ tcp, width=2 * PEN_R)

    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        goal = body_pose(data, self._pen)
        goal[:3, 3] = goal[:3, 3] + goal[:3, 2] * (PEN_LEN - GOAL_OVERLAP)
        return goal

    def insertion(self, data: mujoco.MjData) -> Insertion:
        goal = self.target_pose(data)
        axis = goal[:3, 2]
        tcp = np.eye(4)
        tcp[:3, :3] = tilted_down(heading_from_base("right", goal[:2, 3]))
        tcp[:3, 3] = goal[:3, 3] + axis * CAP_GRASP
        return Insertion(
            grip=Grip("right", "cap", np.linalg.inv(goal) @ tcp, width=2 * (CAP_BORE + CAP_WALL)),
            goal=goal,
            approach=-axis,
            start_distance=0.03,
            clearance=CAP_BORE - PEN_R + PEN_R,  # radial clearance plus the rounded end's lead-in
            offset_dir=np.array([1.0, 0.0, 0.0]),
            done="capped",
            angle_tolerance=COAXIAL_TOL,
            angle_axis=np.cross(axis, [1.0, 0.0, 0.0]) / np.linalg.norm(np.cross(axis, [1.0, 0.0, 0.0])),
            support=self.pen_grip(),
            support_pose=pose_matrix(MEET, [1, 0, 0, 0]),
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Left: draw the pen up out of its cup and hold it upright at MEET. Right: pick the
        cap, bring it over the pen's end, push it on, let go."""
        pen = body_pose(data, self._pen)
        tcp = frame_pose(tilted_down(heading_from_base("left", pen[:2, 3])), pen[:3, 3] + pen[:3, 2] * PEN_GRASP)
        grip = Grip("left", "pen", np.linalg.inv(pen) @ tcp, width=2 * PEN_R)
        yield from plan.pick(grip, tcp, lift=CUP_TOP + 0.04)
        achieved = plan.held_tcp(data, grip)
        nominal = self.pen_grip()
        meet = plan.about_axis(pose_matrix(MEET, [1, 0, 0, 0]), achieved, nominal.tcp_in_object, fold=0)
        held = dataclasses.replace(grip, tcp_in_object=achieved)
        yield Segment("present pen", "transport", {"left": meet @ achieved}, track=held, pause=0.2)

        cap = body_pose(data, self._cap)
        tcp = frame_pose(tilted_down(heading_from_base("right", cap[:2, 3])), cap[:3, 3] + cap[:3, 2] * CAP_GRASP)
        grip = Grip("right", "cap", np.linalg.inv(cap) @ tcp, width=2 * (CAP_BORE + CAP_WALL))
        yield from plan.pick(grip, tcp, lift=0.06)
        ins = self.insertion(data)

        def goal() -> np.ndarray:  # the pen sways a little in the left hand: follow it
            return self.insertion(data).goal

        yield from plan.insert(data, ins, grip, fold=0, goal=goal, above=0.01, entry=GOAL_OVERLAP)
        yield from plan.release(data, "right", -0.04 * ins.approach)

    def construct(self, data: mujoco.MjData, state: str) -> None:
        cup = body_pose(data, self._cup)
        pen_pose = pose_matrix(cup[:3, 3] + np.array([0, 0, CUP_FOOT + 0.0005]), [1, 0, 0, 0])
        self.place(data, "pen", pen_pose)
        if state == "solved":  # the capped pen standing in its cup
            seat = pen_pose.copy()
            seat[:3, 3] += np.array([0, 0, PEN_LEN - CAP_DEPTH + 0.0005])
            self.place(data, "cap", seat)
        elif state == "cap_beside":  # standing on the table against the cup
            self.place(data, "cap", pose_matrix(cup[:3, 3] + np.array([0, -0.03 - 0.0075, 0]), [1, 0, 0, 0]))
        elif state == "cap_lying":  # lying on the table next to the cup, mouth towards the pen
            pose = np.eye(4)
            pose[:3, :3] = [[0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0]]
            pose[:3, 3] = cup[:3, 3] + np.array([-0.075, -0.04, CAP_BORE + CAP_WALL + 0.0005])
            self.place(data, "cap", pose)
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
