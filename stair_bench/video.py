"""Videos: writing frames to MP4, and the short scene clip of `stair-bench video --task`."""

from __future__ import annotations

import pathlib
from collections.abc import Iterable

import numpy as np

from stair_bench.errors import ConfigError
from stair_bench.paths import atomic_write


def write_video(path: str | pathlib.Path, frames: Iterable[np.ndarray], fps: int = 30) -> pathlib.Path:
    """Encode uint8 RGB frames as H.264 MP4; written to a temporary file, then renamed."""
    import imageio.v2 as imageio

    path = pathlib.Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"video path must end in .mp4 or .gif, got {str(path)!r}")
    frames = list(frames)
    if not frames:
        raise ConfigError("no frames to write")

    def write(tmp: pathlib.Path) -> None:
        kwargs = {"fps": fps}
        if path.suffix.lower() == ".mp4":
            kwargs.update(codec="libx264", macro_block_size=8, quality=7, format="FFMPEG")
        with imageio.get_writer(tmp, **kwargs) as writer:
            for frame in frames:
                writer.append_data(_pad_to_blocks(frame))

    atomic_write(path, write)
    return path


def write_image(path: str | pathlib.Path, image: np.ndarray) -> pathlib.Path:
    """Write one uint8 RGB frame as PNG (temporary file, then renamed)."""
    import imageio.v2 as imageio

    path = pathlib.Path(path)
    if path.suffix.lower() != ".png":
        raise ConfigError(f"a still frame is written as .png, got {str(path)!r}")
    atomic_write(path, lambda tmp: imageio.imwrite(tmp, image, format="PNG"))
    return path


def state_frame(task: str, seed: int, state: str, size: tuple[int, int] = (360, 640)) -> np.ndarray:
    """The primary camera on a task's start state ("start") or one of its constructed states
    ("solved", near misses: see `Task.constructed_states`), after 1 s of settling."""
    import mujoco

    from stair_bench.env import StairBenchEnv

    env = StairBenchEnv(task, obs_mode="state", render_mode="rgb_array", render_size=size, terminate_on_success=False)
    valid = ("start", *env.task.constructed_states)
    if state not in valid:
        env.close()
        raise ConfigError(f"task {env.task.name!r} has no state {state!r}; choose one of {list(valid)}")
    env.reset(seed=seed)
    if state != "start":
        env.task.construct(env.data, state)
        mujoco.mj_forward(env.model, env.data)
        for _ in range(30):
            env.step(env.robot.home_ctrl.astype(np.float32))
    frame = env.render()
    env.close()
    return frame


def _pad_to_blocks(frame: np.ndarray, block: int = 8) -> np.ndarray:
    """Pad with black to a multiple of the codec's macro block, instead of rescaling."""
    h, w = frame.shape[:2]
    ph, pw = -h % block, -w % block
    return np.pad(frame, ((0, ph), (0, pw), (0, 0))) if ph or pw else frame


def side_by_side(images: list[np.ndarray], height: int) -> np.ndarray:
    """Tile images in a row, each resized (nearest neighbour) to the same height."""
    tiles = []
    for img in images:
        rows = np.linspace(0, img.shape[0] - 1, height).round().astype(int)
        width = round(img.shape[1] * height / img.shape[0])
        cols = np.linspace(0, img.shape[1] - 1, width).round().astype(int)
        tiles.append(img[rows][:, cols])
    return np.concatenate(tiles, axis=1)


def scene_clip(
    task: str, seed: int, seconds: float = 3.0, size: tuple[int, int] = (360, 640), progress: bool = True
) -> list[np.ndarray]:
    """Frames of a task scene while the task's arms trace a small circle through mink IK.

    Shows the scene, its randomisation for `seed`, and all three cameras (primary view with the
    wrist views beside it); the arms do not attempt the task (the demonstrators do that).
    """
    from tqdm import tqdm

    from stair_bench.demos.ik import DualArmIK
    from stair_bench.env import StairBenchEnv
    from stair_bench.robot import GRIPPER_INDEX, arm_joints, with_arm_joints

    env = StairBenchEnv(task, obs_mode="state", render_mode="rgb_array", render_size=size)
    env.reset(seed=seed)
    ik = DualArmIK()
    home = env.robot.home_ctrl
    ik.set_joints(arm_joints(home))
    start = {side: ik.tcp_pose(side) for side in env.task.arms}
    steps = round(seconds * env.metadata["render_fps"])
    frames = []
    for t in tqdm(range(steps), desc=f"video {task}", disable=not progress):
        phase = 2 * np.pi * t / steps
        for side, (pos, rot) in start.items():
            ik.set_target(side, pos + 0.06 * np.array([np.sin(phase), np.cos(phase) - 1, -0.5 * np.sin(phase)]), rot)
        joints = ik.step(sides=env.task.arms)
        action = with_arm_joints(home, joints)
        action[GRIPPER_INDEX] = 0.035 * (0.5 + 0.5 * np.cos(phase))  # open and close the grippers
        env.step(action)
        wrists = [env.render_camera(c) for c in ("left_wrist", "right_wrist")]
        frames.append(side_by_side([env.render(), np.concatenate(wrists, axis=0)], size[0]))
    env.close()
    return frames


PHASE_COLOURS = {0: (90, 90, 90), 1: (235, 120, 20)}  # transport grey, alignment orange


def demo_frames(path: str | pathlib.Path, demo: int, height: int = 256) -> list[np.ndarray]:
    """A recorded demo's camera views side by side, over a strip that shows its phase
    (grey transport, orange alignment; white at key moments)."""
    from stair_bench.data.reader import DemoFile

    with DemoFile(path) as f:
        if not 0 <= demo < len(f):
            raise ConfigError(f"{path} holds demos 0..{len(f) - 1}, not {demo}")
        cams = [c for c in ("primary", "left_wrist", "right_wrist") if c in f.cameras]
        if not cams:
            raise ConfigError(f"{path} was generated with --no-images: there are no views to show")
        d = f.demo(demo)
    strip = max(6, height // 24)
    frames = []
    for t in range(len(d["actions"])):
        row = side_by_side([d[f"obs/{c}"][t] for c in cams], height)
        bar = np.empty((strip, row.shape[1], 3), np.uint8)
        bar[:] = (255, 255, 255) if d["key_moment"][t] else PHASE_COLOURS[int(d["phase"][t])]
        frames.append(np.concatenate([bar, row], axis=0))
    return frames


def tasks_figure(
    out: str | pathlib.Path, seed: int = 0, size: tuple[int, int] = (240, 320), progress: bool = True
) -> pathlib.Path:
    """The six paper tasks as one figure: each task's start (seed `seed`) above its solved
    state (the task's constructed "solved" state, settled), from the primary camera."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    from stair_bench.tasks import paper_tasks

    tasks = paper_tasks()
    fig, axes = plt.subplots(2, len(tasks), figsize=(2.6 * len(tasks), 4.4), squeeze=False)
    for col, cls in enumerate(tqdm(tasks, desc="tasks figure", disable=not progress)):
        for row, state in enumerate(("start", "solved")):
            ax = axes[row][col]
            ax.imshow(state_frame(cls.name, seed, state, size))
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"{cls.name}\n({cls.level})", fontsize=9)
        axes[0][0].set_ylabel("start", fontsize=9)
        axes[1][0].set_ylabel("solved", fontsize=9)
    fig.tight_layout()
    out = pathlib.Path(out)
    atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=110, format=out.suffix.lstrip(".") or "png"))
    plt.close(fig)
    return out
