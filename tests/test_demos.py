"""Scripted demonstrators: both styles solve every task, differ as the paper's do, and replay."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from stair_bench.demos.demonstrator import STATE_SPEC, demo_env, record, replay_states
from stair_bench.demos.styles import get_style
from tests.task_helpers import PAPER_TASKS

FAST = ["stack_bowls", "stack_lego"]  # quickest scripted demos; the others run with -m slow


@functools.cache
def traced(task: str, style: str, seed: int):
    """A demo and its trace of segments, recorded once per test session."""
    trace: list = []
    return record(task, get_style(style), seed, images=False, trace=trace), trace


def demo(task: str, style: str, seed: int):
    return traced(task, style, seed)[0]


def _offset_seeds(n: int) -> list[bool]:
    """Which of seeds 0..n-1 are offset episodes of the deliberate style."""
    return [get_style("deliberate").episode(np.random.default_rng([s, 7])).offset for s in range(n)]


def _params(slow_seeds=(1,)):
    out = []
    for task in PAPER_TASKS:
        marks = () if task in FAST else (pytest.mark.slow,)
        out.append(pytest.param(task, 0, marks=marks, id=f"{task}-0"))
        out += [pytest.param(task, s, marks=(pytest.mark.slow,), id=f"{task}-{s}") for s in slow_seeds]
    return out


@pytest.mark.parametrize("style", ["fluent", "deliberate", "deliberate_human"])
@pytest.mark.parametrize(("task", "seed"), _params())
def test_both_styles_solve_the_task(task, seed, style):
    d = demo(task, style, seed)
    assert d.success, f"{task} {style} seed {seed} failed after {d.length} steps"
    env = demo_env(task, False, 128)
    assert env.task.evaluate(env.data).success  # the env's own verdict on the final state
    n = d.length
    assert d.frames["actions"].shape == (n, 14) and d.frames["states"].shape[0] == n
    assert d.frames["phase"].shape == (n,) and d.frames["pose_error"].shape == (n, 4)
    assert d.frames["key_conditions"].shape == (n, len(d.key_names))


@pytest.mark.parametrize(("task", "seed"), _params(slow_seeds=()))
def test_deliberate_spends_more_of_the_trajectory_aligning(task, seed):
    fluent, deliberate = demo(task, "fluent", seed), demo(task, "deliberate", seed)
    a_f, a_d = fluent.frames["phase"].mean(), deliberate.frames["phase"].mean()
    assert a_f < a_d
    assert deliberate.frames["phase"].sum() > 2 * fluent.frames["phase"].sum()


def test_phase_label_is_the_tasks_test_on_the_recorded_state():
    d = demo("stack_bowls", "deliberate", 0)
    env = demo_env("stack_bowls", False, 128)
    assert 0 < d.frames["phase"].sum() < d.length
    for t in np.linspace(0, d.length - 1, 25).astype(int):
        mujoco.mj_setState(env.model, env.data, d.frames["states"][t], STATE_SPEC)
        mujoco.mj_forward(env.model, env.data)
        assert bool(d.frames["phase"][t]) == env.task.in_alignment(env.data)
        assert np.allclose(d.frames["pose_error"][t], env.task.pose_error(env.data))
    # key moments are the frames where a key condition flips
    keys = d.frames["key_conditions"]
    flips = np.flatnonzero((keys[1:] != keys[:-1]).any(axis=1)) + 1
    assert np.array_equal(np.flatnonzero(d.frames["key_moment"]), flips)
    assert len(flips) >= 2  # at least grasped, then placed


def test_replaying_the_actions_reproduces_the_states_bit_exactly():
    """Nothing but the recorded actions moved anything: no state was set mid-episode."""
    d = demo("stack_lego", "deliberate", 0)
    states = replay_states("stack_lego", d.seed, d.frames["actions"])
    assert np.array_equal(states, d.frames["states"])


def test_a_demo_is_a_function_of_task_style_and_seed():
    """Not of what ran before it in the process (the IK solver and envs are reused), so a
    file's content does not depend on how demos were spread over workers."""
    a = record("stack_bowls", get_style("fluent"), 0, images=False)
    record("stack_bowls", get_style("deliberate"), 5, images=False)
    b = record("stack_bowls", get_style("fluent"), 0, images=False)
    assert np.array_equal(a.frames["actions"], b.frames["actions"])
    assert np.array_equal(a.frames["states"], b.frames["states"])


def test_deliberate_offset_episodes_come_in_off_target_then_recover():
    offsets = _offset_seeds(40)
    assert 10 < sum(offsets) < 30  # offset_prob 0.5
    seed = offsets.index(True)
    d = demo("stack_lego", "deliberate", seed)
    assert d.offset and d.success
    lateral = _lateral_in_alignment(d)
    assert lateral.max() > 0.003  # came in a few mm off
    assert lateral[-1] < 0.0025  # and seated it


def _lateral_in_alignment(d) -> np.ndarray:
    err = d.frames["pose_error"][d.frames["phase"].astype(bool)]
    return np.hypot(err[:, 0], err[:, 1])


def test_deliberate_corrections_answer_an_error_the_state_shows():
    """From the first look on, the held object never moves away from the best alignment it
    has had by more than the tracking servo's own noise (~1 mm), in position or angle: no
    side-step whose cause the state does not show. In an offset episode the offset is already
    there when the look starts (the carry ended off target). The style before 1aece1c, whose
    offsets and side-steps went in random directions from an aligned pose, fails both: state
    policies trained on it hunted around the target."""
    offsets = _offset_seeds(10)
    for offset in (True, False):
        seed = offsets.index(offset)
        d, trace = traced("stack_lego", "deliberate", seed)
        assert d.success and d.offset == offset
        look = next(frame for frame, name, _ in trace if name == "hover")
        err = d.frames["pose_error"][look:]
        lateral, angle = np.hypot(err[:, 0], err[:, 1]), np.abs(err[:, 3])
        away = float((lateral - np.minimum.accumulate(lateral)).max())
        turned = float((angle - np.minimum.accumulate(angle)).max())
        assert turned < 0.015, f"seed {seed}: turned {turned:.3f} rad away from its best alignment"
        if offset:
            assert lateral[0] > 0.003, f"seed {seed}: the offset should show at the look ({lateral[0] * 1e3:.1f} mm)"
            assert away < 0.3 * lateral[0], f"seed {seed}: moved {away * 1e3:.1f} mm away from its best alignment"
        else:
            assert away < 0.0018, f"seed {seed}: moved {away * 1e3:.1f} mm away from its best alignment"


def _still_frames(d) -> int:
    """Alignment frames in which the held object moves less than 0.05 mm: the style's dwell."""
    err = d.frames["pose_error"][d.frames["phase"].astype(bool), :3]
    return int((np.linalg.norm(np.diff(err, axis=0), axis=1) < 5e-5).sum())


def test_the_ablation_styles_each_drop_one_part_of_deliberate():
    """`deliberate_no_offset` is deliberate without its offset carries (an offset seed comes in
    on target and makes no recovery); `deliberate_no_pause` keeps the offset and the recovery and
    dwells nowhere. Both stay slow, and both finish the task."""
    seed = _offset_seeds(10).index(True)
    full = demo("stack_lego", "deliberate", seed)
    fluent = demo("stack_lego", "fluent", seed)
    names = lambda tr: {name for _, name, _ in tr}  # noqa: E731
    no_offset, trace_o = traced("stack_lego", "deliberate_no_offset", seed)
    assert no_offset.success and not no_offset.offset
    assert {"carry (off target)", "approach offset", "recover"} & names(trace_o) == set()
    assert _lateral_in_alignment(no_offset).max() < 0.003  # never came in off target
    no_pause, trace_p = traced("stack_lego", "deliberate_no_pause", seed)
    assert no_pause.success and no_pause.offset and "recover" in names(trace_p)
    assert _still_frames(no_pause) < 0.25 * _still_frames(full), (_still_frames(no_pause), _still_frames(full))
    for d in (no_offset, no_pause):
        assert d.frames["phase"].sum() > 2 * fluent.frames["phase"].sum()


def test_deliberate_dart_executes_deliberate_and_labels_toward_the_plan():
    """deliberate_dart sends the deliberate style's actions bit for bit and keeps them as
    `executed_actions`; its `actions` (the labels) differ only where an offset carry took the
    arm off its plan: one stretch, as smooth as what was executed, back to the executed action
    once the motion rejoins the plan, and much nearer the target's line than the arm was."""
    from stair_bench.demos.ik import DualArmIK
    from stair_bench.robot import arm_joints

    seed = _offset_seeds(40).index(True, 3)
    plain, dart = demo("stack_lego", "deliberate", seed), demo("stack_lego", "deliberate_dart", seed)
    executed, labels = dart.frames["executed_actions"], dart.frames["actions"]
    assert dart.offset and dart.success and np.array_equal(executed, plain.frames["actions"])
    assert "executed_actions" not in plain.frames
    off = np.flatnonzero(np.abs(labels - executed).max(axis=1) > 0)
    assert len(off) > 30 and len(off) == off[-1] - off[0] + 1 and off[-1] < len(labels) - 30
    assert np.abs(np.diff(labels, axis=0)).max() <= 1.05 * np.abs(np.diff(executed, axis=0)).max()
    ik = DualArmIK()

    def tcp(action):
        ik.set_joints(arm_joints(action))
        return ik.tcp_pose("right")[0]

    line = tcp(executed[-1])[:2]  # the brick went straight down onto its seat: the target's line
    lat_label = np.array([np.linalg.norm(tcp(labels[t])[:2] - line) for t in off])
    lat_exec = np.array([np.linalg.norm(tcp(executed[t])[:2] - line) for t in off])
    near = (lat_exec > 0.003) & (lat_exec < 0.03)  # carried off the line, close to the target
    assert near.sum() > 20
    assert np.mean(lat_label[near] < lat_exec[near]) > 0.75
    assert np.median(lat_label[near]) < 0.5 * np.median(lat_exec[near])
    straight = demo("stack_lego", "deliberate_dart", _offset_seeds(40).index(False))
    assert np.array_equal(straight.frames["actions"], straight.frames["executed_actions"])


def test_deliberate_human_has_no_scripted_offset_and_corrects_only_what_it_has_seen():
    """The careful operator: no offset carries; after every reach it holds still for at least
    its reaction delay before anything else, each correction follows such a look, and a
    correction reduces the held object's error across the approach."""
    style = get_style("deliberate_human")
    assert style.offset_prob == 0.0 and style.human is not None
    made = 0
    for seed in range(4):
        d, trace = traced("coin_into_safe", "deliberate_human", seed)
        assert d.success and not d.offset
        names = [name for _, name, _ in trace]
        for i, name in enumerate(names):
            if name == "correct":
                assert names[i - 1] == "look"
                before, after = trace[i][0], trace[i + 1][0]
                err = d.frames["pose_error"]
                made += 1
                assert np.hypot(*err[after, :2]) < np.hypot(*err[before, :2]) + 0.0005
        op = style.episode(np.random.default_rng([seed, 7])).operator
        for field in ("reaction_delay", "fitts_a", "fitts_b", "endpoint_cv", "accept", "check_pause"):
            low, high = getattr(style.human, field)
            assert low <= op[field] <= high
    assert made >= 2  # the coin's tight slot draws corrections


def test_minimum_jerk_reaches_and_fitts_timing():
    """A reach on the minimum-jerk profile peaks at 15/8 of its mean speed (Flash and Hogan);
    Fitts' law gives a tighter target a longer reach over the same distance."""
    import dataclasses

    from stair_bench.demos.demonstrator import move_steps
    from stair_bench.demos.servo import TcpServo
    from stair_bench.env import StairBenchEnv
    from stair_bench.tasks.plan import Segment, shifted

    env = StairBenchEnv("stack_bowls", obs_mode="state")
    env.reset(seed=0)
    servo = TcpServo(env)
    path = []
    servo.move({"right": shifted(servo.commanded["right"], [0.0, 0.05, 0.0])}, 60, smooth="minimum_jerk",
               callback=lambda data: path.append(servo.commanded["right"][:3, 3].copy()))  # fmt: skip
    speed = np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)
    assert speed.max() / speed.mean() == pytest.approx(15 / 8, rel=0.03)
    seg = Segment("reach", "alignment", {}, fitts=(0.1, 0.15, 0.004))
    tight = dataclasses.replace(seg, fitts=(0.1, 0.15, 0.001))
    assert move_steps(tight, 0.04) > move_steps(seg, 0.04) > move_steps(seg, 0.01)
    env.close()


def test_unknown_style_is_a_clear_error():
    from stair_bench.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match=r"Valid styles: deliberate, .*fluent"):
        get_style("fluid")
