"""The recovery protocol's start states: the scripted plan run to the hand-over, then a
physical perturbation of the held object (issue 19).

The hand-over is the end of the plan's first approach, the start of its push: the object
grasped, carried over its target and brought down the approach axis to just short of where it
meets the target (for two-arm tasks, the other arm holding its part), in the task's alignment
region, exactly where a fluent demonstrator begins its final push. There the held object is moved *through the
servo* (never by writing state) by m capture ranges in a seeded direction of the fit's plane
(perpendicular to the approach), and turned by up to m x half the task's angular tolerance
where it has one. m = 0 is the nominal hand-over. A policy, or the scripted plan itself (the
reference rows), then takes over.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from stair_bench.demos.demonstrator import STATE_SPEC, _shared_ik, execute
from stair_bench.demos.servo import TcpServo
from stair_bench.demos.styles import StyledEpisode, get_style
from stair_bench.env import StairBenchEnv
from stair_bench.errors import StairBenchError
from stair_bench.geometry import body_pose
from stair_bench.tasks.plan import ALIGN_SPEED, HZ, Insertion, Segment, held_tcp, travel

SETTLE_STEPS = 30  # control steps held after the perturbation, before it is measured
PERTURB_LIFT = 0.02  # [m] backed off along the approach for the sideways move


class NoHandoverError(StairBenchError):
    """The scripted plan failed before its hand-over (a seed the demonstrator cannot do)."""


@dataclasses.dataclass
class Handover:
    """Where the plan stopped: the state, its insertion, and the rest of the plan."""

    state: np.ndarray  # mj_getState(STATE_SPEC) at the hand-over
    insertion: Insertion
    first: Segment  # the plan's first approach (run plainly to get here; a reference row redoes it)
    plan: Iterator[Segment]  # the plan's remaining segments after `first`
    episode: StyledEpisode
    servo: TcpServo  # the plan's servo, as it stands at the hand-over


def run_to_handover(env: StairBenchEnv, seed: int, style: str = "fluent") -> Handover:
    """Reset to `seed` and run the task's plan, as a fluent demonstrator does, through its
    first approach: the held object stops on the approach axis just short of where it meets
    the target. `style` is the demonstrator that takes over after (a reference row): the
    approach is handed to it again, to be done its way from wherever the object then is."""
    env.reset(seed=seed)
    servo = TcpServo(env, ik=_shared_ik())
    rng = np.random.default_rng([seed, 7])
    fluent = get_style("fluent").episode(rng)
    episode = get_style(style).episode(np.random.default_rng([seed, 7]), env.data)
    plan = env.task.plan(env.data)

    def stop_on_end(action, result) -> None:
        if result[2]:  # terminated before the hand-over: a success or a physics error
            raise NoHandoverError(f"{env.task.name} seed {seed}: the episode ended before the hand-over")

    servo.on_step = stop_on_end
    for seg in plan:
        if seg.insertion is not None and seg.name == "approach":
            execute(servo, seg)  # the plain approach: a fluent demonstrator's
            state = np.empty(mujoco.mj_stateSize(env.model, STATE_SPEC))
            mujoco.mj_getState(env.model, env.data, state, STATE_SPEC)
            servo.on_step = None
            return Handover(state, seg.insertion, seg, plan, episode, servo)
        for styled in fluent.apply(seg):
            execute(servo, styled)
    raise NoHandoverError(f"{env.task.name}: its plan has no alignment segment with an insertion")


def restore(env: StairBenchEnv, state: np.ndarray) -> None:
    mujoco.mj_setState(env.model, env.data, state, STATE_SPEC)
    mujoco.mj_forward(env.model, env.data)


def _across(approach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to `approach`."""
    a = np.asarray(approach, float) / np.linalg.norm(approach)
    hint = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, hint)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def perturbation(ins: Insertion, m: float, seed: int) -> dict:
    """The seeded offset of trial (seed, m): a direction in the fit's plane, m capture ranges
    long, and a turn of up to m x half the angular tolerance about its axis."""
    rng = np.random.default_rng([seed, 19])  # the same direction for every m of a seed
    phi, sign, share = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0]), rng.uniform(0.5, 1.0)
    u, v = _across(ins.approach)
    direction = np.cos(phi) * u + np.sin(phi) * v
    angle = 0.0
    if ins.angle_tolerance is not None:
        angle = float(sign * share * m * ins.angle_tolerance / 2)
    axis = np.asarray(ins.angle_axis if ins.angle_axis is not None else ins.approach, float)
    return {
        "m": m,
        "offset_m": float(m * ins.clearance),
        "direction": direction.tolist(),
        "rotation_rad": angle,
        "rotation_axis": (axis / np.linalg.norm(axis)).tolist(),
    }


def perturb(env: StairBenchEnv, ins: Insertion, spec: dict, servo: TcpServo | None = None) -> dict:
    """Move the held object by `spec` through `servo` (the plan's own, whose integral correction
    knows the arm's lag; a fresh one after a restored state); returns what was measured: the
    object's displacement in the fit's plane [m] and its turn [rad]."""
    data, grip = env.data, ins.grip
    body = env.model.body(grip.body).id
    before = body_pose(data, body)
    servo = servo or TcpServo(env, ik=_shared_ik())
    if spec["m"]:  # back off the approach, over, and down again: off target, it may meet the rim
        achieved = held_tcp(data, grip)
        turn = Rotation.from_rotvec(spec["rotation_rad"] * np.asarray(spec["rotation_axis"])).as_matrix()
        back = -PERTURB_LIFT * np.asarray(ins.approach, float)
        shift = spec["offset_m"] * np.asarray(spec["direction"])
        for delta, rot in ((back, np.eye(3)), (back + shift, turn), (shift, turn)):
            goal = before.copy()
            goal[:3, :3] = rot @ before[:3, :3]
            goal[:3, 3] += delta
            target = {grip.side: goal @ achieved}
            steps = max(1, int(np.ceil(travel(servo.commanded, target) / ALIGN_SPEED * HZ)))
            servo.move(target, steps, smooth=True)
    servo.hold(SETTLE_STEPS)
    after = body_pose(data, body)
    shift = after[:3, 3] - before[:3, 3]
    a = np.asarray(ins.approach, float)
    lateral = shift - (shift @ a) * a
    turn = Rotation.from_matrix(after[:3, :3] @ before[:3, :3].T).magnitude()
    return {"measured_offset_m": float(np.linalg.norm(lateral)), "measured_rotation_rad": float(turn)}
