"""OpenLock (paper Sec. 4.1, hard, two arms): unlock a padlock with its key.

Task description
    A padlock stands on the table between the arms, its key upright in a stand in front of
    the right arm. The left arm grips the lock's body and holds it still; the right arm,
    pointing straight down, picks the key by its bow, threads the blade into the keyhole on
    the lock's top, pushes it home and turns it a quarter turn: the shackle springs open.
The mechanism (joints and contacts, no flags)
    * Key cylinder: a hinge (0..90 deg, weak return spring) with a keyway 3.2 x 8.2 mm.
    * Pin: slides in the cylinder under a spring; a tab on it sits beside a stop on the lock
      body, so the cylinder cannot turn until the key's tip pushes the pin >= 2.5 mm down
      (a fully inserted 27 mm blade pushes it 4 mm).
    * Shackle: a spring-loaded slide; a cam on the cylinder sits over the shackle's foot and
      holds it down until the cylinder has turned out of the way (~48 deg, measured).
    The lock's outer shell and its mechanism live in separate collision groups, so the key
    meets only the keyhole plate, keyway and pin, while the fingers meet the shell.
Objects
    Lock body 50 x 36 x 43 mm, steel (~0.4 kg); key: plastic head 20 x 24 x 6 mm, brass blade 7 x 2 x 27 mm
    (~9 g); key stand: a block with a 4 x 10 mm slot, 15 mm deep.
Tolerances (hard: ~0.5 mm, plus orientation)
    Keyhole 3 x 9 mm for a 2 x 7 mm blade: 0.5 mm clearance each side across the blade, 1 mm
    along it; the blade's yaw must be
    within ~7 deg of the keyhole's to enter. Then a 90 deg turn about the keyhole's axis.
Randomisation
    Lock x in [0.26, 0.30] m, y in [-0.10, -0.04] m, yaw +-15 deg; key stand x in [0.26, 0.31]
    m, y in [-0.37, -0.31] m, yaw +-20 deg. The key settles in its stand during reset.
Success
    The shackle has risen >= 8 mm out of the body with the key in the lock (the blade's tip
    within 3 mm of the keyway's axis and >= 10 mm below the plate), the cylinder turned off
    its rest (>= 5 deg: ~48 deg as the shackle comes out, ~10 deg once the key is let go),
    and, latched over the episode, no mechanism joint ever beyond its range (at the control
    rate) and the pin held past its unlock depth whenever the tab was under its stop (checked
    at every physics substep while the key is in the lock: a sudden turn can slip the tab of a
    short key's pin under the stop in a few milliseconds). As on every task: the state is
    sound and the lock rests over the table.
    Without the key the shackle can only rise when a blow drives a contact through (MuJoCo's
    limits and contacts are soft): random arms that smash the lock did so on 7 of 20 seeds,
    with the pin, cylinder or shackle far outside their ranges.
Alignment phase
    The blade's tip is within 20 mm (horizontally) of the keyhole and less than 20 mm above
    it, or the key is inside the lock (touching its mechanism).
State observation (obs_mode="state"; each slot a position and a 6-D rotation, env.py)
    left_tcp, right_tcp, lock, key, key_stand, target (the key fully in the keyway),
    scalars (pin depth [m], cylinder turn [rad], shackle rise [m]): 7 slots of 9, 63 numbers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import ClassVar

import mujoco
import numpy as np

from stair_bench.geometry import body_pose, frame_pose, pose_matrix, tilted_down, yaw_matrix, yaw_quat
from stair_bench.tasks import plan
from stair_bench.tasks.base import ContactProbe, Task, heading_from_base
from stair_bench.tasks.objects import BRASS, METAL, PLASTIC, WOOD, Material, Part
from stair_bench.tasks.plan import Grip, Insertion, Segment
from stair_bench.tasks.registry import register

# Collision groups: (contype, conaffinity). MuJoCo collides a, b if a.type & b.aff or b.type & a.aff.
# Everything else in the scene (arms, table, shell, shackle) is (1, 1).
KEY = (3, 11)  # meets everything
FACE = (2, 2)  # the cylinder's face around the keyhole: meets the key, not the shell it turns in
MECHANISM = (8, 10)  # keyway, pin, stop, cam, shackle foot: meet the key and each other only
FACE_HALF = 0.0065  # the cylinder's square face, in a square opening of the shell's top

BODY_HALF = (0.025, 0.018)
BODY_TOP = 0.043
KEYHOLE_X = 0.013  # keyhole centre in the lock frame
HOLE_HALF = (0.0015, 0.0045)  # keyhole opening: x across the blade (0.5 mm clearance), y along it (1 mm)
KEYWAY_HALF = (0.0016, 0.0046)
KEYWAY_Z = (0.020, 0.0395)
BLADE_HALF = (0.001, 0.0035)
BLADE_LEN = 0.027
BOW = (0.003, 0.010, 0.012)  # half sizes: thickness, width, height (a plastic-covered head)
PIN_TOP = 0.020
UNLOCK_DEPTH = 0.0025
SHACKLE_OPEN = 0.008
FOOT_HALF_Y = 0.005  # the shackle's foot, across the cam's path: wide enough that the cam frees it at ~45 deg
# The cylinder off its rest (0; the pin blocks it there, flailing moved it < 0.3 deg): only a key
# that holds the pin down turns it. It frees the shackle at ~48 deg; let go, it springs back
# until the cam rests on the risen foot, ~10 deg.
CYLINDER_TURNED = np.deg2rad(5)
KEY_IN_RADIUS, KEY_IN_DEPTH = 0.003, 0.010  # the blade's tip: off the keyway's axis, below the plate
# Stiff joint limits (MuJoCo's default 0.02 s lets a 10 g shackle on its spring sink 2 mm past its stop)
MECHANISM_LIMIT = [0.004, 1.0]
# name: (low, high, slack): each mechanism joint's range and how far past it counts as forced
#: [rad] the cylinder turns the pin's tab (10.25 mm out, 2 mm wide) under its stop (1.5-3.5 mm
#: aside) between about 3 and 27 deg; the inner part of that span, where the pin must be down
TAB_UNDER_STOP = (np.deg2rad(4.0), np.deg2rad(24.0))
PIN_SLACK = 0.0003  # [m] the pin may ride this much above its unlock depth on the tab's corner
MECHANISM_RANGES = {"pin": (0.0, 0.005, 0.0005), "cylinder": (0.0, np.pi / 2, 0.05), "shackle": (0.0, 0.012, 0.0005)}
LOCK_X, LOCK_Y = (0.26, 0.30), (-0.10, -0.04)
STAND_X, STAND_Y = (0.26, 0.31), (-0.37, -0.31)
STAND_FLOOR, STAND_TOP = 0.003, 0.018
KEY_GRASP = 0.018  # TCP above the bow's bottom edge
LOCK_GRASP = (-0.012, 0.028)  # left TCP (x, z) in the lock frame: the body's left half


#: Blade, keyway and pin: brass on brass in a graphite-lubricated lock.
LOCK_BRASS = Material(density=BRASS.density, friction=(0.25, 0.005, 0.0001))


def _set_groups(geoms, group) -> None:
    for g in geoms:
        g.contype, g.conaffinity = group


@register
class OpenLock(Task):
    name = "open_lock"
    env_name = "OpenLock"
    level = "hard"
    arms = ("left", "right")
    instruction = "open the lock with the key"
    max_episode_steps = 900
    settle_time = 0.6
    tolerances: ClassVar[dict[str, float]] = {
        "keyhole_clearance_mm": (HOLE_HALF[0] - BLADE_HALF[0]) * 1000,
        "yaw_tolerance_deg": 7.0,
        "unlock_depth_mm": UNLOCK_DEPTH * 1000,
        "turn_deg": 90.0,
    }
    constructed_states = ("solved", "key_in_not_turned", "key_on_lock")
    objects = ("lock", "key", "key_stand")
    resting = ("lock",)  # the key turns in it; its stand is not part of the goal
    target_body = "lock"
    # `turned` (80 degrees) is left out: the cam frees the shackle, and the episode ends, before it
    key_order = ("lock_held", "key_grasped", "contact", "inserted", "open")
    grasp_keys: ClassVar[dict[str, str]] = {"lock_held": "left", "key_grasped": "right"}

    def build(self, spec: mujoco.MjSpec) -> None:
        self._build_lock(spec)
        key = spec.worldbody.add_body(name="key")
        key.add_freejoint(name="key_free")
        part = Part(spec, key, "key", LOCK_BRASS, (0.8, 0.65, 0.25, 1.0))
        blade = part.box((BLADE_HALF[0], BLADE_HALF[1], BLADE_LEN / 2), pos=(0, 0, -BLADE_LEN / 2))
        part.finish()
        head = Part(spec, key, "key_head", PLASTIC, (0.15, 0.15, 0.18, 1.0))
        bow = head.box(BOW, pos=(0, 0, BOW[2]))
        head.finish()
        _set_groups([blade, bow], KEY)

        stand = spec.worldbody.add_body(name="key_stand")
        stand.add_freejoint(name="key_stand_free")
        part = Part(spec, stand, "key_stand", WOOD, (0.6, 0.45, 0.3, 1.0))
        part.box((0.012, 0.014, STAND_FLOOR / 2), pos=(0, 0, STAND_FLOOR / 2))
        h = (STAND_TOP - STAND_FLOOR) / 2
        for s in (-1, 1):  # slot 4 mm (x) by 10 mm (y)
            part.box((0.005, 0.014, h), pos=(s * 0.007, 0, STAND_FLOOR + h))
            part.box((0.002, 0.002, h), pos=(0, s * 0.007, STAND_FLOOR + h))
        part.finish()

    def _build_lock(self, spec: mujoco.MjSpec) -> None:
        steel = (0.62, 0.62, 0.65, 1.0)
        lock = spec.worldbody.add_body(name="lock")
        lock.add_freejoint(name="lock_free")
        shell = Part(spec, lock, "lock", METAL, (0.75, 0.6, 0.2, 1.0))
        hx, hy = BODY_HALF
        shell.box((hx, hy, 0.0075), pos=(0, 0, 0.0075))
        for s in (-1, 1):  # hollow middle: the mechanism's room
            shell.box((0.003, hy, 0.0125), pos=(s * (hx - 0.003), 0, 0.0275))
            shell.box((hx - 0.006, 0.003, 0.0125), pos=(0, s * (hy - 0.003), 0.0275))
        # The top, around a square opening for the cylinder's face.
        z, t = BODY_TOP - 0.0015, 0.0015
        x0, x1 = KEYHOLE_X - FACE_HALF, KEYHOLE_X + FACE_HALF
        shell.box(((x0 + hx) / 2, hy, t), pos=((x0 - hx) / 2, 0, z))
        shell.box(((hx - x1) / 2, hy, t), pos=((x1 + hx) / 2, 0, z))
        for s in (-1, 1):
            shell.box((FACE_HALF, (hy - FACE_HALF) / 2, t), pos=(KEYHOLE_X, s * (hy + FACE_HALF) / 2, z))
        # The pin's stop (mechanism): beside the tab, on the side the cylinder turns to.
        stop = shell.box((0.00175, 0.001, 0.0015), pos=(KEYHOLE_X + 0.01025, 0.0025, 0.018), visual=False)
        _set_groups([stop], MECHANISM)
        shell.finish()

        cyl = lock.add_body(name="lock_cylinder", pos=[KEYHOLE_X, 0, 0])
        cyl.add_joint(
            name="lock_cylinder",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=[0, np.pi / 2],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            stiffness=0.003,
            springref=0.0,
            damping=0.0005,
            frictionloss=0.0005,
            armature=1e-5,
            solref_limit=MECHANISM_LIMIT,
        )
        dark = (0.08, 0.08, 0.08, 1.0)
        part = Part(spec, cyl, "lock_cylinder", LOCK_BRASS, steel)
        kx, ky = KEYWAY_HALF
        zc, zh = (KEYWAY_Z[0] + KEYWAY_Z[1]) / 2, (KEYWAY_Z[1] - KEYWAY_Z[0]) / 2
        geoms = []
        for s in (-1, 1):
            # Keyway walls: a 10 mm square around the keyway (its corners clear the pin's stop).
            geoms.append(part.box(((0.005 - kx) / 2, 0.005, zh), pos=(s * (0.005 + kx) / 2, 0, zc), visual=False))
            geoms.append(part.box((kx, (0.005 - ky) / 2, zh), pos=(0, s * (0.005 + ky) / 2, zc), visual=False))
        geoms.append(part.box((0.0025, 0.0015, 0.0015), pos=(-0.008, 0, 0.030), visual=False))  # the cam
        _set_groups(geoms, MECHANISM)
        # The face: a square plug with the keyhole, turning with the cylinder.
        face, z = [], BODY_TOP - 0.0015
        hx_, hy_ = HOLE_HALF
        f = FACE_HALF - 0.0002
        for s in (-1, 1):
            face.append(part.box(((f - hx_) / 2, f, 0.0015), pos=(s * (f + hx_) / 2, 0, z)))
            face.append(part.box((hx_, (f - hy_) / 2, 0.0015), pos=(0, s * (f + hy_) / 2, z)))
        _set_groups(face, FACE)
        part.box((hx_, hy_, 0.0002), pos=(0, 0, BODY_TOP - 0.0025), rgba=dark, collide=False)  # dark keyhole
        part.finish()

        pin = cyl.add_body(name="lock_pin")
        pin.add_joint(
            name="lock_pin",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 0, -1],
            range=[0, 0.005],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            # Weak enough that a released key's own weight (~0.09 N) keeps the pin down.
            stiffness=10.0,
            springref=-0.001,
            damping=0.05,
            solref_limit=MECHANISM_LIMIT,
        )
        part = Part(spec, pin, "lock_pin", LOCK_BRASS, steel)
        geoms = [
            part.box((0.0013, 0.0038, 0.002), pos=(0, 0, PIN_TOP - 0.002), visual=False),
            part.box((0.00175, 0.001, 0.0015), pos=(0.01025, 0, 0.0175), visual=False),  # the tab
        ]
        _set_groups(geoms, MECHANISM)
        part.finish()

        shackle = lock.add_body(name="lock_shackle")
        shackle.add_joint(
            name="lock_shackle",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 0, 1],
            range=[0, 0.012],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            stiffness=30.0,
            springref=0.02,
            damping=0.2,
            solref_limit=MECHANISM_LIMIT,
        )
        part = Part(spec, shackle, "lock_shackle", METAL, steel)
        for x in (-0.018, -0.002):
            part.cylinder(0.003, 0.0125, pos=(x, 0, BODY_TOP + 0.0125))
        part.box((0.011, 0.003, 0.003), pos=(-0.010, 0, BODY_TOP + 0.028))
        foot = part.box((0.00325, FOOT_HALF_Y, 0.0015), pos=(0.00125, 0, 0.0265), visual=False)
        _set_groups([foot], MECHANISM)
        part.finish()

    def bind(self, model, robot) -> None:
        super().bind(model, robot)
        self._lock, self._key, self._stand = (model.body(n).id for n in ("lock", "key", "key_stand"))
        self._joint = {
            n: int(model.jnt_qposadr[model.joint(n).id]) for n in ("lock_cylinder", "lock_pin", "lock_shackle")
        }
        self._mech_names = tuple(n.removeprefix("lock_") for n in self._joint)
        self._mech_adr = np.array(list(self._joint.values()))
        mech = [model.body(n).id for n in ("lock_cylinder", "lock_pin")]
        self._mechanism = set(mech)
        self._key_contacts = ContactProbe(model, [self._key])
        self._lock_contacts = ContactProbe(model, [self._lock])
        self._right = set(robot.finger_bodies["right"])
        self._left = set(robot.finger_bodies["left"])

    def initialize_episode(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        lock = pose_matrix(
            [rng.uniform(*LOCK_X), rng.uniform(*LOCK_Y), 0.0], yaw_quat(rng.uniform(-np.pi / 12, np.pi / 12))
        )
        stand = pose_matrix(
            [rng.uniform(*STAND_X), rng.uniform(*STAND_Y), 0.0], yaw_quat(rng.uniform(-np.pi / 9, np.pi / 9))
        )
        self.place(data, "lock", lock)
        self.place(data, "key_stand", stand)
        key = stand.copy()
        key[:3, 3] += [0, 0, STAND_FLOOR + BLADE_LEN + 0.0003]
        self.place(data, "key", key)
        for j in self._joint.values():
            data.qpos[j] = 0.0

    # --- mechanism state ------------------------------------------------------------------
    def _keyhole(self, data: mujoco.MjData) -> np.ndarray:
        pose = body_pose(data, self._lock)
        pose[:3, 3] += pose[:3, :3] @ np.array([KEYHOLE_X, 0, BODY_TOP])
        return pose

    def _tip_error(self, data: mujoco.MjData) -> np.ndarray:
        hole = self._keyhole(data)
        rot_k = data.xmat[self._key].reshape(3, 3)
        tip = data.xpos[self._key] - rot_k[:, 2] * BLADE_LEN
        return hole[:3, :3].T @ (tip - hole[:3, 3])

    def _key_angle(self, data: mujoco.MjData) -> float:
        """Angle between the key's frame and the keyhole's at the current cylinder turn."""
        hole = self._keyhole(data)[:3, :3]
        turn = data.qpos[self._joint["lock_cylinder"]]
        c, s = np.cos(turn), np.sin(turn)
        target = hole @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        rel = target.T @ data.xmat[self._key].reshape(3, 3)
        ang = float(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
        return min(ang, abs(np.pi - ang))  # the blade is symmetric under a half turn

    scalar_names = ("pin_depth", "cylinder_turn", "shackle_rise")

    def state_scalars(self, data: mujoco.MjData) -> tuple[float, ...]:
        m = self.mechanism(data)
        return (m["pin"], m["cylinder"], m["shackle"])

    def mechanism(self, data: mujoco.MjData) -> dict[str, float]:
        """Pin depression [m], cylinder turn [rad] and shackle rise [m]."""
        return dict(zip(self._mech_names, data.qpos[self._mech_adr].tolist(), strict=True))

    # --- state queries --------------------------------------------------------------------
    def key_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        m = self.mechanism(data)
        key_touch = self._key_contacts.touching(data)
        return {
            "key_grasped": self._right <= key_touch,
            "lock_held": self._left <= self._lock_contacts.touching(data),
            "contact": bool(key_touch & (self._mechanism | {self._lock})),
            "inserted": m["pin"] >= UNLOCK_DEPTH,
            "turned": m["cylinder"] >= np.deg2rad(80),
            "open": m["shackle"] >= SHACKLE_OPEN,
        }

    def key_in(self, data: mujoco.MjData) -> bool:
        """The key's blade is down the keyway (its tip on the keyway's axis, >= 10 mm deep).
        The hand that lets go of a turned key lifts it a few millimetres as the fingers open,
        while the shackle springs: the blade is still well inside."""
        d = self._tip_error(data)
        return bool(np.hypot(d[0], d[1]) <= KEY_IN_RADIUS and d[2] <= -KEY_IN_DEPTH)

    def forced(self, data: mujoco.MjData) -> bool:
        """A mechanism joint is beyond its range: a blow pushed a contact through (the lock was
        smashed, not opened). MuJoCo's limits are soft, so a hard enough hit violates them."""
        m = self.mechanism(data)
        return any(not lo - slack <= m[name] <= hi + slack for name, (lo, hi, slack) in MECHANISM_RANGES.items())

    def goal_tests(self, data: mujoco.MjData) -> Iterator[tuple[str, bool]]:
        m = self.mechanism(data)
        yield "shackle_open", m["shackle"] >= SHACKLE_OPEN
        yield "key_in", self.key_in(data)
        yield "cylinder_turned", m["cylinder"] >= CYLINDER_TURNED

    def latched_conditions(self, data: mujoco.MjData) -> dict[str, bool]:
        """No mechanism joint beyond its range at any step (a blow that drove one through and
        let it spring back still smashed the lock), and the pin held past its unlock depth
        whenever the tab was under its stop (`pin_held`)."""
        return {"never_forced": not self.forced(data), "pin_held": self._pin_held(data)}

    def _pin_held(self, data: mujoco.MjData) -> bool:
        """While the cylinder turns the tab under its stop (TAB_UNDER_STOP), the key's tip holds
        the pin down past the unlock depth: a sudden turn that kicks a short key's pin down for
        a few milliseconds and slips the tab under does not open the lock."""
        turn, pin = data.qpos[self._joint["lock_cylinder"]], data.qpos[self._joint["lock_pin"]]
        return not (TAB_UNDER_STOP[0] < turn < TAB_UNDER_STOP[1] and pin < UNLOCK_DEPTH - PIN_SLACK)

    def watches(self, data: mujoco.MjData) -> bool:
        """Every substep while the key is in the keyway or the cylinder off its rest: a turn
        through the stop can take less than a control step."""
        return bool(
            data.qpos[self._joint["lock_cylinder"]] > 0.01 or self._key_contacts.touching(data) & self._mechanism
        )

    def watch(self, data: mujoco.MjData) -> None:
        """The pin at every substep (the range check stays at the control rate: a cylinder
        driven hard into its end stop overshoots it for a few milliseconds, a smash does not
        need a substep to show)."""
        self.latch("pin_held", self._pin_held(data))

    def in_alignment(self, data: mujoco.MjData) -> bool:
        if self._key_contacts.touching(data) & (self._mechanism | {self._lock}):
            return True
        d = self._tip_error(data)
        return bool(np.hypot(d[0], d[1]) < 0.02 and d[2] < 0.02)

    def pose_error(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([*self._tip_error(data), self._key_angle(data)])

    # --- decisive motion and constructed states ---------------------------------------------
    def lock_grip(self, data: mujoco.MjData) -> Grip:
        """The left arm holds the lock's body across its width (y), on the shackle's side."""
        lock = body_pose(data, self._lock)
        tcp = np.eye(4)
        pos = lock[:3, :3] @ np.array([LOCK_GRASP[0], 0, LOCK_GRASP[1]]) + lock[:3, 3]
        heading = heading_from_base("left", pos[:2])
        lock_yaw = float(np.arctan2(lock[1, 0], lock[0, 0]))
        # Close across the body (its y axis): tilt along the lock's x axis nearest the heading.
        tilt = lock_yaw + np.pi * np.round((heading - lock_yaw) / np.pi)
        tcp[:3, :3] = tilted_down(tilt)
        tcp[:3, 3] = pos
        return Grip("left", "lock", np.linalg.inv(lock) @ tcp, width=2 * BODY_HALF[1])

    def target_pose(self, data: mujoco.MjData) -> np.ndarray:
        """The insertion goal alone (what the state observation carries every step), without
        building the whole `insertion`."""
        goal = self._keyhole(data)
        goal[:3, 3] += goal[:3, 2] * 0.0002  # the bow's bottom on the keyhole plate
        return goal

    def insertion(self, data: mujoco.MjData) -> Insertion:
        hole = self._keyhole(data)
        goal = self.target_pose(data)
        tcp = np.eye(4)
        # Straight down; the fingers close on the bow's faces (the key's x axis).
        across = hole[:3, 0]
        tcp[:3, :3] = tilted_down(float(np.arctan2(across[1], across[0])) - np.pi / 2, pitch=0.0)
        tcp[:3, 3] = goal[:3, 3] + hole[:3, 2] * KEY_GRASP
        return Insertion(
            grip=Grip("right", "key", np.linalg.inv(goal) @ tcp, width=2 * BOW[0]),
            goal=goal,
            approach=-hole[:3, 2],
            start_distance=BLADE_LEN + 0.02,
            clearance=HOLE_HALF[0] - BLADE_HALF[0],
            offset_dir=hole[:3, 0],
            done="inserted",
            overshoot=0.002,
            angle_tolerance=np.deg2rad(7.0),
            angle_axis=hole[:3, 2].copy(),
            support=self.lock_grip(data),
            support_pose=body_pose(data, self._lock),
        )

    def plan(self, data: mujoco.MjData) -> Iterator[Segment]:
        """Left: grip the lock's body and hold it. Right: pick the key by its bow straight
        down, thread the blade into the keyhole, push it home, turn it a quarter turn, let go."""
        support = self.lock_grip(data)
        yield from plan.grasp(support, body_pose(data, self._lock) @ support.tcp_in_object)
        key = body_pose(data, self._key)
        across = key[:3, 0]
        down = tilted_down(float(np.arctan2(across[1], across[0])) - np.pi / 2, pitch=0.0)
        tcp = frame_pose(down, key[:3, 3] + key[:3, 2] * KEY_GRASP)
        grip = Grip("right", "key", np.linalg.inv(key) @ tcp, width=2 * BOW[0])
        # Straight down the PiPER reaches only ~0.1 m up: lift just clear of the lock's top.
        yield from plan.pick(grip, tcp, lift=0.062)
        ins = self.insertion(data)
        achieved = plan.held_tcp(data, grip)
        goal = plan.about_axis(ins.goal, achieved, ins.grip.tcp_in_object, fold=2)
        yield from plan.insert(data, ins, grip, goal=goal, above=0.0, speed=0.05, entry=BLADE_LEN, settle=0.3)
        turned = goal.copy()
        turned[:3, :3] = goal[:3, :3] @ yaw_matrix(np.pi / 2)
        turned[:3, 3] += goal[:3, 2] * -ins.overshoot
        held = dataclasses.replace(grip, tcp_in_object=achieved)
        yield Segment("turn", "alignment", {"right": turned @ achieved}, speed=0.25, track=held)
        # Let go and lift the hand: its fingers stand over the shackle's path.
        yield from plan.release(data, "right", [0.0, 0.0, 0.03])

    def construct(self, data: mujoco.MjData, state: str) -> None:
        hole = self._keyhole(data)
        inserted = hole.copy()
        inserted[:3, 3] += hole[:3, 2] * 0.0002
        depth = BLADE_LEN - (BODY_TOP - PIN_TOP) - 0.0002
        if state == "solved":  # key home and turned, shackle sprung open
            turn = np.pi / 2
            inserted[:3, :3] = hole[:3, :3] @ np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1]])
            self.place(data, "key", inserted)
            data.qpos[self._joint["lock_cylinder"]] = turn
            data.qpos[self._joint["lock_pin"]] = depth
            data.qpos[self._joint["lock_shackle"]] = 0.012
        elif state == "key_in_not_turned":
            self.place(data, "key", inserted)
            data.qpos[self._joint["lock_pin"]] = depth
        elif state == "key_on_lock":  # lying on the lock's top
            pose = hole.copy()
            pose[:3, :3] = hole[:3, :3] @ np.array([[0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]])  # thin axis up
            pose[:3, 3] += hole[:3, 2] * (BOW[0] + 0.0003) - hole[:3, 1] * 0.01
            self.place(data, "key", pose)
        else:
            raise ValueError(f"unknown state {state!r}; {self.name} builds {self.constructed_states}")
