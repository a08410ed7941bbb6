"""The six paper tasks: success tests, near misses, stability, randomisation, env checks."""

from __future__ import annotations

import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import stair_bench  # noqa: F401  (registers the envs)
from stair_bench.tasks import get_task, paper_tasks
from stair_bench.tasks.objects import max_penetration
from tests.task_helpers import PAPER_TASKS, object_geoms, settle, state_env


def test_the_six_paper_tasks_are_registered():
    rows = [(t.name, t.env_id(), t.level, len(t.arms)) for t in paper_tasks()]
    assert rows == [
        ("stack_bowls", "StairBench/StackBowls-v0", "easy", 1),
        ("stack_lego", "StairBench/StackLego-v0", "easy", 1),
        ("insert_flowers", "StairBench/InsertFlowers-v0", "middle", 1),
        ("insert_pen_cap", "StairBench/InsertPenCap-v0", "middle", 2),
        ("coin_into_safe", "StairBench/CoinIntoSafe-v0", "hard", 1),
        ("open_lock", "StairBench/OpenLock-v0", "hard", 2),
    ]
    for t in paper_tasks():
        doc = sys.modules[t.__module__].__doc__
        assert t.instruction and t.tolerances and "Tolerances" in doc and "Randomisation" in doc


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_initial_state_is_not_a_success(task):
    env = state_env(task)
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert not info["is_success"]


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_constructed_states_solved_and_near_misses(task):
    env = state_env(task)
    states = env.task.constructed_states
    assert any(s.startswith("solved") for s in states) and len(states) >= 3
    for state in states:
        env.reset(seed=1)
        env.task.construct(env.data, state)
        mujoco.mj_forward(env.model, env.data)
        deepest = settle(env, 1.5, geoms=object_geoms(env))
        evaluation = env.task.evaluate(env.data)
        assert evaluation.success == state.startswith("solved"), (state, evaluation.conditions)
        assert deepest < 0.0025, (state, deepest)  # constructed by hand: a small overlap settles out


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_objects_at_rest_stay_put(task):
    env = state_env(task)
    env.reset(seed=2)
    before = env.task.object_poses(env.data)
    deepest = settle(env, 2.0, geoms=object_geoms(env))
    after = env.task.object_poses(env.data)
    assert np.isfinite(env.data.qpos).all() and np.isfinite(env.data.qvel).all()
    for name in before:
        assert np.linalg.norm(after[name][:3] - before[name][:3]) < 1e-3, name
    assert deepest < 5e-4


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_randomisation_is_seeded_reachable_and_collision_free(task):
    env = state_env(task)
    _, a = env.reset(seed=7)
    _, b = env.reset(seed=7)
    _, c = env.reset(seed=8)
    for name in a["object_poses"]:
        np.testing.assert_array_equal(a["object_poses"][name], b["object_poses"][name])
    assert any(not np.allclose(a["object_poses"][n], c["object_poses"][n]) for n in a["object_poses"])
    arm_bodies = set(env.robot.bodies["left"]) | set(env.robot.bodies["right"])
    for seed in range(10):
        env.reset(seed=seed)
        assert max_penetration(env.data, object_geoms(env)) < 5e-4
        for pose in env.task.object_poses(env.data).values():
            assert 0.15 <= pose[0] <= 0.45 and -0.45 <= pose[1] <= 0.45 and -0.001 < pose[2] < 0.1
        geoms = set(object_geoms(env).tolist())
        for g1, g2 in env.data.contact.geom[: env.data.ncon].tolist():
            if g1 in geoms or g2 in geoms:
                bodies = {env.model.geom_bodyid[g1], env.model.geom_bodyid[g2]}
                assert not (bodies & arm_bodies), "an object starts touching an arm"


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_check_env_passes(task):
    env = gym.make(get_task(task).env_id(), obs_mode="rgb", image_size=32)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_idle_and_random_policies_never_succeed(task):
    env = state_env(task)
    rng = np.random.default_rng(0)
    for seed in range(5):
        for policy in ("idle", "random"):
            env.reset(seed=seed)
            env.action_space.seed(seed)
            home = env.robot.home_ctrl.astype(np.float32)
            for _ in range(45):
                if policy == "idle":
                    action = home
                else:  # random targets near home: the arms flail through the workspace
                    action = np.clip(home + rng.normal(0, 0.3, 14), env.action_space.low, env.action_space.high)
                _, _, _, _, info = env.step(action.astype(np.float32))
                assert not info["is_success"], (policy, seed)


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_decisive_motion_is_within_reach(task):
    """The final approach of every randomised scene is reachable: IK from home, coming down
    from 10 cm above as a plan would, meets the TCP poses at the goal and at the start of the
    final motion (and the supporting arm's hold pose) to within 2 mm and 2 deg."""
    from stair_bench.demos.ik import DualArmIK
    from stair_bench.robot import arm_joints

    env = state_env(task)
    ik = DualArmIK()
    for seed in range(5):
        env.reset(seed=seed)
        ins = env.task.insertion(env.data)
        start = ins.goal.copy()
        start[:3, 3] -= ins.start_distance * ins.approach
        poses = [(ins.grip.side, ins.goal @ ins.grip.tcp_in_object), (ins.grip.side, start @ ins.grip.tcp_in_object)]
        if ins.support is not None:
            poses.append((ins.support.side, ins.support_pose @ ins.support.tcp_in_object))
        for side, tcp in poses:
            other = "left" if side == "right" else "right"
            ik.set_joints(arm_joints(env.robot.home_ctrl))
            ik.set_target(other, *ik.tcp_pose(other))
            for lift in (0.10, 0.05, 0.0):
                ik.set_target(side, tcp[:3, 3] + [0.0, 0.0, lift], tcp[:3, :3])
                result = ik.solve(max_iters=300)
            assert result.pos_error_m[side] < 2e-3 and result.rot_error_rad[side] < np.deg2rad(2), (seed, side)
