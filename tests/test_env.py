"""The shared gymnasium env, on the reference task."""

from __future__ import annotations

import pickle
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import stair_bench
from stair_bench.env import StairBenchEnv
from stair_bench.errors import DisplayError, ShapeError, UnknownNameError
from stair_bench.robot import CAMERAS


@pytest.fixture(scope="module")
def rgb_env() -> StairBenchEnv:
    env = StairBenchEnv("lift_block", obs_mode="rgb", image_size=64)
    yield env
    env.close()


@pytest.mark.parametrize("obs_mode", ["state", "rgb"])
def test_check_env(obs_mode):
    env = gym.make("StairBench/LiftBlock-v0", obs_mode=obs_mode, image_size=48)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_registration_sets_horizon_and_module_form():
    spec = gym.spec("StairBench/LiftBlock-v0")
    assert spec.max_episode_steps == stair_bench.get_task("lift_block").max_episode_steps
    # gymnasium's "module:id" form imports the package itself, in a fresh interpreter.
    code = (
        "import gymnasium as gym; e = gym.make('stair_bench:StairBench/LiftBlock-v0', obs_mode='state');"
        "o, _ = e.reset(seed=1); print(o['qpos'].shape, e.spec.max_episode_steps)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[0] == f"(14,) {spec.max_episode_steps}"


def test_reset_is_deterministic_per_seed(rgb_env):
    a, info_a = rgb_env.reset(seed=7)
    b, info_b = rgb_env.reset(seed=7)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(info_a["object_poses"]["block"], info_b["object_poses"]["block"])
    c, info_c = rgb_env.reset(seed=8)
    assert not np.allclose(info_a["object_poses"]["block"], info_c["object_poses"]["block"])
    assert not np.array_equal(a["primary_image"], c["primary_image"])  # the block moved in view


def test_stepping_is_deterministic():
    def rollout() -> np.ndarray:
        env = StairBenchEnv("lift_block", obs_mode="state")
        env.reset(seed=3)
        rng = np.random.default_rng(0)
        for _ in range(10):
            env.step(env.action_space.sample() * 0 + env.robot.home_ctrl + rng.normal(0, 0.05, 14))
        return env.data.qpos.copy()

    np.testing.assert_array_equal(rollout(), rollout())


def test_images_have_shape_and_content(rgb_env):
    obs, _ = rgb_env.reset(seed=0)
    for cam in CAMERAS:
        img = obs[f"{cam}_image"]
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.std() > 5.0, f"{cam} image is nearly uniform"
    env = StairBenchEnv("lift_block", image_size=(48, 80), cameras=("primary",))
    obs, _ = env.reset(seed=0)
    assert obs["primary_image"].shape == (48, 80, 3)
    assert "left_wrist_image" not in obs
    env.close()


def _visible_bodies(env: StairBenchEnv, camera: str) -> dict[int, float]:
    """Fraction of the image covered by each body, from a segmentation render."""
    seg = env.render_camera(camera, segmentation=True)
    geoms = seg[..., 0][seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM]
    bodies = env.model.geom_bodyid[geoms]
    ids, counts = np.unique(bodies, return_counts=True)
    return dict(zip(ids.tolist(), (counts / seg[..., 0].size).tolist(), strict=True))


@pytest.mark.parametrize("side", ["left", "right"])
def test_wrist_camera_sees_its_own_gripper(rgb_env, side):
    rgb_env.reset(seed=0)
    visible = _visible_bodies(rgb_env, f"{side}_wrist")
    own = sum(visible.get(b, 0.0) for b in rgb_env.robot.finger_bodies[side])
    other = "right" if side == "left" else "left"
    others = sum(visible.get(b, 0.0) for b in rgb_env.robot.bodies[other])
    assert own > 0.02, f"{side} fingers cover only {own:.1%} of the {side} wrist view"
    assert others == 0.0


def test_primary_camera_sees_both_arms_and_the_block(rgb_env):
    rgb_env.reset(seed=0)
    visible = _visible_bodies(rgb_env, "primary")
    for side in ("left", "right"):
        assert sum(visible.get(b, 0.0) for b in rgb_env.robot.bodies[side]) > 0.02
    assert visible.get(rgb_env.model.body("block").id, 0.0) > 0.0


def test_render_rgb_array():
    env = gym.make("StairBench/LiftBlock-v0", obs_mode="state", render_mode="rgb_array", render_size=(90, 160))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (90, 160, 3) and frame.std() > 5.0
    env.close()


def test_info_reports_success_and_privileged_state(rgb_env):
    _, info = rgb_env.reset(seed=0)
    assert info["is_success"] is False
    assert info["tcp_pos"].shape == (2, 3)
    assert info["object_poses"]["block"].shape == (7,)


def test_bad_action_shape_is_named():
    env = StairBenchEnv("lift_block", obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(ShapeError, match=r"Expected \(14,\).*found \(12,\)"):
        env.step(np.zeros(12))
    with pytest.raises(ShapeError, match="NaN"):
        env.step(np.full(14, np.nan))


def test_actions_are_clipped_to_actuator_ranges():
    env = StairBenchEnv("lift_block", obs_mode="state")
    env.reset(seed=0)
    env.step(np.full(14, 100.0))
    np.testing.assert_allclose(env.data.ctrl[env.robot.actuator_ids], env.robot.ctrl_high)


def test_bad_task_name_lists_the_valid_ones():
    with pytest.raises(UnknownNameError, match=r"Unknown task 'lift_blok'. Did you mean 'lift_block'\?"):
        StairBenchEnv("lift_blok")


def test_human_render_without_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(DisplayError, match="rgb_array"):
        StairBenchEnv("lift_block", render_mode="human")


def test_scene_holds_still_under_the_home_targets():
    """Gravity-compensated arms hold their posture and the block rests: nothing drifts."""
    env = StairBenchEnv("lift_block", obs_mode="state")
    _, info = env.reset(seed=0)
    block0, tcp0 = info["object_poses"]["block"][:3].copy(), info["tcp_pos"].copy()
    for _ in range(60):  # 2 s
        *_, info = env.step(env.robot.home_ctrl)
    assert np.linalg.norm(info["object_poses"]["block"][:3] - block0) < 1e-3
    assert np.all(np.linalg.norm(info["tcp_pos"] - tcp0, axis=1) < 1e-3)
    assert np.all(np.isfinite(env.data.qpos)) and np.abs(env.data.qvel).max() < 1e-3


@pytest.mark.parametrize("task", ["stack_bowls", "insert_pen_cap"])
def test_a_step_ends_where_a_full_forward_would_and_the_physics_is_unchanged(task):
    """env.step ends with mj_step1 (positions, contacts, velocities) and starts the next step at
    mj_step2, so no stage runs twice: the trajectory, the contacts and the verdicts are
    bit-identical to plain mj_steps with a full mj_forward after every control step. Halfway,
    both are set to a state from outside (as a restored hand-over is), which env.step must
    notice and step from scratch."""
    env = StairBenchEnv(task, obs_mode="state")
    ref = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=4)
    ref.reset(seed=4)
    rng = np.random.default_rng(1)
    for _ in range(60):
        action = (env.robot.home_ctrl + rng.normal(0, 0.05, 14)).astype(np.float32)
        obs, _, _, _, info = env.step(action)
        ref.data.ctrl[ref._act] = np.clip(action.astype(np.float64), ref.robot.ctrl_low, ref.robot.ctrl_high)
        mujoco.mj_step(ref.model, ref.data, nstep=ref.substeps)
        mujoco.mj_forward(ref.model, ref.data)
        assert np.array_equal(env.data.qpos, ref.data.qpos) and np.array_equal(env.data.qvel, ref.data.qvel)
        assert env.data.ncon == ref.data.ncon and np.array_equal(env.data.xpos, ref.data.xpos)
        assert np.array_equal(obs["state"], ref.privileged_state())
        assert info["is_success"] == ref.task.evaluate(ref.data).success
        if ref.data.time > 0.99 and ref.data.time < 1.02:  # once, about 1 s in
            for e in (env, ref):
                e.data.qpos[:] = e.model.qpos0
                e.data.qpos[e.robot.qpos_adr] = e.robot.home_ctrl
                e.task.initialize_episode(e.data, np.random.default_rng(9))
                mujoco.mj_forward(e.model, e.data)


@pytest.mark.parametrize("task", ["stack_bowls", "coin_into_safe", "open_lock"])
def test_step_conditions_are_worked_out_when_read_and_describe_their_own_step(task):
    """info["conditions"] is computed only when read (the step needs the success alone, which
    stops at its first failing test), from a copy of that step's state: read after the episode
    has moved on, it equals what a full evaluation said at that step, its conditions agree
    with is_success, and it pickles as a plain dict (a vector env's infos)."""
    env = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=2)
    env.task.construct(env.data, "solved")
    mujoco.mj_forward(env.model, env.data)
    infos, eager = [], []
    rng = np.random.default_rng(0)
    for k in range(40):
        action = env.robot.home_ctrl + (rng.normal(0, 0.3, 14) if k > 25 else 0.0)  # solved, then knocked
        *_, info = env.step(action.astype(np.float32))
        infos.append(info)
        eager.append(
            env.task.verdict(env.data, env.task.latches()).conditions
            if env.task.sound(env.data)
            else {"physics_ok": False}
        )
    assert any(i["is_success"] for i in infos), "the constructed state never settled into a success"
    for info, now in zip(infos, eager, strict=True):
        assert dict(info["conditions"]) == now
        assert info["is_success"] == all(now.values())
    again = pickle.loads(pickle.dumps(infos[-1]))
    assert type(again["conditions"]) is dict and again["conditions"] == eager[-1]
