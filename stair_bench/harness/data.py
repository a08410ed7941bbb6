"""The training data of a run: demo files checked against what the run needs (generated when
missing, completed when short), and the batches drawn from them."""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stair_bench.data.dataset import DemoDataset
from stair_bench.data.reader import DemoFile, check_header, recorded_header
from stair_bench.data.resample import ResampleConfig, frame_weights
from stair_bench.data.store import parts_dir
from stair_bench.demos.generate import generate, generator_header, output_path
from stair_bench.demos.styles import STYLES
from stair_bench.errors import ConfigError
from stair_bench.harness.config import Profile
from stair_bench.locks import LockedError, wait_for

#: a run's data condition -> (the style whose demo files it reads, the actions it learns): a
#: DART style's files hold its labels as `actions` and what was executed beside them
DATA_SOURCES: dict[str, tuple[str, str]] = {
    **{s: (s, "actions") for s in STYLES},
    **{f"{s}_executed": (s, "executed_actions") for s, st in STYLES.items() if st.dart},
}
DATA_CONDITIONS = tuple(DATA_SOURCES)


def data_style(condition: str) -> str:
    """The style whose demo files a data condition reads."""
    return DATA_SOURCES[condition][0] if condition in DATA_SOURCES else condition


def action_key(condition: str) -> str:
    """The per-frame actions a data condition learns ("actions", or a DART style's executed ones)."""
    return DATA_SOURCES[condition][1] if condition in DATA_SOURCES else "actions"


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def ensure_data(tasks: Sequence[str], style: str, profile: Profile, out: Path, progress: bool = True) -> list[Path]:
    """The demo files a profile trains on, `out/<task>/<style>.h5`: generated when missing,
    completed when short. A file is used only if its own header says it was generated for this
    (task, style, seed, image size) with the profile's cameras; otherwise a one-line error, never
    training on other data."""
    obs = profile.observation
    cameras = tuple(obs["cameras"])
    style = data_style(style)  # a data condition names the style whose files it reads
    paths = []
    for task in tasks:
        path = output_path(out, task, style)
        header = generator_header(task, style, image_size=obs["image_size"], cameras=cameras)
        fix = f"delete it to regenerate it, or pass another --data-dir than {out.parent}"
        count = 0
        if path.exists():
            with DemoFile(path) as f:
                check_header(f.file, path, header, fix)
                missing = [c for c in cameras if c not in f.cameras]
                if missing:
                    raise ConfigError(f"{path} has no {missing} images (it has {f.cameras}); {fix}")
                if obs["mode"] == "state" and len(f) and "state" not in f.groups[0]["obs"]:
                    raise ConfigError(f"{path} records no privileged state (an older file); {fix}")
                count = len(f)
        if count < profile.episodes or parts_dir(path).exists():
            try:
                generate(task, style, profile.episodes, out=out, image_size=obs["image_size"],
                         workers=default_workers(), progress=progress, cameras=cameras)  # fmt: skip
            except LockedError as e:  # another run is generating it: wait, then take what it made
                print(f"{e}; waiting for it", file=sys.stderr)
                wait_for(path)
                generate(task, style, profile.episodes, out=out, image_size=obs["image_size"],
                         workers=default_workers(), progress=progress, cameras=cameras)  # fmt: skip
        paths.append(path)
    return paths


def describe_files(paths: Sequence[Path], episodes: int, actions: str = "actions") -> list[dict[str, Any]]:
    """What a run records of its data: each file's task, style, generator settings, how many of
    its demos the run uses, which of their actions it learns, and where it was (the path is not
    part of the run's identity)."""
    out = []
    for path in paths:
        with DemoFile(path) as f:
            head = recorded_header(f.file, ("task", "style", "config"))
            used = f.groups[:episodes]
            if used and actions not in used[0]:
                raise ConfigError(f"{path} records no {actions!r} (not a DART style's file); regenerate it")
            extra = {} if actions == "actions" else {"actions": actions}
            out.append({**head, "episodes": len(used), **extra, "digest": content_digest(used, actions),
                        "path": str(Path(path).resolve())})  # fmt: skip
    return out


def content_digest(groups, actions: str = "actions") -> str:
    """The identity of the demos a run trains on: a hash of each one's seed, length and actions
    (a few kB a demo), so that other data (regenerated by other code, or another folder's) is
    another run, while the same data anywhere is the same run."""
    h = hashlib.sha256()
    for g in groups:
        h.update(f"{int(g.attrs['seed'])}|{int(g.attrs['num_samples'])}|".encode())
        h.update(np.ascontiguousarray(g[actions][:], dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def fits_in_memory(files: Sequence[Path], image_size: int, share: float = 0.25) -> bool:
    """Whether the decoded images of `files` take under `share` of the free memory. Training
    then decodes them once up front instead of inflating every frame at every draw, which on
    2 cores costs about a third of a training step."""
    frames = 0
    for path in files:
        with DemoFile(path) as f:
            frames += sum(int(f.info(i)["num_samples"]) for i in range(len(f))) * len(f.cameras)
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not Linux: stay on disk
        return False
    return frames * image_size * image_size * 3 < share * free


class Batches:
    """Endless shuffled batches of the datasets' samples (numbered dataset by dataset, demo by
    demo, as ConcatDataset does), with the preset's resample weights; `task_index[i]` is the
    instruction index of dataset i's task."""

    def __init__(
        self,
        datasets: Sequence[DemoDataset],
        resample: ResampleConfig,
        batch_size: int,
        seed: int,
        keys: Sequence[str],
        task_index: Sequence[int],
    ) -> None:
        self.dataset = torch.utils.data.ConcatDataset(datasets)
        self.task_of = np.concatenate([np.full(len(d), task_index[i]) for i, d in enumerate(datasets)])
        self.batch_size = batch_size
        self.keys = tuple(keys)
        self.attached: dict[str, torch.Tensor] = {}  # per-sample values a policy cached (attach)
        self.rng = np.random.default_rng(seed)
        # Per-frame weights (Eq. 2's, or a user's) either scale each sample's loss, or make
        # samples that often drawn.
        self.weights: torch.Tensor | None = None
        self.p = None
        if resample.enabled:
            w = np.concatenate([frame_weights(resample, d) for ds in datasets for d in ds.demos])
            if resample.mode == "loss":
                self.weights = torch.from_numpy(w)
            else:
                self.p = w.astype(np.float64) / w.sum()

    def __len__(self) -> int:
        return len(self.dataset)

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def restore(self, state: dict) -> None:
        self.rng.bit_generator.state = state

    def attach(self, key: str, values: torch.Tensor, replaces: str | None = None) -> None:
        if len(values) != len(self.dataset):
            raise ConfigError(f"attach({key!r}): {len(values)} values for {len(self.dataset)} samples")
        self.attached[key] = values
        if replaces is not None:
            self.keys = tuple(k for k in self.keys if k != replaces)

    def _gather(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        """The batch of samples `idx` (ConcatDataset numbering), dataset by dataset, in order."""
        bounds = np.asarray(self.dataset.cumulative_sizes)
        which = np.searchsorted(bounds, idx, side="right")
        local = idx - np.concatenate([[0], bounds[:-1]])[which]
        parts = {i: self.dataset.datasets[i].gather(local[which == i], self.keys) for i in np.unique(which)}
        out = {}
        for k in self.keys:
            first = next(iter(parts.values()))[k]
            value = first.new_empty((len(idx), *first.shape[1:]))
            for i, part in parts.items():
                value[torch.from_numpy(np.nonzero(which == i)[0])] = part[k]
            out[k] = value
        return out

    def next(self) -> dict[str, torch.Tensor]:
        if self.p is None:
            idx = self.rng.integers(0, len(self.dataset), self.batch_size)
        else:
            idx = self.rng.choice(len(self.dataset), self.batch_size, p=self.p)
        if all(k in DemoDataset.GATHERED for k in self.keys):  # no frame to read: array indexing
            batch = self._gather(np.asarray(idx))
        else:
            items = [self.dataset[int(i)] for i in idx]
            batch = {k: torch.stack([it[k] for it in items]) for k in self.keys}
        rows = torch.from_numpy(np.asarray(idx))
        for key, values in self.attached.items():
            batch[key] = values[rows.to(values.device)]
        batch["task"] = torch.from_numpy(self.task_of[idx])
        if self.weights is not None:
            batch["weight"] = self.weights[rows]
        return batch


def training_chunks(datasets: Sequence[DemoDataset], horizon: int, limit: int = 50_000) -> dict[str, torch.Tensor]:
    """Every sample's action chunk (`chunks`, (N, H, 14)) and start qpos (`qpos`, (N, 14)), as
    the dataset pads them, and its `state` where the data has one, for fitting the normalisers;
    a fixed random subset of `limit` samples on large data."""
    out: dict[str, list] = {"chunks": [], "qpos": [], "state": []}
    for ds in datasets:
        for d in ds.demos:
            n = len(d["actions"])
            steps = np.minimum(np.arange(n)[:, None] + np.arange(horizon), n - 1)
            out["chunks"].append(d["actions"][steps])
            out["qpos"].append(d["obs/qpos"])
            if "obs/state" in d:
                out["state"].append(d["obs/state"])
    arrays = {k: np.concatenate(v) for k, v in out.items() if v and len(v) == len(out["qpos"])}
    n = len(arrays["qpos"])
    if n > limit:
        keep = np.sort(np.random.default_rng(0).choice(n, limit, replace=False))
        arrays = {k: v[keep] for k, v in arrays.items()}
    return {k: torch.from_numpy(v) for k, v in arrays.items()}
