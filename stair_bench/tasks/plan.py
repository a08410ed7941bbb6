"""The plan vocabulary of the tasks: grips, insertions and segments of per-arm TCP waypoints and gripper commands.

A task's `plan(data)` is a generator of `Segment`s. It is resumed only after the previous
segment has been executed, so every target is computed from the object poses of that moment
(closed loop, as a teleoperator watching the scene would). The building blocks below (reach
and grasp, carry, insert, release) are the shared vocabulary the six task plans are written
in; a style (`styles.py`) rewrites the alignment segments of any plan (and may end the carry
to them off target).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from stair_bench.geometry import body_pose
from stair_bench.robot import CONTROL_HZ

HZ = CONTROL_HZ
Phase = Literal["transport", "alignment"]
OPEN = 0.035  # gripper command: one finger's travel [m], fully open
CLOSED = 0.0  # closed: the servo squeezes with its force limit
TRANSPORT_SPEED = 0.15  # [m/s] mean TCP speed of free motion
ALIGN_SPEED = 0.03  # [m/s] of the final approach and insertion (fluent)
ROT_LEVER = 0.1  # [m] a radian of TCP rotation counts as this much travel when timing moves
GRASP_PAUSE = 0.35  # [s] for the fingers to close (~0.25 s) and the squeeze to build
RELEASE_PAUSE = 0.3  # [s] for the fingers to open
ENTRY_MARGIN = 0.004  # [m] a fluent approach stops this far before first contact
PRESS_SHORT = 0.001  # [m] an insertion this far short of its goal is pushed on...
PRESS_TRIES = 2  # ...at most this many more times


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
class Segment:
    """One straight TCP move (per arm), then an optional pause.

    `phase` is the plan's intent, which styles act on; the phase label recorded with a frame
    is measured by the task's alignment test, not taken from here.
    """

    name: str
    phase: Phase
    targets: dict[str, np.ndarray]  # side -> (4, 4) TCP world pose at the end of the move
    speed: float = TRANSPORT_SPEED  # [m/s] mean TCP speed; rotation counts ROT_LEVER m/rad
    gripper: dict[str, float] = dataclasses.field(default_factory=dict)  # side -> command at the start
    pause: float = 0.0  # [s] held after the move
    track: Grip | None = None  # correct the arm on this held object's pose, not its TCP's
    axis: np.ndarray | None = None  # approach axis of a push (see TcpServo.track)
    smooth: bool = True  # ease in and out (free motion); False: constant speed (pushes)
    insertion: Insertion | None = None  # the insertion an alignment segment (or the carry to it) serves, for styles
    origin: np.ndarray | None = None  # (4, 4) where a push starts, for styles that split it
    #: side -> where the nominal plan's move goes, for arms whose styled move deviates from it
    #: on purpose (an offset carry): what a corrective controller would command instead
    nominal: dict[str, np.ndarray] | None = None
    #: Fitts timing (a [s], b [s/bit], W [m]): the move lasts a + b log2(D / W + 1) for its travel
    #: D (MacKenzie's form), with a minimum-jerk profile, instead of running at `speed`
    fitts: tuple[float, float, float] | None = None


def travel(start: dict[str, np.ndarray], targets: dict[str, np.ndarray]) -> float:
    """Longest TCP travel [m] of a move, counting rotation at ROT_LEVER m per rad."""
    longest = 0.0
    for side, goal in targets.items():
        a = start[side]
        angle = Rotation.from_matrix(goal[:3, :3] @ a[:3, :3].T).magnitude()
        longest = max(longest, float(np.linalg.norm(goal[:3, 3] - a[:3, 3])) + ROT_LEVER * angle)
    return longest


def shifted(pose: np.ndarray, delta) -> np.ndarray:
    """`pose` moved by a world displacement."""
    out = pose.copy()
    out[:3, 3] += delta
    return out


def held_tcp(data, grip: Grip) -> np.ndarray:
    """The TCP's pose in the held object's frame as it is now (the grasp actually achieved)."""
    return np.linalg.inv(body_pose(data, data.model.body(grip.body).id)) @ tcp_pose(data, grip.side)


def tcp_pose(data, side: str) -> np.ndarray:
    site = data.site(f"{side}/tcp")
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = site.xmat.reshape(3, 3), site.xpos
    return t


def about_axis(goal: np.ndarray, achieved: np.ndarray, nominal: np.ndarray, fold: int) -> np.ndarray:
    """Goal pose of a held object that is symmetric about its z axis (`fold`-fold; 0: round),
    turned about that axis so the TCP pose it implies is closest to the nominal grip's.
    `achieved` and `nominal` are TCP-in-object transforms."""
    d = nominal[:3, :3] @ achieved[:3, :3].T
    yaw = float(np.arctan2(d[1, 0] - d[0, 1], d[0, 0] + d[1, 1]))
    if fold:
        step = 2 * np.pi / fold
        yaw = step * np.round(yaw / step)
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.eye(4)
    turn[:2, :2] = [[c, -s], [s, c]]
    return goal @ turn


def grasp(grip: Grip, tcp: np.ndarray, above: float = 0.06) -> Iterator[Segment]:
    """Reach over a grasp pose, descend onto it and close the fingers (all transport)."""
    side = grip.side
    yield Segment("reach", "transport", {side: shifted(tcp, [0, 0, above + 0.04])}, gripper={side: OPEN})
    yield Segment("descend", "transport", {side: shifted(tcp, [0, 0, 0.025])})
    yield Segment("close in", "transport", {side: tcp}, speed=0.05)
    yield Segment("grasp", "transport", {side: tcp}, gripper={side: CLOSED}, pause=GRASP_PAUSE)


def pick(grip: Grip, tcp: np.ndarray, lift: float = 0.08, above: float = 0.06) -> Iterator[Segment]:
    """`grasp`, then lift straight up by `lift` [m]."""
    yield from grasp(grip, tcp, above)
    yield Segment("lift", "transport", {grip.side: shifted(tcp, [0, 0, lift])}, speed=0.10)


def insert(
    data,
    ins: Insertion,
    grip: Grip,
    fold: int | None = None,
    goal: np.ndarray | Callable[[], np.ndarray] | None = None,
    above: float = 0.03,
    speed: float = ALIGN_SPEED,
    entry: float | None = None,
    settle: float = 0.0,
) -> Iterator[Segment]:
    """Carry the held object over its goal, then the alignment: the final approach along
    `ins.approach` to the goal plus overshoot, tracking the object.

    `grip` is the grasp the plan made; the grasp actually achieved is measured now. `goal` is
    the held object's goal pose (default `ins.goal`), or a function that returns it from the
    scene as it is (a target that another arm holds moves): it is read again before every
    alignment segment. For an object symmetric about its axis (`fold`-fold, 0: round) the goal
    is turned about that axis to the yaw nearest the nominal grip (`about_axis`). The carry ends `above` [m] over the
    start of the approach. `speed` is the push's (a fluent expert's: tight fits need slower).
    `entry` [m] is how far from the goal the object first meets the target: the approach may
    come that close (plus a margin) before the push. Where the object stops short of the goal
    (it slipped in the grip on entry), the push goes on by what is missing. `settle` [s]: the
    least pause before the push, for the arm to line up on a tight fit.
    """
    side = ins.grip.side
    achieved = held_tcp(data, grip)
    given = goal if callable(goal) else (lambda: ins.goal if goal is None else goal)

    def target() -> np.ndarray:
        g = given()
        return g if fold is None else about_axis(g, achieved, ins.grip.tcp_in_object, fold)

    held = dataclasses.replace(ins.grip, tcp_in_object=achieved)
    before = ins.start_distance if entry is None else min(entry + ENTRY_MARGIN, ins.start_distance)
    g = target()
    carry = {side: shifted(g, -ins.start_distance * ins.approach + [0, 0, above]) @ achieved}
    yield Segment("carry", "transport", carry, insertion=ins)  # its insertion: where a style may end it off target
    g = target()
    near = shifted(g, -before * ins.approach) @ achieved
    yield Segment("approach", "alignment", {side: near}, speed=ALIGN_SPEED, pause=settle, track=held, insertion=ins)
    g = target()
    near = shifted(g, -before * ins.approach) @ achieved
    end = shifted(g, ins.overshoot * ins.approach) @ achieved
    yield Segment(
        "insert",
        "alignment",
        {side: end},
        speed=speed,
        track=held,
        axis=ins.approach,
        smooth=False,
        insertion=ins,
        origin=near,
    )
    body = data.model.body(ins.grip.body).id
    for _ in range(PRESS_TRIES):
        short = float((target()[:3, 3] - data.xpos[body]) @ ins.approach)
        if short < PRESS_SHORT:
            break
        end = shifted(end, short * ins.approach)
        yield Segment("press", "alignment", {side: end}, speed=speed, track=held, axis=ins.approach, smooth=False)


def release(data, side: str, back_off, speed: float = 0.08) -> Iterator[Segment]:
    """Open the fingers, wait, and move the TCP back by `back_off` (world) from where it is."""
    yield Segment("release", "alignment", {}, gripper={side: OPEN}, pause=RELEASE_PAUSE)
    yield Segment("back off", "transport", {side: shifted(tcp_pose(data, side), back_off)}, speed=speed)
