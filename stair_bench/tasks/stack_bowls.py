"""StackBowls (paper Sec. 4.1, easy): put the small bowl into the large one.

Task description
    Two ceramic bowls stand on the table in front of the right arm. The right arm grips the
    small bowl by its rim wall, carries it over the large bowl, lowers it in and lets go.
Objects
    Large bowl: floor radius 55 mm, rim radius 75 mm, 50 mm tall, 4 mm walls (~0.3 kg).
    Small bowl: floor radius 35 mm, rim radius 47 mm, 40 mm tall, 5 mm melamine walls (~0.07 kg).
    Collision: a floor disc and a ring of 16 boxes per wall whose inner faces are the wall.
Tolerances (coarse, centimetres)
    The small bowl lies flat in the large one for any centre offset up to 15 mm (the gap
    between the small foot and the large wall); success asks for 15 mm. Tilt up to 8 deg.
Randomisation
    Large bowl centre x in [0.30, 0.36] m, y in [-0.17, -0.12] m; small bowl x in
    [0.26, 0.34] m, y in [-0.37, -0.31] m; both at any yaw (they are round).
Success
    The small bowl rests flat inside the large one (its bottom on the large floor, centres
    within 15 mm, tilt < 8 deg, speed < 1 cm/s), and no part of either arm touches it or the
    large bowl (which stands on its own).
Alignment phase
    The small bowl is off the table and within 60 mm (horizontally) and 70 mm (above its
    resting height) of its goal in the large bowl, or touching the large bowl.
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, large_bowl, small_bowl, target (the small bowl's seat in the large
    one): 5 slots of 9, 45 numbers.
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
    pose_matrix,
    tilt_angle,
    tilted_down,
    yaw_quat,
    z_angle,
)
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task, heading_from_base
from stair_bench.tasks.objects import CERAMIC, PLASTIC, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

LARGE = {"floor_r": 0.055, "flare": 0.020, "height": 0.050, "wall": 0.004}
SMALL = {"floor_r": 0.035, "flare": 0.012, "height": 0.040, "wall": 0.005}
LARGE_X, LARGE_Y = (0.30, 0.36), (-0.17, -0.12)
SMALL_X, SMALL_Y = (0.26, 0.34), (-0.37, -0.31)
CENTRE_TOL_M = 0.015
TILT_TOL_RAD = np.deg2rad(8.0)
REST_SPEED = 0.01
GRASP_DEPTH_M = 0.006  # TCP this far below the small bowl's rim


def _add_bowl(spec: mujoco.MjSpec, name: str, dims: dict, rgba, material) -> None:
    body = spec.worldbody.add_body(name=name)
    body.add_freejoint(name=f"{name}_free")
    part = Part(spec, body, name, material, rgba)
    wall, r = dims["wall"], dims["floor_r"]
    part.cylinder(r + wall, wall / 2, pos=(0, 0, wall / 2))
    part.ring(r, wall, wall, dims["height"], pieces=16, flare=dims["flare"])
    part.finish()


def _rim_grip(dims: dict, bowl_xy: np.ndarray) -> Grip:
    """Pinch the rim wall on the bowl's side to the right of the arm's line of sight, so the
    fingers close along the bowl's radius while the gripper tilts away from the base."""
    heading = heading_from_base("right", bowl_xy)
    phi = heading - np.pi / 2
    r = dims["floor_r"] + dims["flare"] * (1 - GRASP_DEPTH_M / dims["height"]) + dims["wall"] / 2
    tcp = np.eye(4)
    tcp[:3, :3] = tilted_down(heading)
    tcp[:3, 3] = (r * np.cos(phi), r * np.sin(phi), dims["height"] - GRASP_DEPTH_M)
    return Grip("right", "small_bowl", tcp, width=dims["wall"] * 1.05)


@register
class StackBowls(Task):
    name = "stack_bowls"
    env_name = "StackBowls"
    level = "easy"
    arms = ("right",)
    instruction = "put the small bowl into the large bowl"
    max_episode_steps = 600
    tolerances: ClassVar[dict[str, float]] = {
        "centre_tolerance_mm": CENTRE_TOL_M * 1000,
        "flat_fit_gap_mm": (LARGE["floor_r"] - SMALL["floor_r"] - SMALL["wall"]) * 1000,
        "tilt_tolerance_deg": float(np.rad2deg(TILT_TOL_RAD)),
    }
    constructed_states = ("solved", "beside", "inverted")
    objects = ("large_bowl", "small_bowl")
    target_body = "large_bowl"
    key_order = ("grasped", "placed")
    grasp_keys: ClassVar[dict[str, str]] = {"grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        _add_bowl(spec, "large_bowl", LARGE, (0.25, 0.45, 0.65, 1.0), CERAMIC)
        _add_bowl(spec, "small_bowl", SMALL, (0.92, 0.75, 0.35, 1.0), PLASTIC)

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._large, self._small = model.body("large_bowl").id, model.body("small_bowl").id
        self._contacts = ContactProbe(model, [self._small])
        self._fingers = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        for name, (xr, yr) in {"large_bowl": (LARGE_X, LARGE_Y), "small_bowl": (SMALL_X, SMALL_Y)}.items():
            pos = (rng.uniform(*xr), rng.uniform(*yr), 0.0)
            self.place(data, name, pose_matrix(pos, yaw_quat(rng.uniform(-np.pi, np.pi))))

    # --- geometry of the goal -------------------------------------------------------------
    def _goal_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self._large] + data.xmat[self._large].reshape(3, 3)[:, 2] * LARGE["wall"]

    def _offset(self, data: mujoco.MjData) -> np.ndarray:
        """Small bowl position relative to its goal, in the large bowl's axis frame (x towards world x)."""
        frame = axis_frame(data.xmat[self._large].reshape(3, 3)[:, 2])
        return frame.T @ (data.xpos[self._small] - self._goal_pos(data))

    def _relative_tilt(self, data: mujoco.MjData) -> float:
        return z_angle(data, self._large, self._small)

    def _placed(self, data: mujoco.MjData) -> bool:
        height, off_axis = axial_radial(data, self._large, self._small, LARGE["wall"])
        if abs(height) >= 0.003 or off_axis > CENTRE_TOL_M:
            return False  # not at the goal's height or off its centre (d below)
        d = self._offset(data)
        return bool(
            np.hypot(d[0], d[1]) <= CENTRE_TOL_M and abs(d[2]) < 0.003 and self._relative_tilt(data) < TILT_TOL_RAD
        )

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        touching = self._contacts.touching(data)
        return {
            "grasped": self._fingers <= touching,
            "contact": self._large in touching,
            "placed": self._placed(data),
        }

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "placed", self._placed(data)
        yield "released", not (self.arm_bodies & self._contacts.touching(data))
        yield "at_rest", self.speed(data, "small_bowl") < REST_SPEED
        yield "upright", bool(tilt_angle(data.xmat[self._large].reshape(3, 3)) < TILT_TOL_RAD)
        yield "large_bowl_free", self.untouched(data, "large_bowl")

    def in_alignment(self, data: mujoco.MjData) -> bool:
        touching = self._contacts.touching(data)
        if self._large in touching:
            return True
        d = self._offset(data)
        off_table = data.xpos[self._small, 2] > 0.003
        return bool(off_table and np.hypot(d[0], d[1]) < 0.06 and -0.005 < d[2] < 0.07)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([*self._offset(data), self._relative_tilt(data)])

    # --- decisive motion and constructed states ---------------------------------------------
    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        return pose_matrix(self._goal_pos(data), [1, 0, 0, 0])

    def insertion(self, data: mujoco.MjData) -> Insertion:
        goal = self.target_pose(data)
        grip = _rim_grip(SMALL, goal[:2, 3])
        clearance = LARGE["floor_r"] - SMALL["floor_r"] - SMALL["wall"]
        return Insertion(
            grip=grip,
            goal=goal,
            approach=np.array([0.0, 0.0, -1.0]),
            start_distance=0.05,
            clearance=clearance,
            offset_dir=np.array([1.0, 0.0, 0.0]),
            done="placed",
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Pinch the small bowl's rim, carry it over the large one, lower it in, let go."""
        small_xy = data.xpos[self._small, :2].copy()
        grip = _rim_grip(SMALL, small_xy)
        yield from plan.pick(grip, pose_matrix([*small_xy, 0.0], [1, 0, 0, 0]) @ grip.tcp_in_object)
        yield from plan.insert(data, self.insertion(data), grip, fold=0, speed=0.06, entry=0.01)
        yield from plan.release(data, "right", [0.0, 0.0, 0.05])

    def construct(self, data: mujoco.MjData, state: str) -> None:
        large = body_pose(data, self._large)
        goal = self._goal_pos(data)
        if state == "solved":
            self.place(data, "small_bowl", pose_matrix(goal, [1, 0, 0, 0]))
        elif state == "beside":  # on the table, touching the large bowl from outside
            away = np.array([-1.0, -1.0, 0.0]) / np.sqrt(2)
            gap = LARGE["floor_r"] + LARGE["flare"] + LARGE["wall"] + SMALL["floor_r"] + SMALL["flare"] + 0.004
            self.place(data, "small_bowl", pose_matrix(large[:3, 3] + gap * away, [1, 0, 0, 0]))
        elif state == "inverted":  # upside down on the large bowl's floor, centred
            pos = goal + np.array([0, 0, SMALL["height"] + 0.001])
            self.place(data, "small_bowl", pose_matrix(pos, [0, 1, 0, 0]))
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
