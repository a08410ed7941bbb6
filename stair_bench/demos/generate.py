"""`stair-bench generate`: demonstrations of a task in a style, written to `DIR/<task>/<style>.h5`.

Seeds: demo slot i first tries env seed `seed + i`; a failed attempt k retries with
`seed + i + k * SEED_STRIDE`. A slot is a function of (task, style, seed, i) alone, so the file's
content does not depend on `--workers` or on where an interrupted run was resumed. Every
attempt and every failed seed is counted in the file; a slot whose `MAX_ATTEMPTS` seeds all
fail is reported and skipped, never silently dropped.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import sys
from collections.abc import Iterator
from pathlib import Path

import h5py
import mujoco
import numpy as np

from stair_bench.data.store import DemoWriter
from stair_bench.demos.demonstrator import Demo, record
from stair_bench.demos.styles import get_style
from stair_bench.robot import CAMERAS

SEED_STRIDE = 1_000_000
MAX_ATTEMPTS = 4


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
    all of them (files of every camera keep the header they always had)."""
    header = {
        "task": task,
        "style": style,
        "config": {
            "seed": seed,
            "images": images,
            "image_size": image_size,
            "max_attempts": MAX_ATTEMPTS,
            "seed_stride": SEED_STRIDE,
            "style": dataclasses.asdict(get_style(style)),
        },
    }
    if images and tuple(cameras) != CAMERAS:
        header["config"]["cameras"] = list(cameras)
    return header


def _results(jobs: list[tuple], workers: int) -> Iterator[tuple[int, Demo | None, int, list[int]]]:
    if workers <= 1:
        for job in jobs:
            yield _slot(job)
        return
    # spawn: a forked child would inherit the parent's GL and MuJoCo state.
    with mp.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap(_slot, jobs, chunksize=1)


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
    from tqdm import tqdm

    path = output_path(out, task, style)
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown or not cameras:
        from stair_bench.errors import ConfigError

        raise ConfigError(f"cameras must be some of {list(CAMERAS)}, got {list(cameras)}")
    header = generator_header(task, style, seed, images, image_size, cameras)
    writer = DemoWriter(path, header, extra={"versions": versions()})
    bar = tqdm(total=episodes, initial=min(writer.count, episodes), desc=f"{task} {style}", disable=not progress)
    try:
        while writer.count < episodes:
            need = episodes - writer.count
            jobs = [
                (task, style, seed, i, images, image_size, cameras)
                for i in range(writer.next_index, writer.next_index + need)
            ]
            for index, demo, attempts, failed in _results(jobs, workers):
                if demo is None:
                    writer.skip(index, attempts, failed)
                    tqdm.write(f"{task} {style}: slot {index} failed all {attempts} seeds {failed}; skipped")
                else:
                    writer.append(demo, attempts, failed)
                    bar.update(1)
                bar.set_postfix(attempts=writer.attempts, failed=len(writer.failed_seeds))
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted: {writer.count} demos kept in {path}; run the same command again to continue")
        raise
    bar.close()
    writer.finish()
    return path
