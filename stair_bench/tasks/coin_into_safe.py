"""CoinIntoSafe (paper Sec. 4.1, hard): drop a coin through the slot in the safe's lid.

Task description
    A coin stands upright in a slotted stand; a small steel safe with a coin slot in its lid
    stands beside it. The right arm, pointing straight down, pinches the coin's top edge,
    lifts it out, turns it to the slot's direction, lowers it into the slot until only its
    top is above the lid and lets go: the coin falls into the safe.
Objects
    Coin: 25 mm across, 2.2 mm thick, brass (~9 g). Safe: 100 x 80 x 55 mm, 4 mm steel walls,
    hollow (~1.2 kg); the lid is 3 mm thick with a 28 x 3.2 mm slot (boxes around a real
    opening). Stand: a block with a 4 mm slot, 8.5 mm deep.
Tolerances (hard: about 1 mm, plus orientation)
    Slot width 3.2 mm for a 2.2 mm coin: 0.5 mm each side across the slot, 1.5 mm along it.
    The coin's plane must match the slot's within ~2.3 deg of yaw (full-width chord) and
    ~5 deg of roll at the insertion depth.
Randomisation
    Safe centre x in [0.33, 0.38] m, y in [-0.18, -0.12] m, yaw +-20 deg; stand x in
    [0.26, 0.31] m, y in [-0.37, -0.31] m, yaw +-20 deg. The coin starts in the stand.
Success
    The whole coin is inside the safe (below the lid's underside, within the walls), fallen
    to the lower half of the safe (a dropped coin may roll on its edge for seconds there, and
    the closed safe keeps it, so rest is not asked),
    no part of either arm touches it or the safe, and the safe stands (within 10 deg of upright).
    A coin on the lid or stuck in the slot is not a success.
Alignment phase
    The coin's lowest point is within 20 mm (horizontally) of the slot's centre and less than
    15 mm above the lid, or the coin touches the safe.
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, coin, safe, coin_stand, target (the coin through the slot):
    6 slots of 9, 54 numbers.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np

from stair_bench.geometry import axial_radial, body_pose, frame_pose, pose_matrix, tilted_down, yaw_quat
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task
from stair_bench.tasks.objects import BRASS, METAL, WOOD, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

COIN_R, COIN_HALF = 0.0125, 0.0011
SAFE_HALF = (0.05, 0.04)
SAFE_H, WALL, LID = 0.055, 0.004, 0.003
SLOT_HALF = (0.0016, 0.014)  # half width (across, safe x) and half length (along, safe y)
STAND_SLOT_HALF, STAND_SLOT_BOTTOM = 0.002, 0.002
STAND_TOP = STAND_SLOT_BOTTOM + COIN_R - 0.004  # so the pads clear the stand when gripping
SAFE_X, SAFE_Y = (0.33, 0.38), (-0.18, -0.12)
STAND_X, STAND_Y = (0.26, 0.31), (-0.37, -0.31)
YAW_RANGE = (-np.deg2rad(20), np.deg2rad(20))
GRASP_ABOVE_CENTRE = 0.013  # TCP above the coin's centre: the pads hold its top edge
FIT_TOL = 0.0005  # [m] contacts here settle this far into a surface; deeper is interpenetration
#: The farthest a centre inside the walls can be from the safe's axis [m]
INTERIOR_DIAGONAL = math.hypot(SAFE_HALF[0] - WALL + FIT_TOL, SAFE_HALF[1] - WALL + FIT_TOL)
INSERT_DEPTH = 0.008  # coin's lowest point below the lid top when the arm lets go (pads 4 mm above it)


def _coin_rotation(normal: np.ndarray) -> np.ndarray:
    """Coin frame for a coin standing upright with face normal `normal`: z = normal, x = up."""
    z = normal / math.sqrt(float(normal @ normal))
    return np.array([[0.0, z[1], z[0]], [0.0, -z[0], z[1]], [1.0, 0.0, z[2]]])  # columns x, z cross x, z


@register
class CoinIntoSafe(Task):
    name = "coin_into_safe"
    env_name = "CoinIntoSafe"
    level = "hard"
    arms = ("right",)
    instruction = "put the coin into the safe"
    max_episode_steps = 600
    settle_time = 0.5
    tolerances: ClassVar[dict[str, float]] = {
        "clearance_across_slot_mm": (SLOT_HALF[0] - COIN_HALF) * 1000,
        "clearance_along_slot_mm": (SLOT_HALF[1] - COIN_R) * 1000,
        "yaw_tolerance_deg": 2.3,
        "lid_thickness_mm": LID * 1000,
    }
    constructed_states = ("solved", "on_lid", "beside")
    objects = ("coin", "safe", "coin_stand")
    resting = ("safe",)  # the coin may still roll on its edge inside the closed safe
    target_body = "safe"
    key_order = ("grasped", "entered", "through", "inside")
    grasp_keys: ClassVar[dict[str, str]] = {"grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        coin = spec.worldbody.add_body(name="coin")
        coin.add_freejoint(name="coin_free")
        part = Part(spec, coin, "coin", BRASS, (0.85, 0.68, 0.3, 1.0))
        part.cylinder(COIN_R, COIN_HALF)
        part.finish()

        safe = spec.worldbody.add_body(name="safe")
        safe.add_freejoint(name="safe_free")
        part = Part(spec, safe, "safe", METAL, (0.3, 0.32, 0.35, 1.0))
        hx, hy = SAFE_HALF
        part.box((hx, hy, WALL / 2), pos=(0, 0, WALL / 2))  # floor
        for s in (-1, 1):
            part.box((WALL / 2, hy, SAFE_H / 2), pos=(s * (hx - WALL / 2), 0, SAFE_H / 2))
            part.box((hx - WALL, WALL / 2, SAFE_H / 2), pos=(0, s * (hy - WALL / 2), SAFE_H / 2))
        z_lid = SAFE_H - LID / 2
        sw, sl = SLOT_HALF
        inner_x, inner_y = hx - WALL, hy - WALL
        for s in (-1, 1):  # the lid: four plates around the slot
            part.box(((inner_x - sw) / 2, inner_y, LID / 2), pos=(s * (sw + inner_x) / 2, 0, z_lid))
            part.box((sw, (inner_y - sl) / 2, LID / 2), pos=(0, s * (sl + inner_y) / 2, z_lid))
        part.box((0.004, 0.012, 0.006), pos=(hx + 0.004, 0.015, SAFE_H / 2), collide=False, rgba=(0.7, 0.7, 0.72, 1))
        part.finish()

        stand = spec.worldbody.add_body(name="coin_stand")
        stand.add_freejoint(name="coin_stand_free")
        part = Part(spec, stand, "coin_stand", WOOD, (0.6, 0.45, 0.3, 1.0))
        half_len, half_wid = 0.016, 0.012
        part.box((half_wid, half_len, STAND_SLOT_BOTTOM / 2), pos=(0, 0, STAND_SLOT_BOTTOM / 2))
        h = (STAND_TOP - STAND_SLOT_BOTTOM) / 2
        side = (half_wid - STAND_SLOT_HALF) / 2
        for s in (-1, 1):
            part.box((side, half_len, h), pos=(s * (STAND_SLOT_HALF + side), 0, STAND_SLOT_BOTTOM + h))
        part.finish()

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._coin, self._safe, self._stand = (model.body(n).id for n in ("coin", "safe", "coin_stand"))
        self._contacts = ContactProbe(model, [self._coin])
        self._fingers = set(robot.finger_bodies["right"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        safe = pose_matrix([rng.uniform(*SAFE_X), rng.uniform(*SAFE_Y), 0.0], yaw_quat(rng.uniform(*YAW_RANGE)))
        stand = pose_matrix([rng.uniform(*STAND_X), rng.uniform(*STAND_Y), 0.0], yaw_quat(rng.uniform(*YAW_RANGE)))
        self.place(data, "safe", safe)
        self.place(data, "coin_stand", stand)
        coin = np.eye(4)
        coin[:3, :3] = _coin_rotation(stand[:3, 0])
        coin[:3, 3] = stand[:3, 3] + np.array([0, 0, STAND_SLOT_BOTTOM + COIN_R + 0.0003])
        self.place(data, "coin", coin)

    # --- geometry of the goal -------------------------------------------------------------
    def _slot_frame(self, data: mujoco.MjData) -> np.ndarray:
        """The slot's centre on the lid's top surface, axes of the safe."""
        pose = body_pose(data, self._safe)
        pose[:3, 3] += pose[:3, 2] * SAFE_H
        return pose

    def _coin_in_slot_frame(self, data: mujoco.MjData) -> np.ndarray:
        slot = self._slot_frame(data)
        return slot[:3, :3].T @ (data.xpos[self._coin] - slot[:3, 3])

    def _inside(self, data: mujoco.MjData) -> bool:
        """The whole coin inside the safe's interior: its extent (a disc of COIN_R, 2 COIN_HALF
        thick, at its own tilt) within the walls, above the floor and below the lid's underside,
        to within FIT_TOL. A coin wedged in the slot, or sunk into a wall or the floor, is not."""
        height, off_axis = axial_radial(data, self._safe, self._coin, SAFE_H)
        if height > -LID + FIT_TOL or off_axis > INTERIOR_DIAGONAL:
            return False  # its centre above the lid's underside, or outside the walls: so is part of the disc
        slot = self._slot_frame(data)
        x, y, z = slot[:3, :3].T @ (data.xpos[self._coin] - slot[:3, 3])
        n = slot[:3, :3].T @ data.xmat[self._coin].reshape(3, 3)[:, 2]  # the coin's axis, safe frame
        ext = COIN_R * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0)) + COIN_HALF * np.abs(n)  # half extents
        inner_x, inner_y = SAFE_HALF[0] - WALL, SAFE_HALF[1] - WALL
        return bool(
            abs(x) + ext[0] < inner_x + FIT_TOL
            and abs(y) + ext[1] < inner_y + FIT_TOL
            and z + ext[2] < -LID + FIT_TOL
            and z - ext[2] > -SAFE_H + WALL - FIT_TOL
        )

    def _plane_angle(self, data: mujoco.MjData) -> float:
        """Angle between the coin's plane and the slot's plane (0 = aligned)."""
        normal = data.xmat[self._coin].reshape(3, 3)[:, 2]
        slot_normal = data.xmat[self._safe].reshape(3, 3)[:, 0]
        return float(np.arccos(min(1.0, abs(normal @ slot_normal))))

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        touching = self._contacts.touching(data)
        x, y, z = self._coin_in_slot_frame(data)
        in_slot = abs(x) < SLOT_HALF[0] and abs(y) < SLOT_HALF[1]
        depth = COIN_R - z  # how far the coin's lowest point is below the lid's top
        inside = self._inside(data)
        return {
            "grasped": self._fingers <= touching,
            "contact": self._safe in touching,
            "entered": bool((in_slot and depth > 0.001) or inside),
            # Past the 3 mm lid by 3 mm: only a coin that matches the slot gets this far.
            "through": bool((in_slot and depth > LID + 0.003) or inside),
            "inside": inside,
        }

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        yield "inside", self._inside(data)
        yield "safe_standing", self.standing(data, "safe")
        yield "safe_free", self.untouched(data, "safe")
        yield "released", not (self.arm_bodies & self._contacts.touching(data))
        yield "fallen", self._coin_in_slot_frame(data)[2] < -SAFE_H / 2

    def in_alignment(self, data: mujoco.MjData) -> bool:
        if self._safe in self._contacts.touching(data):
            return True
        x, y, z = self._coin_in_slot_frame(data)
        return bool(np.hypot(x, y) < 0.02 and z - COIN_R < 0.015)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        x, y, z = self._coin_in_slot_frame(data)
        return np.array([x, y, z - COIN_R, self._plane_angle(data)])

    # --- decisive motion and constructed states ---------------------------------------------
    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        slot = self._slot_frame(data)
        goal = np.eye(4)
        goal[:3, :3] = _coin_rotation(slot[:3, 0])
        goal[:3, 3] = slot[:3, 3] + slot[:3, 2] * (COIN_R - INSERT_DEPTH)
        return goal

    def insertion(self, data: mujoco.MjData) -> Insertion:
        slot = self._slot_frame(data)
        goal = self.target_pose(data)
        tcp = np.eye(4)
        # Straight down (pitch 0); the fingers close along the coin's normal.
        normal = slot[:3, 0]
        tcp[:3, :3] = tilted_down(float(np.arctan2(normal[1], normal[0])) - np.pi / 2, pitch=0.0)
        tcp[:3, 3] = goal[:3, 3] + np.array([0, 0, GRASP_ABOVE_CENTRE])
        return Insertion(
            grip=Grip("right", "coin", np.linalg.inv(goal) @ tcp, width=2 * COIN_HALF),
            goal=goal,
            approach=np.array([0.0, 0.0, -1.0]),
            start_distance=0.02,
            clearance=SLOT_HALF[0] - COIN_HALF,
            offset_dir=slot[:3, 0],
            done="through",
            overshoot=0.002,
            angle_tolerance=np.deg2rad(2.3),
            angle_axis=slot[:3, 2].copy(),
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Pinch the coin's top edge straight down, lift it out of the stand, turn it to the
        slot, lower it in past the lid and let go."""
        coin = body_pose(data, self._coin)
        normal = coin[:3, 2]
        down = tilted_down(float(np.arctan2(normal[1], normal[0])) - np.pi / 2, pitch=0.0)
        tcp = frame_pose(down, coin[:3, 3] + np.array([0, 0, GRASP_ABOVE_CENTRE]))
        grip = Grip("right", "coin", np.linalg.inv(coin) @ tcp, width=2 * COIN_HALF)
        # Straight down, the PiPER reaches only ~0.1 m up: carry just over the safe's lid.
        yield from plan.pick(grip, tcp, lift=0.07)
        ins = self.insertion(data)
        yield from plan.insert(data, ins, grip, fold=0, above=0.005, speed=0.025, entry=INSERT_DEPTH, settle=0.3)
        yield from plan.release(data, "right", [0.0, 0.0, 0.02])

    def construct(self, data: mujoco.MjData, state: str) -> None:
        slot = self._slot_frame(data)
        flat = slot.copy()
        if state == "solved":  # lying on the safe's floor
            flat[:3, 3] = slot[:3, 3] - slot[:3, 2] * (SAFE_H - WALL - COIN_HALF - 0.0003)
        elif state == "on_lid":  # lying flat across the slot, on top of the lid
            flat[:3, 3] = slot[:3, 3] + slot[:3, 2] * (COIN_HALF + 0.0003)
        elif state == "beside":  # lying on the table against the safe's side
            flat[:3, 3] = body_pose(data, self._safe)[:3, 3] + slot[:3, 0] * (SAFE_HALF[0] + COIN_R + 0.002)
            flat[2, 3] = COIN_HALF + 0.0003
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
        self.place(data, "coin", flat)
