"""Running a styled plan in the env and recording what a dataset needs, frame by frame.

Frame t holds the observation and simulator state before action t. Its phase label is the
task's alignment test on that state (so alpha is measured, not declared by the script), its
key conditions are the task's, and a key moment is a frame where one of them flips.
Objects move only through the arms: the demonstrator reads object poses to plan, and sends
joint targets; it never sets simulator state during an episode.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import mujoco
import numpy as np

from stair_bench.demos.ik import DualArmIK
from stair_bench.demos.servo import TcpServo
from stair_bench.demos.styles import Style
from stair_bench.env import StairBenchEnv
from stair_bench.robot import ARM_SIDES, CAMERAS
from stair_bench.tasks.plan import HZ, Segment, travel

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # everything mj_step integrates: exact replay
#: What a (task, style, seed) demonstration is, as a number: bumped whenever a change alters what
#: one records (1: to 2026-12-18; 2: the deliberate style's offsets come from the carry; 3: an
#: episode ends at a success that also asks the goal to rest over the table, with the lock's pin
#: watched through the turn). Files record it, so a file of another version is other data,
#: refused rather than mixed in.
DEMONSTRATOR_VERSION = 3
SETTLE_AFTER_PLAN = 1.5  # [s] the plan done, how long to wait for success before calling it failed


class _EpisodeOver(Exception):
    """Raised from inside a move when the env reports success or the step budget is spent."""


@dataclasses.dataclass
class Demo:
    """One recorded episode: per-frame arrays (length T) and what it was."""

    task: str
    style: str
    seed: int
    success: bool
    offset: bool  # a deliberate episode whose carry ended off target
    #: obs/<key>, actions, phase, key_conditions, key_moment, pose_error, states; with a DART style,
    #: actions are its labels and executed_actions what was sent to the env
    frames: dict[str, np.ndarray]
    key_names: tuple[str, ...]
    final_state: np.ndarray
    attempt: int = 0  # retries before this seed (set by the generator)
    index: int = 0  # the generator's demo slot that drew this seed

    @property
    def length(self) -> int:
        return len(self.frames["actions"])


def demo_env(task: str, images: bool, image_size: int, cameras: tuple[str, ...] = CAMERAS) -> StairBenchEnv:
    """One env per (task, observation kind) per process: building one costs ~0.5 s."""
    return _demo_env(task, bool(images), int(image_size), tuple(cameras))


@functools.cache
def _demo_env(task: str, images: bool, image_size: int, cameras: tuple[str, ...]) -> StairBenchEnv:
    # every demo records the privileged state (the state track's observation) beside its images
    return StairBenchEnv(task, obs_mode="rgb+state" if images else "state", image_size=image_size, cameras=cameras)


@functools.cache
def _shared_ik() -> DualArmIK:
    return DualArmIK()


def max_demo_steps(env: StairBenchEnv) -> int:
    """Step budget of a demonstration: three times the task's evaluation horizon."""
    return 3 * env.task.max_episode_steps


class _Recorder:
    def __init__(self, env: StairBenchEnv, limit: int) -> None:
        self.env, self.limit = env, limit
        self.model, self.data, self.task = env.model, env.data, env.task
        self.rows: dict[str, list] = {}
        self.actions: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []  # the corrective controller's, where it differs (deliberate_dart)
        self.success = False
        self._state = np.empty(mujoco.mj_stateSize(self.model, STATE_SPEC))

    def frame(self, obs: dict[str, np.ndarray]) -> None:
        rows, data = self.rows, self.data
        for key, value in obs.items():
            rows.setdefault(f"obs/{key.removesuffix('_image')}", []).append(value)
        mujoco.mj_getState(self.model, data, self._state, STATE_SPEC)
        rows.setdefault("states", []).append(self._state.copy())
        rows.setdefault("phase", []).append(self.task.in_alignment(data))
        rows.setdefault("key_conditions", []).append(list(self.task.key_conditions(data).values()))
        rows.setdefault("pose_error", []).append(self.task.pose_error(data))

    def step(self, action: np.ndarray, result, label: np.ndarray | None = None) -> None:
        obs, _, terminated, _, info = result
        self.actions.append(action.copy())
        self.labels.append(action.copy() if label is None else label.copy())
        if terminated:
            self.success = bool(info["is_success"])
            raise _EpisodeOver
        if len(self.actions) >= self.limit:
            raise _EpisodeOver
        self.frame(obs)


def move_steps(seg: Segment, distance: float) -> int:
    """Control steps a segment's move of `distance` [m] takes: at its speed, or as Fitts' law
    times it (MT = a + b log2(D / W + 1))."""
    if seg.fitts is None:
        return math.ceil(distance / seg.speed * HZ)
    a, b, width = seg.fitts
    return math.ceil((a + b * math.log2(distance / width + 1.0)) * HZ)


def execute(servo: TcpServo, seg: Segment) -> None:
    """Run one segment: the move at its speed, then its pause."""
    for side in ARM_SIDES:
        if seg.track is not None and seg.track.side == side:
            servo.track(seg.track, seg.axis)
        elif side in seg.targets:
            servo.untrack(side)
    servo.set_gripper(seg.gripper)
    servo.nominal_targets = seg.nominal
    if seg.targets:
        steps = move_steps(seg, travel(servo.commanded, seg.targets))
        if steps:
            servo.move(seg.targets, steps, smooth="minimum_jerk" if seg.fitts else seg.smooth)
    pause = round(seg.pause * HZ)
    if pause:
        servo.hold(pause)


def record(
    task: str,
    style: Style,
    seed: int,
    images: bool = True,
    image_size: int = 128,
    trace: list[tuple[int, str, tuple[str, ...]]] | None = None,
    cameras: tuple[str, ...] = CAMERAS,
) -> Demo:
    """One demonstration of `task` in `style` from env seed `seed` (the style's own choices
    are drawn from the same seed, so a demo is a function of (task, style, seed)). With
    `trace`, each executed segment appends (its first frame, its name, the arms it commands):
    which part of the plan a frame belongs to, for tests and tools."""
    env = demo_env(task, images, image_size, tuple(cameras))
    obs, _ = env.reset(seed=seed)
    rec = _Recorder(env, max_demo_steps(env))
    rec.frame(obs)
    servo = TcpServo(env, ik=_shared_ik())
    servo.on_step = lambda action, result: rec.step(action, result, servo.label)
    episode = style.episode(np.random.default_rng([seed, 7]), env.data)
    try:
        for seg in env.task.plan(env.data):
            for styled in episode.apply(seg):
                if trace is not None:
                    trace.append((len(rec.actions), styled.name, tuple(sorted({*styled.targets, *styled.gripper}))))
                execute(servo, styled)
        servo.hold(round(SETTLE_AFTER_PLAN * HZ))
    except _EpisodeOver:
        pass
    n = len(rec.actions)  # a plan that ran out records one frame more than it has actions
    frames = {key: np.asarray(values[:n]) for key, values in rec.rows.items()}
    frames["actions"] = np.asarray(rec.actions, dtype=np.float32)
    if style.dart:  # train on the labels by default; what was executed stays beside them
        frames["executed_actions"] = frames["actions"]
        frames["actions"] = np.asarray(rec.labels, dtype=np.float32)
    frames["phase"] = frames["phase"].astype(np.uint8)
    keys = frames["key_conditions"].astype(np.uint8)
    frames["key_conditions"] = keys
    moment = np.zeros(len(keys), np.uint8)
    moment[1:] = (keys[1:] != keys[:-1]).any(axis=1)
    frames["key_moment"] = moment
    final = np.empty(mujoco.mj_stateSize(env.model, STATE_SPEC))
    mujoco.mj_getState(env.model, env.data, final, STATE_SPEC)
    return Demo(
        task=env.task.name,
        style=style.name,
        seed=seed,
        success=rec.success,
        offset=episode.offset,
        frames=frames,
        key_names=tuple(env.task.key_conditions(env.data)),
        final_state=final,
    )


def replay_states(task: str, seed: int, actions: np.ndarray) -> np.ndarray:
    """The simulator states (before each action) that replaying `actions` from `seed` visits."""
    env = demo_env(task, False, 128)
    env.reset(seed=seed)
    out = np.empty((len(actions), mujoco.mj_stateSize(env.model, STATE_SPEC)))
    for t, action in enumerate(actions):
        mujoco.mj_getState(env.model, env.data, out[t], STATE_SPEC)
        env.step(action)
    return out
