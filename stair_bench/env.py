"""The gymnasium env shared by every task: spaces, stepping at 30 Hz, cameras, rendering.

Action: 14-D absolute joint-position targets, (6 joints + gripper) for the left arm then the
right, in the actuators' units (joint angles [rad]; gripper = one finger's slide [m],
0 = closed, 0.035 = fully open), as the real PiPER and ALOHA-style datasets record them.
Observation: `qpos` (the same 14 coordinates, measured), `gripper_width` (2, [m]) and, with
obs_mode="rgb", one uint8 image per camera under `<camera>_image`; with obs_mode="state", the
task's privileged state under `state` (float32, fixed size per task): slots of 9 numbers, a
world position [m] and the first two columns of the rotation matrix (the continuous 6-D
rotation of Zhou et al. 2019), in the order of `state_layout`: the left and the right TCP, each
of the task's objects (`Task.objects`), the target pose of the held object
(`Task.target_pose`) and, where the task has them, its scalars (`Task.scalar_names`, zero-padded
to 9). obs_mode="rgb+state" gives both (what demo recording uses).
`info` carries `is_success` every step plus privileged state for tools: the task's
sub-conditions, TCP positions and object poses. A physics blow-up (MuJoCo's instability
warnings: NaN, Inf or huge positions, velocities or accelerations, after which MuJoCo resets
the data itself) ends the episode as a failure, with `info["physics_error"]` naming the
warning; no success is reported in that step or after it.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar, Literal

import gymnasium as gym
import mujoco
import numpy as np

from stair_bench.errors import ConfigError, DisplayError, ShapeError, StairBenchError
from stair_bench.geometry import POSE_SLOT
from stair_bench.rendering import CameraRig
from stair_bench.robot import ARM_SIDES, CAMERAS, CONTROL_HZ, GRIPPER_INDEX, DualArm, RenderQuality, build_platform_spec
from stair_bench.tasks import Evaluation, Task, get_task
from stair_bench.tasks.base import INSTABILITY
from stair_bench.values import image_size

ObsMode = Literal["rgb", "state", "rgb+state"]
OBS_MODES = ("rgb", "state", "rgb+state")
#: What a step's lazily read conditions save of its state: everything mj_step integrates.
SNAPSHOT = mujoco.mjtState.mjSTATE_INTEGRATION
STATE_SLOT = POSE_SLOT  # position (3) + a rotation's first two columns (6)
#: where a row-major 3x3 matrix (MuJoCo's xmat) keeps its first two columns, in pose_slot's order
ROT6D = np.array([0, 3, 6, 1, 4, 7])
NO_DISPLAY = (
    "no display found (DISPLAY is unset): the interactive viewer needs a desktop session. "
    "Use render_mode='rgb_array' or `stair-bench video` to record a clip instead."
)
ACTION_DIM = 14


def _image_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    # the offscreen framebuffer (robot.add_stage) bounds it
    return image_size(size, 8, MAX_IMAGE_W, MAX_IMAGE_H)


MAX_IMAGE_W, MAX_IMAGE_H = 1280, 720


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def make_gym_env(**kwargs: Any) -> StairBenchEnv:
    """`gymnasium.make`'s entry point for StairBench/<Task>-v0. A function, not the class: given
    a class whose metadata lacks "human" (no display here), gymnasium wraps the env in its
    HumanRendering window instead, which fails only at reset asking for pygame; through this
    function `render_mode="human"` reaches the env, which says there is no display."""
    return StairBenchEnv(**kwargs)


def state_layout(task: type[Task]) -> tuple[str, ...]:
    """The slots of a task's `state` observation, in order (each STATE_SLOT numbers)."""
    return ("left_tcp", "right_tcp", *task.objects, "target", *(("scalars",) if task.scalar_names else ()))


class StairBenchEnv(gym.Env):
    # "human" (MuJoCo's viewer) is offered only where a display exists.
    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array", *(["human"] if has_display() else [])],
        "render_fps": CONTROL_HZ,
    }

    def __init__(
        self,
        task: str | type[Task] = "lift_block",
        obs_mode: ObsMode = "rgb",
        image_size: int | tuple[int, int] = 128,
        cameras: tuple[str, ...] = CAMERAS,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (360, 640),
        render_quality: RenderQuality = "fast",
        terminate_on_success: bool = True,
    ) -> None:
        """
        Args:
            task: a registered task name ("lift_block", "InsertPenCap", ...) or Task class.
            obs_mode: "rgb" for camera images plus proprioception, "state" for proprioception plus
                the task's privileged state (no images), "rgb+state" for both.
            image_size: policy image size in pixels, an int (square) or (height, width).
            cameras: which of the platform's cameras to observe.
            render_mode: "rgb_array" (primary camera frames for videos) or "human" (viewer).
            render_size: (height, width) of `render()` frames; the paper's cameras are 360x640.
            render_quality: "fast" (decimated merged meshes) or "full" (Menagerie's meshes).
            terminate_on_success: end the episode at the first successful step.
        """
        task_cls = get_task(task) if isinstance(task, str) else task
        if obs_mode not in OBS_MODES:
            raise ConfigError(f"obs_mode must be one of {list(OBS_MODES)}, got {obs_mode!r}")
        if render_mode == "human" and not has_display():
            raise DisplayError(NO_DISPLAY)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ConfigError(f"unknown camera(s) {unknown}; the platform has {list(CAMERAS)}")
        self.task = task_cls()
        self.obs_mode = obs_mode
        self.cameras = tuple(cameras)
        self.image_hw = _image_hw(image_size)
        self.render_mode = render_mode
        self.render_hw = _image_hw(render_size)
        self.terminate_on_success = terminate_on_success
        self.substeps = task_cls.physics_substeps
        self.physics_error: str | None = None  # set by a blow-up until the next reset

        spec = build_platform_spec(render_quality, timestep=task_cls.timestep())
        self.task.build(spec)
        try:
            self.model = spec.compile()
        except ValueError as e:
            raise StairBenchError(f"task {task_cls.name!r} does not compile: {e}") from None
        self.data = mujoco.MjData(self.model)
        self.robot = DualArm(self.model)
        self.task.bind(self.model, self.robot)
        self._act = self.robot.actuator_ids
        self._tcp_sites = np.array([self.robot.tcp_site[s] for s in ARM_SIDES])
        self._object_ids = np.array(list(self.task.body_id.values()), dtype=int)
        self._n_slots = len(self.state_layout)
        self._warnings = self.data.warning.number  # a view of MuJoCo's warning counters
        self._primed = b""  # the state whose first half-step (mj_step1) has run: see _advance
        self._scratch: mujoco.MjData | None = None  # where lazily read step conditions are worked out

        self.action_space = gym.spaces.Box(
            self.robot.ctrl_low.astype(np.float32), self.robot.ctrl_high.astype(np.float32), dtype=np.float32
        )
        obs_spaces: dict[str, gym.Space] = {
            "qpos": gym.spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32),
            "gripper_width": gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
        }
        self.images = obs_mode in ("rgb", "rgb+state")
        self.privileged = obs_mode in ("state", "rgb+state")
        if self.images:
            for cam in self.cameras:
                obs_spaces[f"{cam}_image"] = gym.spaces.Box(0, 255, (*self.image_hw, 3), np.uint8)
        if self.privileged:
            obs_spaces["state"] = gym.spaces.Box(-np.inf, np.inf, (STATE_SLOT * len(self.state_layout),), np.float32)
        self.observation_space = gym.spaces.Dict(obs_spaces)
        self._rig: CameraRig | None = None
        self._render_rig: CameraRig | None = None
        self._viewer = None

    # --- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)  # also clears the warning counters
        self.physics_error = None
        self.data.qpos[self.robot.qpos_adr] = self.robot.home_ctrl
        self.data.ctrl[self._act] = self.robot.home_ctrl
        self.task.begin_episode()
        self.task.initialize_episode(self.data, self.np_random)
        mujoco.mj_forward(self.model, self.data)
        settle = round(self.task.settle_time / self.model.opt.timestep)
        if settle:
            mujoco.mj_step(self.model, self.data, nstep=settle)
            self.data.time = 0.0
            mujoco.mj_forward(self.model, self.data)
        self._primed = self._state_key()
        evaluation = self.task.evaluate(self.data)
        return self._observation(), self._info(evaluation)

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ShapeError(
                f"Action dimension mismatch. Expected ({ACTION_DIM},): 6 joint targets + 1 gripper per arm, "
                f"left then right; found {action.shape}."
            )
        if not math.isfinite(action.sum()):
            raise ShapeError(f"Action contains NaN or infinite values: {action}")
        # Out-of-range targets are clipped to the actuators' ranges, as the hardware does.
        self.data.ctrl[self._act] = np.minimum(np.maximum(action, self.robot.ctrl_low), self.robot.ctrl_high)
        self._advance()
        if self.physics_error is None and any(self._warnings[i] for i in INSTABILITY):
            self.physics_error = "; ".join(n for i, n in INSTABILITY.items() if self._warnings[i])
        if self.physics_error is not None:  # a failure, whatever the reset state looks like
            evaluation = Evaluation(False, {"physics_ok": False})
            info = {**self._info(evaluation), "physics_error": self.physics_error}
            return self._observation(), 0.0, True, False, info
        # the success alone stops at the first failing condition; the named conditions are
        # worked out from a copy of this state if and when info["conditions"] is read
        success = self.task.succeeds(self.data)
        evaluation = Evaluation(success, StepConditions(self))
        terminated = success and self.terminate_on_success
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(evaluation.success), terminated, False, self._info(evaluation)

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            if self._render_rig is None:
                self._render_rig = CameraRig(self.model, *self.render_hw, shadows=True)
            return self._render_rig.render(self.data, "primary")
        if self.render_mode == "human":
            if self._viewer is None:
                self._viewer = launch_viewer(self.model, self.data)
            self._viewer.sync()
        return None

    def close(self) -> None:
        for rig in (self._rig, self._render_rig):
            if rig is not None:
                rig.close()
        self._rig = self._render_rig = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    # --- stepping --------------------------------------------------------------------------
    def _advance(self) -> None:
        """One control step of physics, `substeps` mj_steps, ending with `mj_step1` of the new
        state: its positions, contacts and velocities, which the observation, the success
        tests and the next step's first mj_step all need. So the next step starts at
        `mj_step2` (actuation, the constraint solver, integration) and no stage runs twice:
        the trajectory is bit-identical to plain mj_steps, one forward pass cheaper per
        control step. A state changed from outside since then (a restored hand-over, a
        constructed state) is told by its qpos and qvel, and starts with a full mj_step."""
        model, data = self.model, self.data
        if self._primed == self._state_key():
            mujoco.mj_step2(model, data)
        else:
            mujoco.mj_step(model, data)
        if self.task.watches(data):  # a transient could defeat a mechanism: check each substep
            self.task.watch(data)
            for _ in range(self.substeps - 1):
                mujoco.mj_step(model, data)
                self.task.watch(data)
        else:
            mujoco.mj_step(model, data, nstep=self.substeps - 1)
        mujoco.mj_step1(model, data)
        self._primed = self._state_key()

    def _state_key(self) -> bytes:
        data = self.data
        key = data.qpos.tobytes() + data.qvel.tobytes()
        if self.model.nmocap:
            key += data.mocap_pos.tobytes() + data.mocap_quat.tobytes()
        return key

    def conditions_at(self, state: np.ndarray, latched: dict[str, bool]) -> dict[str, bool]:
        """The task's named conditions of a state saved with `mj_getState(SNAPSHOT)`, given the
        episode's latch record at that state: worked out on a scratch copy of the data, so the
        live episode is not touched."""
        if self._scratch is None:
            self._scratch = mujoco.MjData(self.model)
        scratch = self._scratch
        mujoco.mj_setState(self.model, scratch, state, SNAPSHOT)
        mujoco.mj_fwdPosition(self.model, scratch)
        mujoco.mj_fwdVelocity(self.model, scratch)
        if not self.task.sound(scratch):
            return {"physics_ok": False}
        return self.task.verdict(scratch, latched).conditions

    # --- helpers -------------------------------------------------------------------------------
    def render_camera(self, camera: str, segmentation: bool = False) -> np.ndarray:
        """One policy camera at the observation size (lazily creates the renderer)."""
        if self._rig is None:
            self._rig = CameraRig(self.model, *self.image_hw, shadows=False)
        return self._rig.render(self.data, camera, segmentation)

    @property
    def state_layout(self) -> tuple[str, ...]:
        """The slots of the `state` observation, in order (each STATE_SLOT numbers)."""
        return state_layout(type(self.task))

    def privileged_state(self) -> np.ndarray:
        """The `state` observation of the current simulator state (see the module docstring)."""
        data, n_sites = self.data, len(self._tcp_sites)
        # one gather per kind of pose, not a slot at a time: this runs every control step
        out = np.zeros((self._n_slots, STATE_SLOT))
        poses = out[: n_sites + len(self._object_ids) + 1]
        poses[:n_sites, :3] = data.site_xpos[self._tcp_sites]
        poses[:n_sites, 3:] = data.site_xmat[self._tcp_sites][:, ROT6D]
        poses[n_sites:-1, :3] = data.xpos[self._object_ids]
        poses[n_sites:-1, 3:] = data.xmat[self._object_ids][:, ROT6D]
        target = self.task.target_pose(data)
        poses[-1, :3] = target[:3, 3]
        poses[-1, 3:] = target[:3, :2].T.reshape(-1)  # pose_slot's order: the first column, then the second
        if self.task.scalar_names:
            out[-1, : len(self.task.scalar_names)] = self.task.state_scalars(data)
        return out.reshape(-1).astype(np.float32)

    def observation(self) -> dict[str, np.ndarray]:
        """The observation of the current state, for a state set from outside (a restored
        hand-over) where no `step` returned one."""
        return self._observation()

    def _observation(self) -> dict[str, np.ndarray]:
        qpos = self.data.qpos[self.robot.qpos_adr].astype(np.float32)
        obs = {"qpos": qpos, "gripper_width": 2.0 * qpos[GRIPPER_INDEX]}
        if self.images:
            for cam in self.cameras:
                obs[f"{cam}_image"] = self.render_camera(cam)
        if self.privileged:
            obs["state"] = self.privileged_state()
        return obs

    def _info(self, evaluation) -> dict[str, Any]:
        return {
            "is_success": evaluation.success,
            "conditions": evaluation.conditions,
            "tcp_pos": self.data.site_xpos[self._tcp_sites].copy(),
            "object_poses": self.task.object_poses(self.data),
        }


class StepConditions(Mapping):
    """`info["conditions"]` of one step: the task's named success conditions, worked out
    when first read. A control step needs only the success, which stops at the first
    condition that fails (`Task.succeeds`); this mapping saves the step's state (a few array
    copies) and the episode's latch record, so a read after the env has moved on, or from a
    vector env's collected infos, still describes the step it came from. Pickles and copies
    as a plain dict."""

    __slots__ = ("_conditions", "_env", "_latched", "_state")

    def __init__(self, env: StairBenchEnv) -> None:
        self._env = env
        self._state = np.empty(mujoco.mj_stateSize(env.model, SNAPSHOT))
        mujoco.mj_getState(env.model, env.data, self._state, SNAPSHOT)
        self._latched = env.task.latches()
        self._conditions: dict[str, bool] | None = None

    def _worked_out(self) -> dict[str, bool]:
        if self._conditions is None:
            self._conditions = self._env.conditions_at(self._state, self._latched)
        return self._conditions

    def __getitem__(self, name: str) -> bool:
        return self._worked_out()[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._worked_out())

    def __len__(self) -> int:
        return len(self._worked_out())

    def __repr__(self) -> str:
        return repr(self._worked_out())

    def __reduce__(self):
        return dict, (self._worked_out(),)


def launch_viewer(model: mujoco.MjModel, data: mujoco.MjData):
    """MuJoCo's passive viewer, or a DisplayError where there is no display to show it on."""
    if not has_display():
        raise DisplayError(NO_DISPLAY)
    import mujoco.viewer

    return mujoco.viewer.launch_passive(model, data)


def capture_range(task: str) -> float:
    """A task's capture range [m]: the largest lateral offset of the held object that still goes
    in (its `Insertion.clearance` in the scene of seed 0)."""
    env = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=0)
    clearance = env.task.insertion(env.data).clearance
    env.close()
    return float(clearance)


# What gymnasium reads before it calls the entry point: "human" is listed so that it is passed
# through (the env refuses it where there is no display), "rgb_array" so that gymnasium wraps
# the "_list" modes (RenderCollection) itself.
make_gym_env.metadata = {**StairBenchEnv.metadata, "render_modes": ["rgb_array", "human"]}  # type: ignore[attr-defined]
