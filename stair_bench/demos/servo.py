"""Driving an env's arms to TCP poses through mink IK, one control step at a time.

`TcpServo.move` interpolates each arm's TCP from where it was last commanded to a target pose
and turns every intermediate pose into the 14-D joint target the env takes, so what moves the
objects is always the arm's actuators. `stage_grip` builds a state with an object already in a
gripper, for tests and tools that study one phase of a task (never used inside an episode).
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from stair_bench.demos.ik import DualArmIK
from stair_bench.geometry import body_pose, frame_pose, matrix_quat
from stair_bench.robot import ARM_JOINT_INDEX, ARM_SIDES, CONTROL_HZ, GRIPPER_INDEX, arm_joints, with_arm_joints
from stair_bench.tasks.plan import Grip

SIDE_INDEX = {side: i for i, side in enumerate(ARM_SIDES)}


def _slerp_rot(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    qa, qb = matrix_quat(a), matrix_quat(b)
    if qa @ qb < 0:
        qb = -qb
    q = (1 - s) * qa + s * qb  # nlerp: fine for the small steps of one control period
    q /= np.linalg.norm(q)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


REJOINED = (1e-3, np.deg2rad(1.0))  # (m, rad): an executed pose this close to the plan's is on it


def _close(a: np.ndarray, b: np.ndarray) -> bool:
    angle = Rotation.from_matrix(a[:3, :3] @ b[:3, :3].T).magnitude()
    return bool(np.linalg.norm(a[:3, 3] - b[:3, 3]) < REJOINED[0] and angle < REJOINED[1])


class TcpServo:
    """Commands an env (a StairBenchEnv, unwrapped) through TCP poses.

    IK runs on the commanded configuration, so a blocked arm keeps pushing with the force its
    position servos build up, as a real position-controlled arm does. The PiPER's servos lag
    their targets by millimetres (joint friction against low wrist gains), so `move` adds an
    integral correction: the measured TCP error is fed back into the IK target, bounded by
    `max_correction` so that a blocked arm does not wind up.
    """

    gain = 0.12  # fraction of the measured error added to the correction per control step
    #: [m per control step] the correction integrates only while the commanded TCP moves slower
    #: than this (5 cm/s): in fast moves the error is the servos' dynamic lag, which ends with
    #: the move, and integrating it would wind the correction up into an overshoot.
    integrate_below = 0.05 / 30
    max_correction = (0.008, np.deg2rad(4.0))  # (m, rad)

    def __init__(self, env, ik: DualArmIK | None = None) -> None:
        """`ik`: a solver to reuse (building one costs ~0.1 s); its state is reset here."""
        self.env = env
        self.ik = DualArmIK() if ik is None else ik
        self.action = env.unwrapped.data.ctrl[env.unwrapped.robot.actuator_ids].copy()
        self.ik.set_joints(arm_joints(self.action))
        self.commanded = {side: self._ik_tcp(side) for side in ARM_SIDES}
        self._reset_correction()
        # Velocity feedforward: a position servo kp (q* - q) - kv qdot tracks a ramp kv / kp
        # seconds behind, so each joint target is led by that much of its IK velocity.
        model = env.unwrapped.model
        act = env.unwrapped.robot.actuator_ids[ARM_JOINT_INDEX]
        self.lead = -model.actuator_biasprm[act, 2] / model.actuator_gainprm[act, 0]
        self._joints = self.ik.joints.copy()
        #: Called as on_step(action, env.step's result) after every control step (recording).
        self.on_step = None
        #: Where the nominal plan's current move goes (side -> (4, 4) TCP pose), for the arms
        #: whose executed move deviates from it on purpose (`execute` sets it from
        #: `Segment.nominal`); `label` is then the corrective controller's command of each step.
        self.nominal_targets: dict[str, np.ndarray] | None = None
        self.label: np.ndarray | None = None  # None: the executed action is the label
        self._nominal: dict[str, np.ndarray] = {}  # side -> the nominal plan's commanded TCP pose
        self._label_ik: DualArmIK | None = None
        self._label_joints: np.ndarray | None = None

    def _ik_tcp(self, side: str) -> np.ndarray:
        """(4, 4) TCP pose of the IK's current configuration."""
        pos, rot = self.ik.tcp_pose(side)
        return frame_pose(rot, pos)

    def _reset_correction(self) -> None:
        self.correction = {side: (np.zeros(3), np.zeros(3)) for side in ARM_SIDES}
        self.tracked: dict[str, tuple[int, np.ndarray, np.ndarray | None]] = {}

    def track(self, grip: Grip, axis: np.ndarray | None = None) -> None:
        """Correct that arm on the held object's pose rather than its TCP's, as a teleoperator
        aligns the key, not the wrist: slip in the grip is corrected too. Along `axis` (the
        approach of a push) the TCP's own error is used instead, so that an object blocked by
        its target does not wind the correction up into a harder push."""
        env = self.env.unwrapped
        unit = None if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
        self.tracked[grip.side] = (env.model.body(grip.body).id, grip.tcp_in_object, unit)

    def untrack(self, side: str) -> None:
        """Correct that arm on its TCP again (after a release)."""
        self.tracked.pop(side, None)

    def set_gripper(self, commands: dict[str, float]) -> None:
        """Change gripper commands from the next control step on."""
        for side, value in commands.items():
            self.action[GRIPPER_INDEX[SIDE_INDEX[side]]] = value

    def _update_correction(self, side: str) -> None:
        env = self.env.unwrapped
        cmd = self.commanded[side]
        tcp_pos, tcp_rot = env.robot.tcp_pose(env.data, side)
        err_p = cmd[:3, 3] - tcp_pos
        rot = tcp_rot
        if side in self.tracked:
            body, tcp_in_object, axis = self.tracked[side]
            virtual = body_pose(env.data, body) @ tcp_in_object
            obj_err = cmd[:3, 3] - virtual[:3, 3]
            if axis is not None:
                obj_err += (err_p - obj_err) @ axis * axis
            err_p, rot = obj_err, virtual[:3, :3]
        dp, dr = self.correction[side]
        dp = dp + self.gain * err_p
        dr = dr + self.gain * Rotation.from_matrix(cmd[:3, :3] @ rot.T).as_rotvec()
        lim_p, lim_r = self.max_correction
        dp *= min(1.0, lim_p / max(np.linalg.norm(dp), 1e-12))
        dr *= min(1.0, lim_r / max(np.linalg.norm(dr), 1e-12))
        self.correction[side] = (dp, dr)

    def _set_ik_target(self, side: str, pose: np.ndarray, correct: bool, ik: DualArmIK | None = None) -> None:
        """`pose` as the target of `ik` (default: the servo's own), with the servo-lag correction."""
        ik = self.ik if ik is None else ik
        if correct:
            dp, dr = self.correction[side]
            ik.set_target(side, pose[:3, 3] + dp, Rotation.from_rotvec(dr).as_matrix() @ pose[:3, :3])
        else:
            ik.set_target(side, pose[:3, 3], pose[:3, :3])

    def sync(self) -> None:
        """Adopt the env's current actuator targets as the commanded state."""
        self.action = self.env.unwrapped.data.ctrl[self.env.unwrapped.robot.actuator_ids].copy()
        self.ik.set_joints(arm_joints(self.action))
        self.commanded = {side: self._ik_tcp(side) for side in ARM_SIDES}
        self._joints = self.ik.joints.copy()
        self._reset_correction()

    def solve(self, targets: dict[str, np.ndarray], iters: int = 200) -> np.ndarray:
        """12 joint angles reaching the TCP targets (others held), from the commanded posture."""
        for side, pose in targets.items():
            self.ik.set_target(side, pose[:3, 3], pose[:3, :3])
        for side in ARM_SIDES:
            if side not in targets:
                self.ik.set_target(side, *self.ik.tcp_pose(side))
        return self.ik.solve(sides=ARM_SIDES, max_iters=iters).joints

    def move(
        self,
        targets: dict[str, np.ndarray],
        steps: int,
        gripper: dict[str, float] | None = None,
        callback=None,
        correct: bool = True,
        smooth: bool | str = False,
    ) -> None:
        """Move the TCPs of `targets` to their (4, 4) poses over `steps` control steps (the
        other arm holds its commanded pose): at constant speed, easing in and out (`smooth`), or
        on the minimum-jerk profile of human reaches (`smooth="minimum_jerk"`, Flash and Hogan
        1985: 10 s^3 - 15 s^4 + 6 s^5)."""
        start = {side: self.commanded[side].copy() for side in targets}
        nominal = self._nominal_moves(targets)
        self.set_gripper(gripper or {})
        for k in range(1, steps + 1):
            s = k / steps
            if smooth == "minimum_jerk":
                s = s * s * s * (10 - 15 * s + 6 * s * s)
            elif smooth:
                s = s * s * (3 - 2 * s)
            previous = self._joints.copy() if nominal else None  # what a label's velocity lead starts from
            fast = set()
            for side, goal in targets.items():
                pose = np.eye(4)
                pose[:3, 3] = (1 - s) * start[side][:3, 3] + s * goal[:3, 3]
                pose[:3, :3] = _slerp_rot(start[side][:3, :3], goal[:3, :3], s)
                if np.linalg.norm(pose[:3, 3] - self.commanded[side][:3, 3]) > self.integrate_below:
                    fast.add(side)
                self.commanded[side] = pose
            for side in ARM_SIDES:
                if correct and side not in fast:
                    self._update_correction(side)
                self._set_ik_target(side, self.commanded[side], correct)
            for _ in range(3):
                joints = self.ik.step()
            led = joints + self.lead * (joints - self._joints) * CONTROL_HZ
            self._joints = joints.copy()
            self.action = with_arm_joints(self.action, led)
            self.label = self._label_step(nominal, s, correct, previous) if nominal else None
            action = self.action.astype(np.float32)
            result = self.env.step(action)
            if self.on_step is not None:
                self.on_step(action, result)
            if callback is not None:
                callback(self.env.unwrapped.data)

    def _nominal_moves(self, targets: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Side -> (start, goal) of the nominal plan's move, for the arms that deviate from it:
        those the segment names, and those still off the pose where their plan stopped (held
        there until the executed motion rejoins it, `_label_step`)."""
        wanted = self.nominal_targets or {}
        moves = {}
        for side in ARM_SIDES:
            if side in wanted:
                begin = self._nominal.get(side, self.commanded[side]).copy()
                moves[side] = (begin, wanted[side])
            elif side in self._nominal:
                moves[side] = (self._nominal[side], self._nominal[side])
        if not moves:
            self._label_joints = None
        return moves

    def _label_step(
        self, moves: dict[str, tuple[np.ndarray, np.ndarray]], s: float, correct: bool, previous: np.ndarray
    ) -> np.ndarray:
        """The corrective controller's joint command at this step: the IK solution, from the
        executed configuration, of the nominal plan's TCP pose at the same point of its move
        (other arms as executed), with the executed servo-lag correction and velocity lead. It
        points from the state the episode is in back to the plan, never away from it."""
        if self._label_ik is None:
            self._label_ik = DualArmIK()
        ik = self._label_ik
        ik.set_joints(self._joints)
        for side in ARM_SIDES:
            if side in moves:
                begin, goal = moves[side]
                pose = np.eye(4)
                pose[:3, 3] = (1 - s) * begin[:3, 3] + s * goal[:3, 3]
                pose[:3, :3] = _slerp_rot(begin[:3, :3], goal[:3, :3], s)
                self._nominal[side] = pose
            else:
                pose = self.commanded[side]
            self._set_ik_target(side, pose, correct, ik)
        for _ in range(10):
            joints = ik.step()
        for side in [name for name in moves if name not in (self.nominal_targets or {})]:
            if _close(self.commanded[side], self._nominal[side]):  # back on the plan: labels are executed again
                del moves[side], self._nominal[side]
        last = previous if self._label_joints is None else self._label_joints
        self._label_joints = joints.copy()
        return with_arm_joints(self.action, joints + self.lead * (joints - last) * CONTROL_HZ).astype(np.float32)

    def hold(self, steps: int, gripper: dict[str, float] | None = None, callback=None, correct: bool = True) -> None:
        """Keep the commanded pose for `steps` control steps (optionally changing the grippers)."""
        self.move({}, steps, gripper, callback, correct)

    def stage_grip(self, grip: Grip, object_pose: np.ndarray) -> None:
        """Put `grip.body` at `object_pose` with the arm's fingers closed on it (state setting,
        for tests and tools). Run `hold` afterwards to let the squeeze build."""
        env = self.env.unwrapped
        data, robot = env.data, env.robot
        tcp = object_pose @ grip.tcp_in_object
        joints = self.solve({grip.side: tcp})
        self.action = with_arm_joints(self.action, joints)
        i = SIDE_INDEX[grip.side]
        self.action[GRIPPER_INDEX[i]] = 0.0
        arm = slice(7 * i, 7 * i + 6)
        data.qpos[robot.qpos_adr[arm]] = self.action[arm]
        half = grip.width / 2 + 2e-4  # fingers just touching; the servo squeezes from here
        data.qpos[robot.gripper_qpos_adr[i]] = half
        data.qpos[env.model.jnt_qposadr[env.model.joint(f"{grip.side}/joint8").id]] = -half
        data.ctrl[robot.actuator_ids] = self.action
        env.task.place(data, grip.body, object_pose)
        data.qvel[:] = 0
        mujoco.mj_forward(env.model, data)
        self.ik.set_joints(arm_joints(self.action))
        self._joints = self.ik.joints.copy()
        self.commanded[grip.side] = self._ik_tcp(grip.side)
        self.correction[grip.side] = (np.zeros(3), np.zeros(3))
