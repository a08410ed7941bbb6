"""StackLego (paper Sec. 4.1, easy): seat a 2x2 Duplo-size brick on the base brick's studs.

Task description
    A 2x2 base brick is fixed on a baseplate; a tall 2x2 brick lies beside it. The right arm
    grips the loose brick by two opposite faces, carries it over the base, lowers it onto the
    studs until it sits flush and lets go.
Objects (Duplo dimensions)
    Bricks 31.8 mm square, studs 9.4 mm across, 4.5 mm tall, on a 16 mm pitch, with a 1.5 mm
    chamfer on their tops (convex mesh pieces). Loose brick: 2x2x2 (38.4 mm tall, ~14 g),
    hollow underneath: 1.6 mm walls, cavity roof 5 mm up. Base: brick + plate, ~0.12 kg.
Tolerances (easy: a few millimetres, self-centring)
    Walls clear the studs by 1.6 mm; the chamfer catches an offset up to ~3 mm; the seat
    admits a yaw error up to ~11 deg (4-fold symmetric). Pressed with a larger error, the brick
    rests on the stud tops, 4.5 mm proud.
Randomisation
    Base centre x in [0.30, 0.36] m, y in [-0.20, -0.13] m, yaw +-30 deg; loose brick x in
    [0.26, 0.34] m, y in [-0.38, -0.32] m, yaw +-30 deg.
Success
    The loose brick sits flush on the base (bottom within 1 mm of the base's top, tilt < 3
    deg, yaw within 15 deg of a quarter turn, centres within 2.5 mm), at rest, no part of
    either arm touches it or the base, and the base stands (within 10 deg of upright: an upturned assembly
    is no success).
Alignment phase
    The loose brick is off the table within 40 mm (horizontally) and 50 mm (above flush) of
    its seat, or touching the base.
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, lego_base, lego_brick, target (the brick seated on the studs):
    5 slots of 9, 45 numbers.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np
import trimesh

from stair_bench.geometry import axial_radial, body_pose, pose_matrix, tilted_down, yaw_matrix, yaw_quat, z_angle
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task, heading_from_base
from stair_bench.tasks.objects import HOLLOW_PLASTIC, PLASTIC, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

UNIT = 0.0192  # Duplo brick height
HALF = 0.0159  # half of the 2x2 footprint
PITCH = 0.016
STUD_R, STUD_H, CHAMFER = 0.0047, 0.0045, 0.0015
WALL = 0.0016
ROOF = 0.005  # cavity roof height above the brick's bottom
PLATE = (0.048, 0.040, 0.003)  # half sizes of the baseplate
BASE_TOP = 2 * PLATE[2] + UNIT  # base brick's top surface above the table
TALL = 2 * UNIT
BASE_X, BASE_Y = (0.30, 0.36), (-0.20, -0.13)
LOOSE_X, LOOSE_Y = (0.26, 0.34), (-0.38, -0.32)
YAW_RANGE = (-np.pi / 6, np.pi / 6)
FLUSH_TOL, TILT_TOL, CENTRE_TOL = 0.001, np.deg2rad(3.0), 0.0025
# The seat's play in yaw is ~11-13 deg (a seated brick twisted under a press stops there); a brick
# "flush" at a larger yaw can only be one placed with its walls through the studs.
YAW_TOL = np.deg2rad(15.0)
GRASP_HEIGHT = 0.028  # TCP above the loose brick's bottom
REST_SPEED = 0.01
STUD_XY = [(sx * PITCH / 2, sy * PITCH / 2) for sx in (-1, 1) for sy in (-1, 1)]


def _stud_mesh(x: float, y: float, z0: float) -> trimesh.Trimesh:
    """A stud with a chamfered top, as a convex mesh."""
    profile = np.array(
        [[0, 0], [STUD_R, 0], [STUD_R, STUD_H - CHAMFER], [STUD_R - CHAMFER, STUD_H], [0, STUD_H]], float
    )
    mesh = trimesh.creation.revolve(profile, sections=20)
    mesh.apply_translation([x, y, z0])
    return mesh


def _yaw_of(rot: np.ndarray) -> float:
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def _face_grip(brick: np.ndarray) -> Grip:
    """Pinch the brick (at world pose `brick`) by two opposite faces, the gripper tilted along
    the brick axis nearest to the arm's heading, so the fingers close flat with the closing
    axis level."""
    yaw = _yaw_of(brick[:3, :3])
    heading = heading_from_base("right", brick[:2, 3])
    tilt_dir = yaw + np.pi / 2 * np.round((heading - yaw) / (np.pi / 2))
    tcp = np.eye(4)
    tcp[:3, :3] = tilted_down(tilt_dir)
    tcp[:3, 3] = brick[:3, 3] + brick[:3, 2] * GRASP_HEIGHT
    return Grip("right", "lego_brick", np.linalg.inv(brick) @ tcp, width=2 * HALF)


def _quarter_error(a: float, b: float) -> float:
    """Smallest yaw difference [rad] under the bricks' 4-fold symmetry."""
    d = (a - b) % (np.pi / 2)
    return float(min(d, np.pi / 2 - d))


@register
class StackLego(Task):
    name = "stack_lego"
    env_name = "StackLego"
    level = "easy"
    arms = ("right",)
    instruction = "stack the brick on the base brick"
    max_episode_steps = 600
    tolerances: ClassVar[dict[str, float]] = {
        "wall_clearance_mm": (HALF - WALL - PITCH / 2 - STUD_R) * 1000,
        "chamfer_mm": CHAMFER * 1000,
        "yaw_capture_deg": 11.0,
        "flush_tolerance_mm": FLUSH_TOL * 1000,
    }
    constructed_states = ("solved", "on_studs", "beside")
    objects = ("lego_base", "lego_brick")
    target_body = "lego_base"
    key_order = ("grasped", "seated")
    grasp_keys: ClassVar[dict[str, str]] = {"grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        red, grey, blue = (0.85, 0.12, 0.1, 1.0), (0.7, 0.7, 0.72, 1.0), (0.1, 0.35, 0.8, 1.0)
        base = spec.worldbody.add_body(name="lego_base")
        base.add_freejoint(name="lego_base_free")
        part = Part(spec, base, "lego_base", PLASTIC, blue)
        part.box(PLATE, pos=(0, 0, PLATE[2]), rgba=grey)
        part.box((HALF, HALF, UNIT / 2), pos=(0, 0, 2 * PLATE[2] + UNIT / 2))
        for x, y in STUD_XY:
            part.convex(_stud_mesh(x, y, BASE_TOP))
        part.finish()

        brick = spec.worldbody.add_body(name="lego_brick")
        brick.add_freejoint(name="lego_brick_free")
        part = Part(spec, brick, "lego_brick", HOLLOW_PLASTIC, red)
        inner = HALF - WALL
        for sign in (-1, 1):  # four walls around the cavity
            part.box((WALL / 2, HALF, ROOF / 2), pos=(sign * (inner + WALL / 2), 0, ROOF / 2))
            part.box((inner, WALL / 2, ROOF / 2), pos=(0, sign * (inner + WALL / 2), ROOF / 2))
        part.box((HALF, HALF, (TALL - ROOF) / 2), pos=(0, 0, (TALL + ROOF) / 2))
        for x, y in STUD_XY:  # its own studs: visual only
            part.visual(_stud_mesh(x, y, TALL))
        part.finish()

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._base, self._brick = model.body("lego_base").id, model.body("lego_brick").id
        self._contacts = ContactProbe(model, [self._brick])
        self._fingers = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        for name, (xr, yr) in {"lego_base": (BASE_X, BASE_Y), "lego_brick": (LOOSE_X, LOOSE_Y)}.items():
            pos = (rng.uniform(*xr), rng.uniform(*yr), 0.0)
            self.place(data, name, pose_matrix(pos, yaw_quat(rng.uniform(*YAW_RANGE))))

    # --- geometry of the goal -------------------------------------------------------------
    def _seat(self, data: mujoco.MjData) -> np.ndarray:
        """The loose brick's flush pose on the base, at the base's yaw."""
        seat = body_pose(data, self._base)
        seat[:3, 3] += seat[:3, :3] @ np.array([0, 0, BASE_TOP])
        return seat

    def _error(self, data: mujoco.MjData) -> np.ndarray:
        seat = self._seat(data)
        rot_b = data.xmat[self._brick].reshape(3, 3)
        d = seat[:3, :3].T @ (data.xpos[self._brick] - seat[:3, 3])
        yaw = _quarter_error(_yaw_of(seat[:3, :3].T @ rot_b), 0.0)
        tilt = z_angle(data, self._base, self._brick)  # the seat turns with the base
        return np.array([*d, yaw, tilt])

    def _flush(self, data: mujoco.MjData) -> bool:
        height, off_axis = axial_radial(data, self._base, self._brick, BASE_TOP)
        if abs(height) >= FLUSH_TOL or off_axis >= CENTRE_TOL:
            return False  # not at the seat's height or off its centre (dz, dx and dy below)
        dx, dy, dz, yaw, tilt = self._error(data)
        return bool(abs(dz) < FLUSH_TOL and tilt < TILT_TOL and yaw < YAW_TOL and np.hypot(dx, dy) < CENTRE_TOL)

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        touching = self._contacts.touching(data)
        return {"grasped": self._fingers <= touching, "contact": self._base in touching, "seated": self._flush(data)}

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "seated", self._flush(data)
        yield "base_standing", self.standing(data, "lego_base")
        yield "lego_base_free", self.untouched(data, "lego_base")
        yield "released", not (self.arm_bodies & self._contacts.touching(data))
        yield "at_rest", self.speed(data, "lego_brick") < REST_SPEED

    def in_alignment(self, data: mujoco.MjData) -> bool:
        if self._base in self._contacts.touching(data):
            return True
        dx, dy, dz, _, _ = self._error(data)
        return bool(data.xpos[self._brick, 2] > 0.003 and np.hypot(dx, dy) < 0.04 and -0.002 < dz < 0.05)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        dx, dy, dz, yaw, tilt = self._error(data)
        return np.array([dx, dy, dz, max(yaw, tilt)])

    # --- decisive motion and constructed states ---------------------------------------------
    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        return self._seat(data)

    def insertion(self, data: mujoco.MjData) -> Insertion:
        goal = self.target_pose(data)
        return Insertion(
            grip=_face_grip(goal),
            goal=goal,
            approach=np.array([0.0, 0.0, -1.0]),
            start_distance=0.04,
            clearance=HALF - WALL - PITCH / 2 - STUD_R + CHAMFER,
            offset_dir=goal[:3, 0],
            done="seated",
            overshoot=0.002,
            angle_tolerance=np.deg2rad(11.0),
            angle_axis=goal[:3, 2].copy(),
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Pinch the loose brick by two faces, carry it over the base, press it on, let go."""
        brick = body_pose(data, self._brick)
        grip = _face_grip(brick)
        yield from plan.pick(grip, brick @ grip.tcp_in_object)
        yield from plan.insert(data, self.insertion(data), grip, fold=4, speed=0.04, entry=STUD_H)
        yield from plan.release(data, "right", [0.0, 0.0, 0.05])

    def construct(self, data: mujoco.MjData, state: str) -> None:
        seat = self._seat(data)
        if state == "solved":
            self.place(data, "lego_brick", seat)
        elif state == "on_studs":  # rotated 20 deg: rests on the stud tops, not seated
            pose = seat.copy()
            pose[:3, :3] = seat[:3, :3] @ yaw_matrix(np.deg2rad(20))
            pose[:3, 3] += seat[:3, 2] * (STUD_H + 0.0005)
            self.place(data, "lego_brick", pose)
        elif state == "beside":  # on the plate next to the base brick, touching it
            pose = body_pose(data, self._base)
            pose[:3, 3] += pose[:3, :3] @ np.array([0, 2 * HALF + 0.001, 2 * PLATE[2]])
            self.place(data, "lego_brick", pose)
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
