"""`stair-bench export --format lerobot`: demo files as LeRobotDataset v3 folders.

One dataset per data condition (style): every task's demos of that style, the task's
instruction as LeRobot's task. Layout (LeRobotDataset v3.0):

    meta/info.json                               fps, features, path templates, totals
    meta/stats.json                              per feature: min, max, mean, std, count
    meta/tasks.parquet                           task (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, its rows in the
                                                 data file, its span in each video, its stats
    data/chunk-000/file-NNN.parquet              one row per frame
    videos/observation.images.<cam>/chunk-000/file-NNN.mp4   the episodes' frames, back to back

Per frame: `observation.state` (the 14 joint positions, 6 joints + gripper slide per arm, then
both gripper widths), `action` (the 14 joint targets), on the state track
`observation.environment_state` (the privileged state, 8 slots of 9 numbers, zero-padded; what
a slot holds is the task's `state_layout`, stored per episode), `observation.images.<cam>`
(H.264 video), LeRobot's `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`,
and stair-bench's extras: `phase` (0 transport, 1 alignment), `key_moment`, `pose_error`
(dx, dy, dz [m], angle [rad]) and `demo.seed`. Episodes also carry `stair_bench/seed`,
`stair_bench/style`, `stair_bench/task` and `stair_bench/state_layout`.

Written as it reads (one demo in memory at a time, parquet row groups and video packets
streamed to disk) into a hidden temporary folder that is renamed into place at the end: an
interrupted export leaves no folder that looks complete. Needs the `lerobot` extra (pyarrow
and PyAV), not LeRobot itself (see docs/data.md).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stair_bench.errors import ConfigError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100  # a data file is closed and the next begun past this size
VIDEO_FILE_MB = 200
STATE_SLOTS = 8  # the privileged state padded to this many slots of 9 (as the state track does)
VIDEO_CODEC = "h264"
VIDEO_CRF = 0  # lossless x264: what is left is the RGB <-> YUV 4:4:4 rounding (measured: mean 0.2, max 2 of 255)
VIDEO_GOP = 2  # a key frame every 2 frames: random access for training, as LeRobot records


def _require() -> tuple[Any, Any, Any]:
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ConfigError(
            f'export --format lerobot needs pyarrow and PyAV ({e.name} is missing): pip install -e ".[lerobot]"'
        ) from None
    return pa, pq, av


def joint_names() -> list[str]:
    from stair_bench.robot import ARM_JOINTS, ARM_SIDES

    return [f"{side}_{j}" for side in ARM_SIDES for j in (*ARM_JOINTS, "gripper")]


def state_names() -> list[str]:
    parts = ("x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32")
    return [f"slot{s}_{p}" for s in range(STATE_SLOTS) for p in parts]


def _frames(demo: dict[str, np.ndarray], state: bool) -> dict[str, np.ndarray]:
    """A demo's per-frame features (numpy, LeRobot's names)."""
    out = {
        "observation.state": np.concatenate([demo["obs/qpos"], demo["obs/gripper_width"]], 1).astype(np.float32),
        "action": demo["actions"].astype(np.float32),
        "phase": demo["phase"].astype(np.int64),
        "key_moment": demo["key_moment"].astype(bool),
        "pose_error": demo["pose_error"].astype(np.float32),
    }
    if state:
        s = demo["obs/state"].astype(np.float32)
        out["observation.environment_state"] = np.pad(s, ((0, 0), (0, 9 * STATE_SLOTS - s.shape[1])))
    return out


def _stats(x: np.ndarray) -> dict[str, Any]:
    x = x.astype(np.float64).reshape(len(x), -1)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }


class _Pooled:
    """Running per-dimension count, sum, sum of squares, min and max (stats.json)."""

    def __init__(self) -> None:
        self.n, self.s, self.ss, self.lo, self.hi = 0, 0.0, 0.0, None, None

    def add(self, x: np.ndarray) -> None:
        x = x.astype(np.float64).reshape(len(x), -1)
        self.n += len(x)
        self.s = self.s + x.sum(0)
        self.ss = self.ss + (x**2).sum(0)
        self.lo = x.min(0) if self.lo is None else np.minimum(self.lo, x.min(0))
        self.hi = x.max(0) if self.hi is None else np.maximum(self.hi, x.max(0))

    def result(self) -> dict[str, Any]:
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.ss / self.n - mean**2, 0.0))
        return {"min": self.lo.tolist(), "max": self.hi.tolist(), "mean": mean.tolist(), "std": std.tolist(),
                "count": [self.n]}  # fmt: skip


class _Video:
    """One camera's mp4 files: frames appended episode after episode, a new file past the size."""

    def __init__(self, av, root: Path, key: str, fps: int, size: tuple[int, int]) -> None:
        self.av, self.root, self.key, self.fps, self.size = av, root, key, fps, size
        self.file_index, self.frames, self.container, self.stream = -1, 0, None, None

    def path(self, file_index: int) -> Path:
        return self.root / "videos" / self.key / "chunk-000" / f"file-{file_index:03d}.mp4"

    def _open(self) -> None:
        self.close()
        self.file_index += 1
        path = self.path(self.file_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = self.av.open(str(path), "w")
        stream = self.container.add_stream("libx264", rate=self.fps)
        stream.width, stream.height = self.size[1], self.size[0]
        stream.pix_fmt = "yuv444p"  # no chroma subsampling: small frames keep their colours
        stream.options = {"crf": str(VIDEO_CRF), "g": str(VIDEO_GOP), "bf": "0"}
        self.stream, self.frames = stream, 0

    def episode(self, images: np.ndarray) -> tuple[int, float, float]:
        """Append an episode's frames (T, H, W, 3) uint8; returns (file index, from, to) [s]."""
        if self.container is None or self.path(self.file_index).stat().st_size > VIDEO_FILE_MB * 2**20:
            self._open()
        start = self.frames
        for img in images:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1
        return self.file_index, start / self.fps, self.frames / self.fps

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None


def _fixed(pa, values: np.ndarray):
    """(N, D) numbers as a fixed-size list column (LeRobot's vector features)."""
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _pandas_index_metadata(index: str, columns: list[tuple[str, str]]) -> dict[bytes, bytes]:
    """Schema metadata that makes pandas (LeRobot reads tasks.parquet with it) restore `index`
    as the frame's index."""
    meta = {
        "index_columns": [index],
        "column_indexes": [],
        "columns": [
            {
                "name": n,
                "field_name": n,
                "pandas_type": t,
                "numpy_type": "object" if t == "unicode" else t,
                "metadata": None,
            }
            for n, t in columns
        ],
        "creator": {"library": "pyarrow", "version": "stair-bench"},
        "pandas_version": "2.2.0",
    }
    return {b"pandas": json.dumps(meta).encode()}


def export_lerobot(
    files: Sequence[str | os.PathLike], out: str | os.PathLike, fps: int | None = None, progress: bool = True
) -> list[Path]:
    """Write one LeRobotDataset v3 folder per style found in `files` under `out/<style>`;
    returns them. Refuses to overwrite a finished dataset."""
    from stair_bench.data.reader import DemoFile

    pa, pq, av = _require()
    from stair_bench.robot import CONTROL_HZ

    if fps is not None and fps != CONTROL_HZ:
        raise ConfigError(
            f"--fps {fps}: the demos are recorded at {CONTROL_HZ} Hz (one frame per control step); "
            "export them at that rate (resampling would change the actions' meaning)"
        )
    fps = CONTROL_HZ
    by_style: dict[str, list[Path]] = {}
    for f in files:
        with DemoFile(f) as d:
            by_style.setdefault(d.style, []).append(Path(f))
    out = Path(out)
    made = not out.exists()
    written = []
    try:
        for style, paths in sorted(by_style.items()):
            target = out / style
            if (target / "meta" / "info.json").exists():
                raise ConfigError(f"{target} already holds a dataset; remove it or pass another --out")
            written.append(_export_style(pa, pq, av, style, paths, target, fps, progress))
    except BaseException:
        if made and out.is_dir() and not any(out.iterdir()):  # a failed first export leaves no empty --out
            out.rmdir()
        raise
    return written


def _export_style(pa, pq, av, style: str, paths: list[Path], target: Path, fps: int, progress: bool) -> Path:
    """Write the dataset into a hidden partial folder, then rename it onto `target`."""
    target.parent.mkdir(parents=True, exist_ok=True)
    for stale in target.parent.glob(f".{target.name}.partial-*"):  # left by a killed export
        if not _alive(stale.name.rsplit("-", 1)[-1]):
            shutil.rmtree(stale, ignore_errors=True)
    tmp = target.parent / f".{target.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    try:
        _write_dataset(pa, pq, av, style, paths, tmp, fps, progress)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:  # a rename onto a missing or empty folder: never onto another export's finished dataset
        os.rename(tmp, target)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if (target / "meta" / "info.json").exists():
            raise ConfigError(
                f"{target}: another export finished a dataset there while this one ran; it is kept as it is "
                "(remove it and export again to replace it, or pass another --out)"
            ) from None
        raise ConfigError(f"{target} exists and is not a dataset; remove it or pass another --out") from None
    return target


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True


def _write_dataset(pa, pq, av, style: str, paths: list[Path], tmp: Path, fps: int, progress: bool) -> None:
    from tqdm import tqdm

    from stair_bench.data.reader import DemoFile
    from stair_bench.env import state_layout
    from stair_bench.tasks import get_task

    cams, has_state, shape = None, None, None
    for p in paths:  # one layout across the files of a dataset
        with DemoFile(p) as f:
            first = f.demo(0, images=False) if len(f) else {}
            mine = (f.cameras, "obs/state" in first)
            if cams is None:
                cams, has_state = mine
                shape = f.groups[0]["obs"][cams[0]].shape[1:3] if cams and len(f) else None
            elif mine != (cams, has_state):
                raise ConfigError(f"{p}: cameras/state {mine} differ from the other files' {(cams, has_state)}")
    tasks: list[str] = []
    videos = {c: _Video(av, tmp, f"observation.images.{c}", fps, shape) for c in cams}
    pooled: dict[str, _Pooled] = {}
    episodes: list[dict[str, Any]] = []
    writer, data_file, index = None, -1, 0
    total = 0
    for p in paths:
        with DemoFile(p) as f:
            total += len(f)
    bar = tqdm(total=total, desc=f"export {style}", disable=not progress)
    try:
        for p in paths:
            with DemoFile(p) as f:
                task = get_task(f.task)
                if task.instruction not in tasks:
                    tasks.append(task.instruction)
                layout = list(state_layout(task)) if has_state else []
                for i in range(len(f)):
                    demo, info = f.demo(i, images=False), f.info(i)
                    frames = _frames(demo, has_state)
                    n = len(frames["action"])
                    ep = len(episodes)
                    frames |= {
                        "timestamp": np.arange(n, dtype=np.float32) / fps,
                        "frame_index": np.arange(n, dtype=np.int64),
                        "episode_index": np.full(n, ep, dtype=np.int64),
                        "index": np.arange(index, index + n, dtype=np.int64),
                        "task_index": np.full(n, tasks.index(task.instruction), dtype=np.int64),
                        "demo.seed": np.full(n, int(info["seed"]), dtype=np.int64),
                    }
                    columns = {k: (_fixed(pa, v) if v.ndim == 2 else pa.array(v)) for k, v in frames.items()}
                    table = pa.table(columns)
                    path = tmp / "data" / "chunk-000" / f"file-{data_file:03d}.parquet"
                    if writer is None or path.stat().st_size > DATA_FILE_MB * 2**20:
                        if writer is not None:
                            writer.close()
                        data_file += 1
                        path = tmp / "data" / "chunk-000" / f"file-{data_file:03d}.parquet"
                        path.parent.mkdir(parents=True, exist_ok=True)
                        writer = pq.ParquetWriter(path, table.schema)
                    writer.write_table(table)
                    row: dict[str, Any] = {
                        "episode_index": ep,
                        "tasks": [task.instruction],
                        "length": n,
                        "data/chunk_index": 0,
                        "data/file_index": data_file,
                        "dataset_from_index": index,
                        "dataset_to_index": index + n,
                        "meta/episodes/chunk_index": 0,
                        "meta/episodes/file_index": 0,
                        "stair_bench/task": task.name,
                        "stair_bench/style": style,
                        "stair_bench/seed": int(info["seed"]),
                        "stair_bench/state_layout": json.dumps(layout),
                    }
                    for cam, video in videos.items():
                        images = f.array(i, f"obs/{cam}")
                        file_index, t0, t1 = video.episode(images)
                        key = f"observation.images.{cam}"
                        row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": file_index,
                                f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t1}  # fmt: skip
                        # image stats as LeRobot keeps them: per channel, in [0, 1]
                        chan = images.reshape(-1, 3)[:: max(1, images[..., 0].size // 4096)] / 255.0
                        st = _stats(chan)
                        row |= {f"stats/{key}/{s}": np.asarray(v).reshape(-1, 1, 1).tolist() if s != "count" else v
                                for s, v in st.items()}  # fmt: skip
                        pooled.setdefault(key, _Pooled()).add(chan)
                    for k, v in frames.items():
                        for s, val in _stats(v).items():
                            row[f"stats/{k}/{s}"] = val
                        pooled.setdefault(k, _Pooled()).add(v)
                    episodes.append(row)
                    index += n
                    bar.update(1)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        for v in videos.values():
            v.close()
    _write_meta(pa, pq, tmp, style, fps, cams, shape, has_state, tasks, episodes, pooled, index)


def _write_meta(pa, pq, tmp: Path, style, fps, cams, shape, has_state, tasks, episodes, pooled, frames) -> None:
    features: dict[str, Any] = {}
    for cam in cams:
        h, w = shape
        features[f"observation.images.{cam}"] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": VIDEO_CODEC, "video.pix_fmt": "yuv444p",
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "video.g": VIDEO_GOP,
                     "video.crf": VIDEO_CRF, "has_audio": False},
        }  # fmt: skip
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [16],
        "names": [*joint_names(), "left_gripper_width", "right_gripper_width"],
    }
    if has_state:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": [9 * STATE_SLOTS],
            "names": state_names(),
        }
    features["action"] = {"dtype": "float32", "shape": [14], "names": joint_names()}
    features |= {
        "phase": {"dtype": "int64", "shape": [1], "names": None},
        "key_moment": {"dtype": "bool", "shape": [1], "names": None},
        "pose_error": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "angle"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "demo.seed": {"dtype": "int64", "shape": [1], "names": None},
    }  # fmt: skip
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "agilex_piper_dual",
        "total_episodes": len(episodes),
        "total_frames": frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if cams else None,
        "features": features,
        "stair_bench": {"style": style, "source": "stair-bench export"},
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    stats = {k: p.result() for k, p in pooled.items()}
    for cam in cams:  # images: per channel, shaped (3, 1, 1) as LeRobot keeps them
        k = f"observation.images.{cam}"
        stats[k] = {s: (np.asarray(v).reshape(3, 1, 1).tolist() if s != "count" else v) for s, v in stats[k].items()}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    schema_meta = _pandas_index_metadata("task", [("task", "unicode"), ("task_index", "int64")])
    table = pa.table({"task": pa.array(tasks, pa.string()), "task_index": pa.array(range(len(tasks)), pa.int64())})
    pq.write_table(table.replace_schema_metadata(schema_meta), tmp / "meta" / "tasks.parquet")
    pq.write_table(pa.Table.from_pylist(episodes), tmp / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
