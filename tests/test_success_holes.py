"""Regression tests for successes that were not earned (issue 14's holes, as they are closed)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stair_bench.tasks.base import ContactProbe
from tests.task_helpers import settle, state_env

RELEASED_TASKS = ["stack_bowls", "stack_lego", "insert_flowers", "coin_into_safe"]


def solved(task: str, seed: int):
    """The task's env in its constructed solved state, settled for a second (a success)."""
    env = state_env(task)
    env.reset(seed=seed)
    env.task.construct(env.data, "solved")
    mujoco.mj_forward(env.model, env.data)
    settle(env, 1.0)
    assert env.task.evaluate(env.data).success
    return env


@pytest.mark.parametrize("task", RELEASED_TASKS)
@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("link", ["link8", "link6"])
def test_a_part_still_touched_by_either_gripper_is_not_released(task, side, link, monkeypatch):
    """Success ends released: a finger of *either* arm on the part at the goal is no success
    (only the right arm's fingers counted before), nor the palm (link6) it leans on."""
    env = solved(task, seed=21)
    body = env.model.body(f"{side}/{link}").id
    real = ContactProbe.touching
    monkeypatch.setattr(ContactProbe, "touching", lambda self, data: real(self, data) | {body})
    assert not env.task.evaluate(env.data).success


def _tip_over(env, angle: float) -> None:
    """Turn every task object rigidly about world x through the target's centre (a knocked-over
    or upturned assembly that keeps its fit)."""
    from scipy.spatial.transform import Rotation

    from stair_bench.geometry import body_pose

    names = list(env.task.objects)
    pivot = env.data.xpos[env.task.body_id[names[0]]].copy()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([angle, 0, 0]).as_matrix()
    turn[:3, 3] = pivot - turn[:3, :3] @ pivot + [0, 0, 0.1]
    poses = {n: body_pose(env.data, env.task.body_id[n]) for n in names}
    for n in names:
        env.task.place(env.data, n, turn @ poses[n])
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)


@pytest.mark.parametrize(("task", "target"), [("insert_flowers", "vase"), ("stack_lego", "lego_base"),
                                              ("coin_into_safe", "safe"), ("stack_bowls", "large_bowl")])  # fmt: skip
@pytest.mark.parametrize("angle", [np.pi / 2, np.pi])
def test_a_fit_in_a_knocked_over_or_upturned_target_is_no_success(task, target, angle):
    env = solved(task, seed=22)
    _tip_over(env, angle)
    evaluation = env.task.evaluate(env.data)
    assert not evaluation.success, evaluation.conditions
    assert not env.task.standing(env.data, target)


@pytest.mark.parametrize(("case", "offset"), [("beyond the far end", -0.005), ("beyond the far end", -0.05),
                                              ("under a pen held above", None)])  # fmt: skip
def test_a_coaxial_cap_that_is_not_on_the_pen_is_no_success(case, offset):
    """The overlap test had no lower bound: any coaxial cap whose mouth lay below the pen's end
    passed, also one past the pen's other end, or standing under a pen held above it."""
    from stair_bench.geometry import pose_matrix
    from stair_bench.tasks.insert_pen_cap import CAP_LEN

    env = state_env("insert_pen_cap")
    env.reset(seed=23)
    if offset is not None:  # both lying along world y on the table, the cap past the pen's bottom
        lying = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # z axis along -y
        pen = pose_matrix([0.30, 0.05, 0.006], lying)
        env.task.place(env.data, "pen", pen)
        env.task.place(env.data, "cap", pose_matrix(pen[:3, 3] + pen[:3, 2] * offset, lying))
    else:  # the cap standing mouth down, the pen upright 20 mm above it
        cap = pose_matrix([0.30, -0.17, 0.0], [1, 0, 0, 0])
        env.task.place(env.data, "cap", cap)
        env.task.place(env.data, "pen", pose_matrix([0.30, -0.17, CAP_LEN + 0.02], [1, 0, 0, 0]))
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)
    assert env.task._axis_angle(env.data) < 1e-6  # coaxial, as the old test wanted
    evaluation = env.task.evaluate(env.data)
    assert not evaluation.success and not env.task.goal_conditions(env.data)["overlap"], (case, evaluation.conditions)


def flail(task: str, seed: int, per_step: bool, steps: int | None = None) -> dict:
    """Uniform random joint targets, a fresh one every step (`per_step`) or held for a second:
    a policy that knows nothing. Returns the first success (None if none), the conditions ever
    met and any physics error."""
    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv(task, obs_mode="state", terminate_on_success=False)
    env.reset(seed=2 * 10**8 + seed)  # neither a generator nor an evaluation seed
    rng = np.random.default_rng(seed)
    lo, hi = env.robot.ctrl_low, env.robot.ctrl_high
    target, out = rng.uniform(lo, hi), {"success_at": None, "physics_error": None}
    for step in range(steps or env.task.max_episode_steps):
        if per_step or step % 30 == 0:
            target = rng.uniform(lo, hi)
        _, _, terminated, _, info = env.step(target.astype(np.float32))
        if info["is_success"]:
            out["success_at"] = step
            break
        if terminated:
            out["physics_error"] = info.get("physics_error")
            break
    env.close()
    return out


@pytest.mark.parametrize("task", ["stack_bowls", "stack_lego", "insert_flowers", "insert_pen_cap", "coin_into_safe",
                                  "open_lock"])  # fmt: skip
@pytest.mark.parametrize("per_step", [True, False])
def test_flailing_arms_never_succeed(task, per_step):
    assert flail(task, seed=1, per_step=per_step, steps=240)["success_at"] is None


@pytest.mark.slow
@pytest.mark.parametrize("task", ["stack_bowls", "stack_lego", "insert_flowers", "insert_pen_cap", "coin_into_safe",
                                  "open_lock"])  # fmt: skip
@pytest.mark.parametrize("per_step", [True, False])
def test_flailing_arms_never_succeed_over_20_seeds_and_the_full_horizon(task, per_step):
    wins = [s for s in range(20) if flail(task, seed=100 + s, per_step=per_step)["success_at"] is not None]
    assert wins == [], f"{task}: unearned successes on seeds {wins}"


@pytest.mark.parametrize("yaw_deg", [30, 45])
def test_a_brick_flush_on_the_studs_at_a_yaw_the_seat_cannot_take_is_not_seated(yaw_deg):
    """Found by an adversarial search: a brick placed flush but turned 45 deg (its walls through
    the studs, held there by four balanced contacts) counted as seated; the yaw was computed
    and ignored."""
    from stair_bench.geometry import yaw_matrix

    env = state_env("stack_lego")
    env.reset(seed=21)
    seat = env.task._seat(env.data)
    pose = seat.copy()
    pose[:3, :3] = seat[:3, :3] @ yaw_matrix(np.deg2rad(yaw_deg))
    env.task.place(env.data, "lego_brick", pose)
    mujoco.mj_forward(env.model, env.data)
    assert not env.task.evaluate(env.data).conditions["seated"]
    settle(env, 1.0)
    assert not env.task.evaluate(env.data).success


@pytest.mark.parametrize("task, target", [("stack_bowls", "large_bowl"), ("stack_lego", "lego_base"),
                                          ("insert_flowers", "vase"), ("coin_into_safe", "safe")])  # fmt: skip
def test_a_target_an_arm_props_up_or_pins_is_no_success(task, target, monkeypatch):
    """Found missing by an adversarial search: only the target's tilt was checked, so a target
    lifted, propped or pinned by an arm at the moment of success counted. It must stand alone."""
    env = solved(task, seed=21)
    link = env.model.body("left/link6").id
    target_geoms = {g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] == env.task.body_id[target]}
    real = ContactProbe.touching
    monkeypatch.setattr(
        ContactProbe,
        "touching",
        lambda self, data: real(self, data) | ({link} if self.geoms <= target_geoms else set()),
    )
    ev = env.task.evaluate(env.data)
    assert not ev.success and not ev.conditions[f"{target}_free"]


@pytest.mark.parametrize("task", ["stack_bowls", "insert_flowers", "stack_lego", "coin_into_safe"])
def test_a_reset_or_blown_up_state_is_no_success_even_asked_directly(task):
    """`task.evaluate` is the success path for every caller, not only the env: MuJoCo's
    reset-to-origin data (every object where the model defines it, overlapping) and the state a
    NaN leaves behind are failures, named `physics_ok`."""
    env = solved(task, seed=31)
    mujoco.mj_resetData(env.model, env.data)
    mujoco.mj_forward(env.model, env.data)
    evaluation = env.task.evaluate(env.data)
    assert not evaluation.success and evaluation.conditions == {"physics_ok": False}
    env = solved(task, seed=32)
    env.data.qvel[:] = np.nan  # the next step blows up: MuJoCo warns and resets
    mujoco.mj_step(env.model, env.data)
    mujoco.mj_forward(env.model, env.data)
    assert not env.task.evaluate(env.data).success


@pytest.mark.parametrize("task", ["stack_bowls", "stack_lego", "insert_flowers", "coin_into_safe", "insert_pen_cap"])
def test_a_finished_assembly_off_the_table_or_still_moving_is_no_success(task):
    """The goal is on the table and at rest: the solved assembly moved rigidly onto the floor
    beside the table fails `on_table`, and the solved assembly spinning fails
    `assembly_at_rest`, however well its parts fit."""
    from stair_bench.geometry import body_pose

    env = solved(task, seed=33)
    names = env.task.objects if env.task.resting is None else env.task.resting
    dof = [env.task._dof_adr[n] for n in names]
    env.data.qvel[dof[0] + 5] = 2.0  # the first goal object turning at 2 rad/s about z
    mujoco.mj_forward(env.model, env.data)
    spinning = env.task.evaluate(env.data)
    assert not spinning.success and not spinning.conditions["assembly_at_rest"]
    env = solved(task, seed=34)
    floor = -env.model.geom("table").size[2] * 2 + 0.001  # the floor is the table's height below its top
    for n in env.task.objects:  # rigidly: 1 m aside (beyond the table's edge) and down to the floor
        pose = body_pose(env.data, env.task.body_id[n])
        pose[:3, 3] += [0.0, 1.0, floor]
        env.task.place(env.data, n, pose)
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)
    settle(env, 0.5)
    grounded = env.task.evaluate(env.data)
    assert not grounded.success and not grounded.conditions["on_table"], grounded.conditions


def _moved(task: str, name: str, shift=(0.0, 0.0, 0.0), frame: str | None = None, rot=None):
    """The task's constructed solved state with object `name` moved by `shift` [m] (in the
    frame of body `frame`, world if None) and optionally turned to `rot`: interpenetrating on
    purpose, so the goal's own tests are asked directly."""
    from stair_bench.geometry import body_pose

    env = state_env(task)
    env.reset(seed=41)
    env.task.construct(env.data, "solved")
    mujoco.mj_forward(env.model, env.data)
    pose = body_pose(env.data, env.task.body_id[name])
    axes = np.eye(3) if frame is None else body_pose(env.data, env.task.body_id[frame])[:3, :3]
    pose[:3, 3] += axes @ np.asarray(shift)
    if rot is not None:
        pose[:3, :3] = axes @ rot
    env.task.place(env.data, name, pose)
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)
    return env


def test_the_coin_counts_inside_only_with_all_of_it_inside():
    """A coin's centre inside the safe is not the coin inside: one standing face-on to a side
    wall with its centre 2 mm from it pokes through, one lying in the floor slab is sunk in it."""
    from stair_bench.tasks.coin_into_safe import COIN_R, SAFE_H, SAFE_HALF, WALL

    inner_x = SAFE_HALF[0] - WALL
    upright_face_y = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # upright, its axis along safe y
    # in the safe's frame: the safe's origin is its floor's underside centre
    wall = _moved("coin_into_safe", "coin", frame="safe", rot=upright_face_y)
    from stair_bench.geometry import body_pose

    safe = body_pose(wall.data, wall.task.body_id["safe"])

    def put(env, local, rot):
        pose = np.eye(4)
        pose[:3, :3] = safe[:3, :3] @ rot
        pose[:3, 3] = safe[:3, :3] @ np.asarray(local) + safe[:3, 3]
        env.task.place(env.data, "coin", pose)
        env.data.qvel[:] = 0
        mujoco.mj_forward(env.model, env.data)
        return env.task.goal_conditions(env.data)["inside"]

    assert put(wall, [0.0, 0.0, SAFE_H / 2], upright_face_y)  # in the middle: inside
    assert not put(wall, [inner_x - 0.002, 0.0, SAFE_H / 2], upright_face_y)  # through the wall
    assert not put(wall, [0.0, 0.0, WALL / 2], np.eye(3))  # flat, in the floor slab
    assert put(wall, [0.0, 0.0, WALL + 0.0012], np.eye(3))  # flat on the floor
    assert not put(wall, [0.0, 0.0, SAFE_H - COIN_R], upright_face_y)  # its top up in the lid


def test_a_cap_off_the_pens_axis_by_more_than_the_bore_allows_is_not_on_it():
    """The pen fits the bore within 0.6 mm: a cap whose mouth sits 3 mm off the pen's axis at
    full depth cannot be on it, whatever its overlap along the axis."""
    on = _moved("insert_pen_cap", "cap")
    assert on.task.goal_conditions(on.data)["overlap"]
    off = _moved("insert_pen_cap", "cap", shift=(0.003, 0.0, 0.0), frame="pen")
    assert not off.task.goal_conditions(off.data)["overlap"] and off.task._overlap(off.data) == 0.0


@pytest.mark.parametrize(("shift", "why"), [((0.0, 0.0, -0.05), "through the vase's floor"),
                                            ((0.004, 0.0, 0.0), "4 mm off in a bore that leaves 2.5 mm")])  # fmt: skip
def test_a_stem_through_the_floor_or_wider_than_the_bore_allows_is_not_inserted(shift, why):
    ok = _moved("insert_flowers", "flower")
    assert ok.task.goal_conditions(ok.data)["inserted"]
    bad = _moved("insert_flowers", "flower", shift=shift, frame="vase")
    assert not bad.task.goal_conditions(bad.data)["inserted"], why
