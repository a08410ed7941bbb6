"""Shared machinery of the per-task tests: envs, settling, and driving the real arm."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from stair_bench.demos.servo import TcpServo
from stair_bench.env import StairBenchEnv
from stair_bench.geometry import body_pose
from stair_bench.tasks import paper_tasks
from stair_bench.tasks.objects import max_penetration, task_geoms
from stair_bench.tasks.plan import Insertion

PAPER_TASKS = [t.name for t in paper_tasks()]
PUSH_SPEED = 0.01  # m/s: a careful final approach


@functools.cache
def state_env(task: str) -> StairBenchEnv:
    """One state-only env per task for the whole session (building one costs ~0.5 s)."""
    return StairBenchEnv(task, obs_mode="state", terminate_on_success=False)


def object_geoms(env: StairBenchEnv) -> np.ndarray:
    bodies = [env.model.body(name).id for name in env.task.object_poses(env.data)]
    return task_geoms(env.model, bodies)


def settle(env: StairBenchEnv, seconds: float, action: np.ndarray | None = None, geoms=None) -> float:
    """Hold the arms' current targets for `seconds`; returns the deepest penetration seen."""
    action = env.data.ctrl[env.robot.actuator_ids].copy() if action is None else action
    deepest = 0.0
    for _ in range(round(seconds * 30)):
        env.step(action.astype(np.float32))
        deepest = max(deepest, max_penetration(env.data, geoms))
    return deepest


def offset_goal(ins: Insertion, offset: np.ndarray, distance: float, angle: float = 0.0) -> np.ndarray:
    """The held object's pose `distance` before the goal along the approach, shifted by
    `offset` and turned by `angle` about `ins.angle_axis` (through the object's origin)."""
    pose = ins.goal.copy()
    pose[:3, 3] += offset - distance * ins.approach
    if angle:
        pose[:3, :3] = Rotation.from_rotvec(angle * np.asarray(ins.angle_axis)).as_matrix() @ pose[:3, :3]
    return pose


def push(env: StairBenchEnv, seed: int, lateral: float, track_object: bool = False, angle: float = 0.0) -> dict:
    """Stage the task's held object in its gripper above the goal, shifted sideways by
    `lateral` [m] along the tightest clearance, and push it along the approach with the arm
    (commanded `overshoot` past the goal). Returns what happened."""
    env.reset(seed=seed)
    ins0 = env.task.insertion(env.data)
    servo = TcpServo(env)
    if ins0.support is not None:
        servo.stage_grip(ins0.support, ins0.support_pose)
        servo.hold(10)
    ins = env.task.insertion(env.data)
    start = offset_goal(ins, lateral * ins.offset_dir, ins.start_distance, angle)
    servo.stage_grip(ins.grip, start)
    if track_object:
        servo.track(ins.grip, axis=ins.approach)
    geoms = object_geoms(env)
    servo.hold(20)  # let the squeeze build and the servo's integral correction settle
    deepest = [0.0]

    def watch(data: mujoco.MjData) -> None:
        deepest[0] = max(deepest[0], max_penetration(data, geoms))

    grip_side = ins.grip.side
    end = offset_goal(ins, lateral * ins.offset_dir, -ins.overshoot, angle)
    tcp_end = end @ ins.grip.tcp_in_object
    steps = max(15, round((ins.start_distance + ins.overshoot) / PUSH_SPEED * 30))
    servo.move({grip_side: tcp_end}, steps, callback=watch)
    servo.hold(15, callback=watch)
    body = env.model.body(ins.grip.body).id
    return {
        "done": env.task.key_conditions(env.data)[ins.done],
        "penetration": deepest[0],
        "object_pose": body_pose(env.data, body),
        "goal": ins.goal,
        "finite": bool(np.isfinite(env.data.qpos).all()),
    }


def transport(env: StairBenchEnv, seed: int, lift: float = 0.08, side_step: float = 0.08, speed: float = 0.25) -> float:
    """Stage the held object in its gripper at the start of the final motion, carry it up and
    sideways at transport speed and back; returns how far it moved in the grip [m]."""
    env.reset(seed=seed)
    ins = env.task.insertion(env.data)
    servo = TcpServo(env)
    if ins.support is not None:
        servo.stage_grip(ins.support, ins.support_pose)
        servo.hold(10)
    ins = env.task.insertion(env.data)
    servo.stage_grip(ins.grip, offset_goal(ins, np.zeros(3), ins.start_distance))
    servo.hold(20)
    body = env.model.body(ins.grip.body).id
    tcp0, _ = env.robot.tcp_pose(env.data, ins.grip.side)
    rel0 = np.linalg.inv(body_pose(env.data, body))[:3, :3] @ (tcp0 - env.data.xpos[body])
    start = servo.commanded[ins.grip.side].copy()
    up = start.copy()
    up[:3, 3] += [0.0, 0.0, lift]
    over = up.copy()
    over[:3, 3] += [side_step, 0.0, 0.0]
    worst = 0.0
    for pose, dist in ((up, lift), (over, side_step), (start, np.hypot(lift, side_step))):
        servo.move({ins.grip.side: pose}, max(5, round(dist / speed * 30)))
        tcp, _ = env.robot.tcp_pose(env.data, ins.grip.side)
        rel = body_pose(env.data, body)[:3, :3].T @ (tcp - env.data.xpos[body])
        worst = max(worst, float(np.linalg.norm(rel - rel0)))
    return worst
