"""Reading demonstration files, with clear errors for damaged, foreign or other-schema files."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stair_bench.data.store import SCHEMA, DatasetError

DEMO_ATTRS = ("task", "style", "seed", "success", "num_samples")
FRAME_KEYS = ("actions", "phase", "key_conditions", "key_moment", "pose_error", "states", "obs/qpos")


def open_demo_file(path: str | os.PathLike) -> h5py.File:
    """Open a stair-bench demo file read-only, or raise a DatasetError that says what is wrong."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file; write one with `stair-bench generate`")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(
            f"{path}: not a readable HDF5 file ({e.__class__.__name__}: {str(e).splitlines()[0]}); "
            "it is damaged or not a stair-bench dataset: regenerate it with `stair-bench generate`"
        ) from None
    schema = f.attrs.get("schema")
    if schema is None or "data" not in f:
        f.close()
        raise DatasetError(f"{path}: an HDF5 file, but not a stair-bench demo file (no 'schema' attribute or 'data')")
    if schema != SCHEMA:
        f.close()
        raise DatasetError(
            f"{path}: written with schema {schema!r}; this stair-bench reads {SCHEMA!r}: regenerate the file"
        )
    return f


def check_header(f: h5py.File, path: Path, header: dict[str, Any]) -> None:
    """The file was written with this run's task, style and config (so it may be resumed)."""
    for key, want in header.items():
        have = f.attrs.get(key)
        want_s = want if isinstance(want, str) else json.dumps(want)
        if have != want_s:
            raise DatasetError(
                f"{path} was generated with {key} = {have}, this run has {want_s}; "
                "use another --out folder or delete the file to start over"
            )


class DemoFile:
    """A demo file: `len`, `demo(i)` (a dict of numpy arrays), `info(i)` (its attributes)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.file = open_demo_file(self.path)
        self.attrs = dict(self.file.attrs)
        self.names = sorted(self.file["data"], key=lambda n: int(n.split("_")[1]))
        try:
            self.groups = [self.file["data"][n] for n in self.names]
        except KeyError as e:
            raise DatasetError(f"{self.path}: a demo is missing its data ({e}); the file is damaged") from None
        for name, g in zip(self.names, self.groups, strict=True):
            missing = [a for a in DEMO_ATTRS if a not in g.attrs] + [k for k in FRAME_KEYS if k not in g]
            if missing:
                raise DatasetError(f"{self.path}: {name} lacks {missing}; the file is damaged or foreign")
            n = int(g.attrs["num_samples"])
            bad = [k for k in FRAME_KEYS if len(g[k]) != n]
            if bad:
                raise DatasetError(f"{self.path}: {name} has {bad} of a length other than num_samples={n}")

    def __len__(self) -> int:
        return len(self.names)

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.file.close()

    @property
    def task(self) -> str:
        return str(self.attrs["task"])

    @property
    def style(self) -> str:
        return str(self.attrs["style"])

    @property
    def cameras(self) -> list[str]:
        """Image streams, in the platform's order (primary, left_wrist, right_wrist)."""
        from stair_bench.robot import CAMERAS

        obs = self.groups[0]["obs"] if self.groups else {}
        return [c for c in CAMERAS if c in obs and obs[c].ndim == 4]

    def info(self, i: int) -> dict[str, Any]:
        g = self.groups[i]
        out = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
        out["key_names"] = json.loads(out.get("key_names", "[]"))
        return out

    def demo(self, i: int, images: bool = True) -> dict[str, np.ndarray]:
        """All per-frame arrays of demo i ("obs/primary", "actions", "phase", ...)."""
        g = self.groups[i]
        out: dict[str, np.ndarray] = {}
        g.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
        if not images:
            out = {k: v for k, v in out.items() if not (k.startswith("obs/") and v.ndim == 4)}
        return out

    def array(self, i: int, key: str) -> np.ndarray:
        return self.groups[i][key][()]
