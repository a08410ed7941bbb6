"""Small shared pieces of the tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # TCP z pointing at the table


def _rz(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def tcp_rotation(pitch_deg: float, yaw_deg: float, heading_deg: float = 0.0) -> np.ndarray:
    """A gripper pointing down, its tip tilted away from the arm's base by -pitch_deg (the way
    the PiPER's +-70 deg wrist reaches the table), along the horizontal direction `heading_deg`
    from the base, and turned by `yaw_deg` about its own axis."""
    p = np.deg2rad(pitch_deg)
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    return _rz(heading_deg) @ ry @ DOWN @ _rz(yaw_deg)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle [rad] of the rotation between two rotation matrices."""
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1)))


def header_mismatch_file(path: Path, header: dict, drop: str) -> Path:
    """An empty demo file whose header is `header` less its config key `drop`: a file written
    before that key was recorded."""
    import h5py

    old = {**header, "config": {k: v for k, v in header["config"].items() if k != drop}}
    with h5py.File(path, "w") as f:
        f.attrs.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in old.items()})
    return path
