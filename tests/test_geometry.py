"""Pose helpers are defined for every input a scene can produce."""

from __future__ import annotations

import numpy as np
import pytest

from stair_bench.geometry import axis_frame


@pytest.mark.parametrize(
    "axis",
    [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (1, 1e-9, 0), (1, 1, 1), (0.3, -2.0, 5.0)],
)
def test_axis_frame_is_a_rotation_with_the_axis_as_z_for_every_axis(axis):
    frame = axis_frame(np.asarray(axis, float))
    np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) == pytest.approx(1.0)
    np.testing.assert_allclose(frame[:, 2], np.asarray(axis) / np.linalg.norm(axis), atol=1e-12)


def test_axis_frame_follows_the_hint_and_rejects_a_zero_axis():
    rng = np.random.default_rng(4)
    for axis in rng.normal(size=(50, 3)):
        x = axis_frame(axis)[:, 0]
        hint = np.array([1.0, 0, 0]) - (axis @ [1.0, 0, 0]) / (axis @ axis) * axis
        np.testing.assert_allclose(x, hint / np.linalg.norm(hint), atol=1e-9)  # x as close to world x as can be
    np.testing.assert_allclose(axis_frame(np.array([0, 1.0, 0]), x_hint=(0, 1, 0))[:, 0], [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError, match="nonzero axis"):
        axis_frame(np.zeros(3))


@pytest.mark.parametrize(
    ("task", "body"), [("insert_pen_cap", "pen"), ("insert_flowers", "vase"), ("stack_bowls", "large_bowl")]
)
def test_a_part_lying_exactly_along_world_x_steps_without_error(task, body):
    """The axis helpers serve the pen, vase and bowl axes every step (a ZeroDivisionError once)."""
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=0)
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # body z along world x
    pose[:3, 3] = env.data.xpos[env.task.body_id[body]] + [0, 0, 0.05]
    env.task.place(env.data, body, pose)
    obs, _, _, _, _info = env.step(env.robot.home_ctrl.astype(np.float32))
    assert np.isfinite(obs["state"]).all() and np.isfinite(env.task.pose_error(env.data)).all()
    env.close()
