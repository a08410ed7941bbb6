"""A torch Dataset over demo files: what the policies train on.

Sample t of a demo gives the observation at t (images, proprioception and, on the state
track, the privileged `state`), the action chunk t..t+H-1 (padded with the
demo's last action, with a mask), the video clip at t + offsets (clamped to the demo; with a
state, also the state and joints at those frames, `state_clip`), and
the frame's phase and key-moment weight (1 inside paper Eq. 2's critical window of radius
`key_window` frames around the key moments, else 0; Eq. 2's w_t = 1 + (lambda - 1) * it).
Images stay uint8 and channel-last, (cameras, H, W, 3) and (offsets, cameras, H, W, 3): a
per-sample channel-first copy costs more than reading them; models permute a whole batch.
Everything but the images is loaded at construction (small); images are read per frame from
their one-chunk-per-frame datasets, or decoded once up front with `in_memory=True`. Each
DataLoader worker opens its own file handles (h5py handles do not survive a fork).
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from stair_bench.data.reader import DemoFile
from stair_bench.data.resample import ResampleConfig, critical_window
from stair_bench.data.schema import DatasetError
from stair_bench.errors import ConfigError
from stair_bench.geometry import POSE_SLOT

#: [rad or m] larger than any joint target or position of the PiPER: a value beyond it is damage
JOINT_LIMIT = 10.0


class DemoDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        paths: str | os.PathLike | Sequence[str | os.PathLike],
        horizon: int = 16,
        clip_offsets: Sequence[int] = (-8, -4, 0),
        cameras: Sequence[str] | None = None,
        key_window: int = ResampleConfig.radius,
        in_memory: bool = False,
        episodes: int | None = None,
        state_slots: int | None = None,
        action_key: str = "actions",
    ) -> None:
        """`cameras`: the image streams items carry (None: all the file has; []: none, the
        state track); `episodes`: the first so many demos of each file (None: all);
        `state_slots`: items carry the privileged `state`, zero-padded to so many slots of 9
        (one size across tasks; None: no state, the image track)."""
        paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        if horizon < 1:
            raise ConfigError(f"horizon must be >= 1, got {horizon}")
        self.paths = [Path(p) for p in paths]
        self.horizon = horizon
        self.clip_offsets = np.asarray(clip_offsets, dtype=np.int64)
        self.key_window = key_window
        self.demos: list[dict[str, np.ndarray]] = []
        self._where: list[tuple[int, str]] = []  # (file, demo group name) per demo
        index = []
        for fi, path in enumerate(self.paths):
            with DemoFile(path) as f:
                have = f.cameras
                cams = list(have if cameras is None else cameras)
                missing = [c for c in cams if c not in have]
                if missing:
                    raise ConfigError(f"{path} has no camera(s) {missing}; it has {have}")
                if fi == 0:
                    self.cameras = cams
                elif cams != self.cameras:
                    raise ConfigError(f"{path} has cameras {cams}, the first file {self.cameras}")
                for di in range(len(f) if episodes is None else min(episodes, len(f))):
                    d = f.demo(di, images=False)
                    if action_key not in d:
                        raise ConfigError(f"{path}: {f.names[di]} records no {action_key!r}; it has {sorted(d)}")
                    keep = {k: d[k] for k in ("phase", "key_moment", "obs/qpos", "obs/gripper_width")}
                    keep["actions"] = d[action_key]  # the labels a DART file trains on, or what it executed
                    if state_slots is not None:  # the state track: the privileged state, one width
                        if "obs/state" not in d:
                            raise ConfigError(f"{path}: no privileged state (an older file): regenerate it")
                        state = d["obs/state"]
                        width = POSE_SLOT * state_slots
                        if state.shape[1] > width:
                            raise ConfigError(f"{path}: {state.shape[1]} state numbers exceed {state_slots} slots")
                        keep["obs/state"] = np.pad(state, ((0, 0), (0, width - state.shape[1])))
                    numeric = [k for k in ("actions", "obs/qpos", "obs/state") if k in keep]
                    bad = [k for k in numeric if not np.isfinite(keep[k]).all()]
                    bad += [k for k in ("actions", "obs/qpos") if k not in bad and np.abs(keep[k]).max() > JOINT_LIMIT]
                    if bad:
                        raise ConfigError(
                            f"{path}: {f.names[di]} has non-finite or impossible values (beyond {JOINT_LIMIT} rad) in "
                            f"{bad}; the file is damaged: "
                            "regenerate it with `stair-bench generate`"
                        )
                    keep["key_weight"] = critical_window(d["key_moment"], key_window).astype(np.float32)
                    if in_memory:
                        keep.update({f"obs/{c}": f.array(di, f"obs/{c}") for c in cams})
                    self.demos.append(keep)
                    self._where.append((fi, f.names[di]))
                    index += [(len(self.demos) - 1, t) for t in range(len(keep["actions"]))]
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        self.in_memory = in_memory
        self._files: dict[int, object] = {}
        self._pid = -1

    def __len__(self) -> int:
        return len(self.index)

    def _image(self, demo: int, cam: str, frames: np.ndarray) -> np.ndarray:
        d = self.demos[demo]
        if self.in_memory:
            return d[f"obs/{cam}"][frames]
        if self._pid != os.getpid():
            self._files, self._pid = {}, os.getpid()
        fi, name = self._where[demo]
        if fi not in self._files:
            self._files[fi] = DemoFile(self.paths[fi])
        ds = self._files[fi].file["data"][name][f"obs/{cam}"]
        return np.stack([read_frame(ds, int(t)) for t in frames])

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        demo, t = (int(v) for v in self.index[k])
        d = self.demos[demo]
        n = len(d["actions"])
        steps = np.arange(t, t + self.horizon)
        chunk = d["actions"][np.minimum(steps, n - 1)]
        item = {
            "qpos": torch.from_numpy(d["obs/qpos"][t]),
            "gripper_width": torch.from_numpy(d["obs/gripper_width"][t]),
            "actions": torch.from_numpy(chunk),
            "action_mask": torch.from_numpy(steps < n),
            "phase": torch.tensor(int(d["phase"][t])),
            "key_weight": torch.tensor(float(d["key_weight"][t])),
        }
        clip_t = np.clip(t + self.clip_offsets, 0, n - 1)
        if "obs/state" in d:
            item["state"] = torch.from_numpy(d["obs/state"][t])
            # the clip's frames as privileged state (STAIR's state-clip ablation): state + joints
            item["state_clip"] = torch.from_numpy(np.concatenate([d["obs/state"][clip_t], d["obs/qpos"][clip_t]], -1))
        if self.cameras:  # cameras=[]: no images at all (the state track without video)
            frames = np.unique(np.append(clip_t, t))
            views = {cam: self._image(demo, cam, frames) for cam in self.cameras}
            at = {int(f): i for i, f in enumerate(frames)}
            item["images"] = torch.from_numpy(np.stack([views[c][at[t]] for c in self.cameras]))  # (cams, H, W, 3)
            clip = [[views[c][at[int(f)]] for c in self.cameras] for f in clip_t]
            item["clip"] = torch.from_numpy(np.stack(clip))  # (offsets, cams, H, W, 3)
        return item

    #: what `gather` assembles without reading a frame
    GATHERED = ("qpos", "gripper_width", "actions", "action_mask", "phase", "key_weight", "state", "state_clip")

    def _flat(self) -> dict[str, np.ndarray]:
        """Every demo's per-frame arrays end to end, with each demo's first frame and length."""
        if getattr(self, "_flat_cache", None) is None:
            names = ["obs/qpos", "obs/gripper_width", "actions", "phase", "key_weight"]
            if self.demos and "obs/state" in self.demos[0]:
                names.append("obs/state")
            flat = {k: np.concatenate([d[k] for d in self.demos]) for k in names}
            lengths = np.array([len(d["actions"]) for d in self.demos])
            flat["start"] = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            flat["length"] = lengths
            self._flat_cache = flat
        return self._flat_cache

    def gather(self, ks: np.ndarray, keys: Sequence[str]) -> dict[str, torch.Tensor]:
        """Samples `ks` as a batch of `keys` (each of `GATHERED`), by array indexing: what
        stacking `self[k]` gives, value for value and dtype for dtype, without a Python loop
        per sample."""
        f = self._flat()
        demo, t = self.index[ks, 0], self.index[ks, 1]
        start, n = f["start"][demo], f["length"][demo]
        frame = start + t
        steps = t[:, None] + np.arange(self.horizon)
        out: dict[str, torch.Tensor] = {}
        for key in keys:
            if key == "qpos":
                out[key] = torch.from_numpy(f["obs/qpos"][frame])
            elif key == "gripper_width":
                out[key] = torch.from_numpy(f["obs/gripper_width"][frame])
            elif key == "actions":
                out[key] = torch.from_numpy(f["actions"][start[:, None] + np.minimum(steps, n[:, None] - 1)])
            elif key == "action_mask":
                out[key] = torch.from_numpy(steps < n[:, None])
            elif key == "phase":
                out[key] = torch.from_numpy(f["phase"][frame].astype(np.int64))
            elif key == "key_weight":
                out[key] = torch.from_numpy(f["key_weight"][frame].astype(np.float32))
            elif key == "state":
                out[key] = torch.from_numpy(f["obs/state"][frame])
            elif key == "state_clip":
                clip = start[:, None] + np.clip(t[:, None] + self.clip_offsets, 0, n[:, None] - 1)
                out[key] = torch.from_numpy(np.concatenate([f["obs/state"][clip], f["obs/qpos"][clip]], -1))
            else:
                raise KeyError(key)
        return out


def read_frame(ds, t: int) -> np.ndarray:
    """Frame t of a one-chunk-per-frame image dataset. Reads and inflates the stored chunk
    directly when it is plain gzip (what `generate` writes): ~10x less overhead than h5py's
    selection machinery, which dominates at this size."""
    if ds.compression == "gzip" and not ds.shuffle and ds.chunks == (1, *ds.shape[1:]):
        _, raw = ds.id.read_direct_chunk((t, 0, 0, 0))
        try:  # zlib checks the chunk's Adler-32: bit rot in an image is an error, not noise
            return np.frombuffer(zlib.decompress(raw), dtype=ds.dtype).reshape(ds.shape[1:])
        except (zlib.error, ValueError) as e:
            raise DatasetError(
                f"{ds.file.filename}: {ds.name} frame {t} is damaged ({e}); regenerate it with `stair-bench generate`"
            ) from None
    return ds[t]
