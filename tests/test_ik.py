"""mink IK: both arms reach targets across the workspace, within joint limits."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stair_bench.demos.ik import DualArmIK
from stair_bench.env import StairBenchEnv
from stair_bench.errors import ShapeError, UnknownNameError
from stair_bench.robot import arm_joints, home_ctrl, with_arm_joints
from tests.helpers import rotation_angle, tcp_rotation

# Workspace of each arm: x forward from the bases, y across +-15 cm of its base, z above the
# table. The tip is tilted 30 deg away from the base (how the PiPER reaches the table: its
# wrist joint 5 has only +-70 deg, so a straight-down gripper reaches only low poses), and the
# gripper is turned up to 45 deg about its own axis.
GRID = list(itertools.product((0.2, 0.32, 0.45), (-0.15, 0.0, 0.15), (0.02, 0.1, 0.2)))
BASE_Y = {"left": 0.25, "right": -0.25}


@pytest.fixture(scope="module")
def ik() -> DualArmIK:
    return DualArmIK()


@pytest.mark.parametrize("yaw", [-45.0, 0.0, 45.0])
def test_both_arms_reach_the_workspace(ik, yaw):
    home = arm_joints(np.tile(home_ctrl(), 2))
    for x, dy, z in GRID:
        ik.set_joints(home)
        targets = {side: np.array([x, BASE_Y[side] + dy, z]) for side in BASE_Y}
        rot = tcp_rotation(-30.0, yaw, heading_deg=np.rad2deg(np.arctan2(dy, x)))
        for side, pos in targets.items():
            ik.set_target(side, pos, rot)
        result = ik.solve()
        for side, pos in targets.items():
            tcp, tcp_rot = ik.tcp_pose(side)
            assert np.linalg.norm(tcp - pos) < 2e-3, (side, x, dy, z, yaw)
            assert np.rad2deg(rotation_angle(tcp_rot, rot)) < 2.0, (side, x, dy, z, yaw)
        assert np.all(result.joints >= ik.lower - 1e-6) and np.all(result.joints <= ik.upper + 1e-6)


def test_out_of_reach_target_stays_within_joint_limits(ik):
    ik.set_joints(np.zeros(12))
    ik.set_target("left", np.array([0.9, 0.25, 0.1]), tcp_rotation(0, 0))
    result = ik.solve(sides=("left",), max_iters=50)
    assert result.pos_error_m["left"] > 0.1  # it cannot get there...
    assert np.all(result.joints >= ik.lower - 1e-6) and np.all(result.joints <= ik.upper + 1e-6)  # ...nor break limits


def test_simulated_arm_tracks_ik_targets():
    """The recorded action is the IK joint target; the position-controlled arm gets there.
    Menagerie's joint friction (0.3 Nm against kp 10 on the wrist) leaves ~1-2 mm of error."""
    env = StairBenchEnv("lift_block", obs_mode="state")
    env.reset(seed=0)
    ik = DualArmIK()
    ik.set_joints(arm_joints(env.robot.home_ctrl))
    targets = {"left": np.array([0.32, 0.25, 0.1]), "right": np.array([0.3, -0.2, 0.15])}
    for side, pos in targets.items():
        ik.set_target(side, pos, tcp_rotation(-30, 10))
    joints = ik.solve().joints
    action = with_arm_joints(env.robot.home_ctrl, joints)
    for _ in range(60):
        *_, info = env.step(action)
    for i, side in enumerate(("left", "right")):
        assert np.linalg.norm(info["tcp_pos"][i] - targets[side]) < 5e-3


def test_ik_errors_are_clear(ik):
    with pytest.raises(UnknownNameError, match="left, right"):
        ik.set_target("middle", np.zeros(3), np.eye(3))
    with pytest.raises(ShapeError, match=r"expected \(12,\)"):
        ik.set_joints(np.zeros(7))


def test_ik_keeps_the_arms_apart():
    """Both TCPs sent to the same point between the arms: the IK stops short, the arms clear."""
    import mujoco

    from stair_bench.robot import ARM_SIDES

    ik = DualArmIK()
    ik.set_joints(arm_joints(np.tile(home_ctrl(), 2)))
    down = np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])
    for side in ARM_SIDES:
        ik.set_target(side, np.array([0.3, 0.0, 0.15]), down)
    for _ in range(300):
        ik.step()
    model, data = ik.model, ik.configuration.data
    mujoco.mj_forward(model, data)
    gap = min(
        mujoco.mj_geomDistance(model, data, a, b, 0.05, None)
        for a in ik.arm_geoms("left")
        for b in ik.arm_geoms("right")
    )
    assert gap > 0.002
    pos, _ = ik.errors()
    assert max(pos.values()) > 0.01  # it did not reach both: they cannot both be there
