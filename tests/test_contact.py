"""Contact fidelity, driven through the real arm: what makes a tolerance survive simulation.

For each task the held object is put in its gripper above the target (state setting), then
the arm pushes it along the approach through mink IK and its own position servos, commanded
a few millimetres past the goal. Aligned, it must go in; offset by twice the capture range
(clearance plus any lead-in), or turned by twice the angular tolerance, it must be blocked,
with no geom sinking more than 0.5 mm into another.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.task_helpers import PAPER_TASKS, push, state_env, transport

SEEDS = [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]


def _insertion(task: str):
    env = state_env(task)
    env.reset(seed=0)
    return env, env.task.insertion(env.data)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_aligned_object_goes_in(task, seed):
    env, _ = _insertion(task)
    result = push(env, seed=seed, lateral=0.0)
    assert result["finite"]
    assert result["done"], "aligned, the object should go in"
    assert result["penetration"] < 5e-4


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_offset_object_is_blocked(task, seed):
    env, ins = _insertion(task)
    result = push(env, seed=seed, lateral=2 * ins.clearance)
    assert result["finite"]
    assert not result["done"], "offset by twice the capture range, the object must not go in"
    assert result["penetration"] < 5e-4


@pytest.mark.parametrize("task", ["stack_lego", "insert_pen_cap", "coin_into_safe", "open_lock"])
def test_misoriented_object_is_blocked(task):
    env, ins = _insertion(task)
    assert ins.angle_tolerance is not None
    result = push(env, seed=0, lateral=0.0, angle=2 * ins.angle_tolerance)
    assert not result["done"], f"turned {np.rad2deg(2 * ins.angle_tolerance):.1f} deg, it must not go in"
    assert result["penetration"] < 5e-4


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_grasp_holds_during_transport(task):
    env = state_env(task)
    slip = transport(env, seed=0)
    assert slip < 3e-3, f"the object moved {slip * 1000:.1f} mm in the grip"


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_alignment_phase_and_pose_error_follow_the_held_object(task):
    """Not in the alignment phase at the start; in it once the object is held just before the
    target; the pose error is finite (dx, dy, dz, angle) and shrinks towards the goal."""
    from stair_bench.demos.servo import TcpServo
    from tests.task_helpers import offset_goal

    env, _ = _insertion(task)
    assert not env.task.in_alignment(env.data)
    far = env.task.pose_error(env.data)
    servo = TcpServo(env)
    ins = env.task.insertion(env.data)
    if ins.support is not None:
        servo.stage_grip(ins.support, ins.support_pose)
        servo.hold(10)
        ins = env.task.insertion(env.data)
    servo.stage_grip(ins.grip, offset_goal(ins, np.zeros(3), min(ins.start_distance, 0.02)))
    servo.hold(10)
    near = env.task.pose_error(env.data)
    assert near.shape == (4,) and np.isfinite(near).all()
    assert env.task.in_alignment(env.data)
    assert np.linalg.norm(near[:3]) < np.linalg.norm(far[:3])
