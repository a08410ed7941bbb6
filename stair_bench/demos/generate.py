"""`stair-bench generate`: demonstrations of a task in a style, written to `DIR/<task>/<style>.h5`.

Seeds: demo slot i first tries env seed `seed + i`; a failed attempt k retries with
`seed + i + k * SEED_STRIDE`. A slot is a function of (task, style, seed, i) alone, so the file's
content does not depend on `--workers` or on where an interrupted run was resumed. Every
attempt and every failed seed is counted in the file; a slot whose `MAX_ATTEMPTS` seeds all
fail is reported and skipped, never silently dropped; `MAX_FAILED_SLOTS` such slots in a row
stop the run with the reason. One writer per file (its lock); a dead worker stops the run in
one line, every finished demo kept.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import h5py
import mujoco
import numpy as np

from stair_bench.data.store import DemoWriter
from stair_bench.demos.demonstrator import DEMONSTRATOR_VERSION, Demo, record
from stair_bench.demos.styles import get_style
from stair_bench.errors import StairBenchError
from stair_bench.locks import exclusive
from stair_bench.robot import CAMERAS, camera_rig_id
from stair_bench.workers import cap_workers, results

SEED_STRIDE = 1_000_000
MAX_GENERATOR_SEED = 100_000_000  # generator seeds stay below 10^8, disjoint from evaluation's 10^9 + k
MAX_ATTEMPTS = 4
MAX_FAILED_SLOTS = 5  # slots in a row whose every seed failed: the demonstrator is broken here, stop


class DemonstratorError(StairBenchError):
    """The scripted demonstrator fails slot after slot: something is wrong with the scene."""


def episode_seed(seed: int, index: int, attempt: int) -> int:
    return seed + index + attempt * SEED_STRIDE


def make_demo(
    task: str, style: str, seed: int, index: int, images: bool, image_size: int, cameras: tuple[str, ...] = CAMERAS
):
    """Slot `index`: (demo or None, attempts used, failed seeds)."""
    failed: list[int] = []
    for attempt in range(MAX_ATTEMPTS):
        s = episode_seed(seed, index, attempt)
        demo = record(task, get_style(style), s, images=images, image_size=image_size, cameras=cameras)
        if demo.success:
            demo.attempt, demo.index = attempt, index
            return demo, attempt + 1, failed
        failed.append(s)
    return None, MAX_ATTEMPTS, failed


def _slot(args) -> tuple[int, Demo | None, int, list[int]]:
    index = args[3]
    return (index, *make_demo(*args))


def versions() -> dict[str, str]:
    from stair_bench import __version__
    from stair_bench.robot import menagerie_model_id

    return {
        "stair_bench": __version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "h5py": h5py.__version__,
        "python": sys.version.split()[0],
        "menagerie_model": menagerie_model_id(),
    }


def output_path(out: str | Path, task: str, style: str) -> Path:
    return Path(out) / task / f"{style}.h5"


def style_config(style) -> dict:
    """A style's parameters as its files record them: a field added later appears only where it
    is set, so the files of the styles that came before it keep the header they had."""
    later = {"dart": False, "human": None}  # fields added after files were first written, and their defaults
    return {k: v for k, v in dataclasses.asdict(style).items() if not (k in later and v == later[k])}


def generator_header(
    task: str,
    style: str,
    seed: int = 0,
    images: bool = True,
    image_size: int = 128,
    cameras: tuple[str, ...] = CAMERAS,
) -> dict:
    """The attributes a demo file records of the generator that wrote it: a file is resumed,
    or reused for training, only where they match. `cameras` is recorded only where it is not
    all of them (files of every camera keep the header they always had); `camera_rig` where
    images are recorded (`robot.camera_rig_id`)."""
    header = {
        "task": task,
        "style": style,
        "config": {
            "seed": seed,
            "images": images,
            "image_size": image_size,
            "max_attempts": MAX_ATTEMPTS,
            "seed_stride": SEED_STRIDE,
            "style": style_config(get_style(style)),
            "demonstrator": DEMONSTRATOR_VERSION,
        },
    }
    if images and tuple(cameras) != CAMERAS:
        header["config"]["cameras"] = list(cameras)
    if images:  # where the images came from: files of another camera rig are other data
        header["config"]["camera_rig"] = camera_rig_id(tuple(cameras))
    return header


def generate(
    task: str,
    style: str,
    episodes: int,
    seed: int = 0,
    out: str | Path = "data",
    workers: int = 1,
    image_size: int = 128,
    images: bool = True,
    progress: bool = True,
    cameras: tuple[str, ...] = CAMERAS,
) -> Path:
    """Write (or complete) `out/<task>/<style>.h5` with `episodes` successful demos."""

    from stair_bench.env import _image_hw
    from stair_bench.errors import ConfigError
    from stair_bench.tasks.registry import planned_task

    task = planned_task(task).name  # only a task with a scripted plan has demonstrations
    path = output_path(out, task, style)
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown or not cameras:
        raise ConfigError(f"cameras must be some of {list(CAMERAS)}, got {list(cameras)}")
    last = episode_seed(seed, episodes - 1, MAX_ATTEMPTS - 1) if episodes > 0 else seed
    if seed < 0 or last >= MAX_GENERATOR_SEED:
        raise ConfigError(
            f"--seed must be >= 0 and keep every try below {MAX_GENERATOR_SEED:,} (the evaluation seeds start at "
            f"10^9; slot i's tries use seed + i + k x {SEED_STRIDE:,}), got {seed} with {episodes} episodes"
        )
    if images:
        _image_hw(image_size)  # a size the renderer can make, checked before anything runs
    header = generator_header(task, style, seed, images, image_size, cameras)
    with exclusive(path, "stair-bench generate") as lock:
        writer = DemoWriter(path, header, extra={"versions": versions()}, guard=lock.check)
        _fill(writer, episodes, (task, style, seed, images, image_size, cameras), workers, progress)
        writer.finish()
    return path


def _fill(writer: DemoWriter, episodes: int, job: tuple, workers: int, progress: bool) -> None:
    """Run slots until `writer` holds `episodes` demos; a kill keeps every finished one."""
    from tqdm import tqdm

    task, style = job[:2]
    bar = tqdm(total=episodes, initial=min(writer.count, episodes), desc=f"{task} {style}", disable=not progress)
    failed_in_a_row = 0
    try:
        while writer.count < episodes:
            need = episodes - writer.count
            jobs = [(*job[:3], i, *job[3:]) for i in range(writer.next_index, writer.next_index + need)]
            n = cap_workers(workers, len(jobs), "generate") if workers > 1 else 1
            for _, (index, demo, attempts, failed) in results(_slot, jobs, n, "generate", writer.kept):
                if demo is None:
                    writer.skip(index, attempts, failed)
                    tqdm.write(f"{task} {style}: slot {index} failed all {attempts} seeds {failed}; skipped")
                    failed_in_a_row += 1
                    if failed_in_a_row >= MAX_FAILED_SLOTS:
                        raise DemonstratorError(
                            f"{task} {style}: {failed_in_a_row} slots in a row failed all their seeds (the last: "
                            f"{failed}), so the demonstrator cannot do this task here; {writer.count} demos are kept "
                            f"in {writer.path}. Check the task's scene (a damaged render-mesh cache: "
                            "`stair-bench cache --clear`) and `stair-bench video --task` one seed to see why"
                        )
                else:
                    writer.append(demo, attempts, failed)
                    failed_in_a_row = 0
                    bar.update(1)
                bar.set_postfix(attempts=writer.attempts, failed=len(writer.failed_seeds))
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted: {writer.count} demos kept in {writer.path}; run the same command again to continue")
        raise
    bar.close()
