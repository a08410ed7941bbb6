"""Pose and frame arithmetic shared by the tasks, the plans, the servo and the env.

Plain functions of numpy arrays and MjData, with no knowledge of any task: the lowest layer
above MuJoCo, so every module that needs a pose may import it without pulling in the tasks.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

POSE_SLOT = 9  # numbers per pose in the state track: a position (3) and a rotation's first two columns (6)


def pose_matrix(pos, quat) -> np.ndarray:
    """(4, 4) homogeneous transform from a position and a (w, x, y, z) quaternion."""
    t = np.eye(4)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, float))
    t[:3, :3] = m.reshape(3, 3)
    t[:3, 3] = pos
    return t


def frame_pose(rot: np.ndarray, pos) -> np.ndarray:
    """(4, 4) homogeneous transform from a 3x3 rotation and a position."""
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = rot, pos
    return t


def z_angle(data: mujoco.MjData, body_a: int, body_b: int) -> float:
    """Angle [rad] between two bodies' z axes (how far a part is off its target's axis)."""
    a, b = data.xmat[body_a], data.xmat[body_b]  # row-major: the z column is entries 2, 5, 8
    dot = float(a[2] * b[2] + a[5] * b[5] + a[8] * b[8])  # plain floats: the tasks call it every step
    return math.acos(min(1.0, max(-1.0, dot)))


def axial_radial(data: mujoco.MjData, frame: int, body: int, offset: float = 0.0) -> tuple[float, float]:
    """Where `body`'s origin lies in the cylindrical frame of `frame` body's z axis, from
    the point `offset` up that axis from `frame`'s origin: its height along the axis and its
    distance from it [m]. Plain floats: placement tests ask it first, every control step, and
    fail on it in most states before any matrix is built."""
    m = data.xmat[frame].tolist()
    fx, fy, fz = data.xpos[frame].tolist()
    bx, by, bz = data.xpos[body].tolist()
    zx, zy, zz = m[2], m[5], m[8]
    dx, dy, dz = bx - fx - zx * offset, by - fy - zy * offset, bz - fz - zz * offset
    axial = zx * dx + zy * dy + zz * dz
    return axial, math.sqrt(max(dx * dx + dy * dy + dz * dz - axial * axial, 0.0))


def matrix_quat(rot: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion of a 3x3 rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, float).ravel())
    return q


def body_pose(data: mujoco.MjData, body: int) -> np.ndarray:
    """(4, 4) world pose of a body."""
    t = np.eye(4)
    t[:3, :3] = data.xmat[body].reshape(3, 3)
    t[:3, 3] = data.xpos[body]
    return t


def set_free_pose(data: mujoco.MjData, qpos_adr: int, pose: np.ndarray) -> None:
    """Write a (4, 4) world pose into a free joint's qpos."""
    data.qpos[qpos_adr : qpos_adr + 3] = pose[:3, 3]
    data.qpos[qpos_adr + 3 : qpos_adr + 7] = matrix_quat(pose[:3, :3])


def tilt_angle(rot: np.ndarray, axis: int = 2) -> float:
    """Angle [rad] between a body axis (default z) and world z."""
    return math.acos(min(1.0, max(-1.0, float(rot[2, axis]))))


def tilted_down(heading: float, yaw: float = 0.0, pitch: float = np.deg2rad(-30.0)) -> np.ndarray:
    """TCP rotation of a gripper pointing at the table with its tip tilted away from the arm's
    base along `heading` (the PiPER's wrist reaches the table this way, see DESIGN), turned
    by `yaw` about its own axis. At yaw 0 the fingers close across the heading."""
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    c, s = np.cos(pitch), np.sin(pitch)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return yaw_matrix(heading) @ ry @ down @ yaw_matrix(yaw)


def axis_frame(z_axis: np.ndarray, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """3x3 frame with the given z axis and x as close to `x_hint` (world x) as it can be: the
    frame of a round target, whose own yaw means nothing, so pose errors are comparable.
    Defined for every nonzero axis: one (anti)parallel to the hint takes world y as its hint
    instead (and world z if the hint was y). Plain float arithmetic: the tasks call it every
    control step."""
    zx, zy, zz = (float(v) for v in z_axis)
    n = math.sqrt(zx * zx + zy * zy + zz * zz)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"axis_frame needs a finite, nonzero axis, got {tuple(z_axis)}")
    zx, zy, zz = zx / n, zy / n, zz / n
    for hx, hy, hz in (tuple(float(v) for v in x_hint), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
        d = hx * zx + hy * zy + hz * zz
        xx, xy, xz = hx - d * zx, hy - d * zy, hz - d * zz
        n = math.sqrt(xx * xx + xy * xy + xz * xz)
        if n > 1e-6:  # the hint is not along the axis
            break
    xx, xy, xz = xx / n, xy / n, xz / n
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return np.array([[xx, yx, zx], [xy, yy, zy], [xz, yz, zz]])


def yaw_matrix(a: float) -> np.ndarray:
    """3x3 rotation by `a` [rad] about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` [rad] about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def pose_slot(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """A pose as POSE_SLOT numbers: position, then the rotation's first two columns (the
    continuous 6-D rotation of Zhou et al. 2019: unlike quaternions or Euler angles a network
    can regress and compare it)."""
    return np.concatenate([pos, rot[:, 0], rot[:, 1]])
