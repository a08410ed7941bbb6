"""The padlock is a mechanism: only a key pushed home and turned lets the shackle out."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from stair_bench.env import StairBenchEnv
from tests.task_helpers import settle, state_env


def _lock_env(state: str | None = None):
    env = state_env("open_lock")
    env.reset(seed=3)
    if state is not None:
        env.task.construct(env.data, state)
        mujoco.mj_forward(env.model, env.data)
    return env


def _force(env, seconds: float, shackle_n: float = 0.0, cylinder_nm: float = 0.0) -> None:
    """Push the shackle up and twist the cylinder with external loads while the arms hold."""
    shackle = env.model.body("lock_shackle").id
    cyl_dof = env.model.jnt_dofadr[env.model.joint("lock_cylinder").id]
    env.data.xfrc_applied[shackle, 2] = shackle_n
    env.data.qfrc_applied[cyl_dof] = cylinder_nm
    try:
        settle(env, seconds)
    finally:
        env.data.xfrc_applied[:] = 0
        env.data.qfrc_applied[:] = 0


def test_shackle_cannot_be_pulled_open_without_the_key():
    env = _lock_env()
    _force(env, 1.0, shackle_n=50.0)
    m = env.task.mechanism(env.data)
    assert m["shackle"] < 1e-3
    assert not env.task.evaluate(env.data).success


def test_cylinder_cannot_be_turned_without_the_key():
    env = _lock_env()
    _force(env, 1.0, cylinder_nm=0.05, shackle_n=5.0)
    m = env.task.mechanism(env.data)
    assert m["cylinder"] < np.deg2rad(5)
    assert m["shackle"] < 1e-3


def test_key_inserted_but_not_turned_keeps_it_locked():
    env = _lock_env("key_in_not_turned")
    settle(env, 1.0)
    assert env.task.key_conditions(env.data)["inserted"]
    assert not env.task.evaluate(env.data).success


def test_inserted_key_turned_opens_the_lock():
    env = _lock_env("key_in_not_turned")
    settle(env, 0.3)
    _force(env, 1.0, cylinder_nm=0.02)
    m = env.task.mechanism(env.data)
    assert m["cylinder"] > np.deg2rad(80)
    assert env.task.evaluate(env.data).success
    settle(env, 1.0)  # let go, the cylinder springs back: the shackle stays open
    m = env.task.mechanism(env.data)
    assert m["shackle"] >= 0.008 and np.deg2rad(5) < m["cylinder"] < np.deg2rad(20)
    assert env.task.evaluate(env.data).success  # open, the key in, the cam resting on the risen foot


def _hammer(env, seconds: float, seed: int, force: float, torque: float) -> bool:
    """Random blows to the lock's body (a fresh force and torque every control step: a few g on
    its 0.4 kg), as a flailing arm deals them; True if the task ever reported success. The
    shackle must stay short of open: only a turned cylinder lets its foot past the cam."""
    rng = np.random.default_rng(seed)
    lock = env.model.body("lock").id
    ever, rise = False, 0.0
    try:
        for _ in range(round(seconds * 30)):
            env.data.xfrc_applied[lock, :3] = rng.normal(0, force, 3)
            env.data.xfrc_applied[lock, 3:] = rng.normal(0, torque, 3)
            env.step(env.data.ctrl[env.robot.actuator_ids].astype(np.float32))
            ever |= bool(env.task.evaluate(env.data).success)
            rise = max(rise, env.task.mechanism(env.data)["shackle"])
    finally:
        env.data.xfrc_applied[:] = 0
    assert rise < 0.008, f"blows lifted the shackle {rise * 1000:.1f} mm"  # seen: <= 3.5 mm
    return ever


def test_blows_to_the_lock_never_open_it_without_the_key():
    for seed in range(3):
        env = _lock_env()
        assert not _hammer(env, 2.0, seed, force=5.0, torque=0.1), seed


def test_blows_to_a_lock_with_the_key_in_but_not_turned_never_open_it():
    for seed in range(3):
        env = _lock_env("key_in_not_turned")
        settle(env, 0.3)
        assert not _hammer(env, 2.0, seed, force=5.0, torque=0.1), seed


def test_a_shackle_driven_past_its_stop_counts_as_forced():
    env = _lock_env("solved")
    assert env.task.evaluate(env.data).success
    env.data.qpos[env.model.jnt_qposadr[env.model.joint("lock_shackle").id]] = 0.02
    mujoco.mj_forward(env.model, env.data)
    ev = env.task.evaluate(env.data)
    assert ev.conditions["shackle_open"] and not ev.conditions["never_forced"] and not ev.success
    # the shackle back in range: the blow still smashed the lock, for the rest of the episode
    env.data.qpos[env.model.jnt_qposadr[env.model.joint("lock_shackle").id]] = 0.012
    mujoco.mj_forward(env.model, env.data)
    again = env.task.evaluate(env.data)
    assert not again.conditions["never_forced"] and not again.success
    env.reset(seed=5)  # a new episode forgets it
    assert env.task.evaluate(env.data).conditions["never_forced"]


def test_a_turn_through_the_stop_without_the_pin_held_down_opens_nothing():
    """The tab under its stop with the pin above its unlock depth (a short key whose pin a sudden
    turn kicked down for a few milliseconds) is latched: the lock then sprung open is no success
    in that episode; the next episode starts clean."""
    from stair_bench.tasks.open_lock import TAB_UNDER_STOP, UNLOCK_DEPTH

    env = _lock_env("key_in_not_turned")
    cyl = env.model.jnt_qposadr[env.model.joint("lock_cylinder").id]
    pin = env.model.jnt_qposadr[env.model.joint("lock_pin").id]
    env.data.qpos[cyl] = np.mean(TAB_UNDER_STOP)
    env.data.qpos[pin] = UNLOCK_DEPTH - 0.0015
    env.task.watch(env.data)  # one substep of the turn, seen
    env.task.construct(env.data, "solved")
    mujoco.mj_forward(env.model, env.data)
    ev = env.task.evaluate(env.data)
    assert ev.conditions["shackle_open"] and not ev.conditions["pin_held"] and not ev.success
    env.reset(seed=3)
    env.task.construct(env.data, "solved")
    mujoco.mj_forward(env.model, env.data)
    assert env.task.evaluate(env.data).success


def test_the_env_watches_every_substep_while_the_key_is_in_the_lock(monkeypatch):
    """A turn through the stop can take less than a control step, so while the key is in the
    keyway (or the cylinder off rest) each physics substep is checked, with the physics the same."""
    env = _lock_env("key_in_not_turned")
    ref = StairBenchEnv("open_lock", obs_mode="state", terminate_on_success=False)
    ref.reset(seed=3)
    ref.task.construct(ref.data, "key_in_not_turned")
    mujoco.mj_forward(ref.model, ref.data)
    seen = []
    monkeypatch.setattr(type(env.task), "watch", lambda self, data: seen.append(float(data.time)))
    hold = env.data.ctrl[env.robot.actuator_ids].astype(np.float32)
    assert env.task.watches(env.data)
    env.step(hold)
    assert len(seen) == env.substeps and len(set(seen)) == env.substeps
    monkeypatch.setattr(type(ref.task), "watches", lambda self, data: False)
    ref.step(hold)
    assert np.array_equal(env.data.qpos, ref.data.qpos) and np.array_equal(env.data.qvel, ref.data.qvel)


def test_an_open_shackle_without_the_key_in_the_keyway_is_no_success():
    env = _lock_env("solved")
    key = env.model.body("key").id
    adr = env.model.jnt_qposadr[env.model.body_jntadr[key]]
    env.data.qpos[adr + 2] += 0.03  # the key lifted out of the keyway, the shackle still up
    mujoco.mj_forward(env.model, env.data)
    ev = env.task.evaluate(env.data)
    assert ev.conditions["shackle_open"] and not ev.conditions["key_in"] and not ev.success


def test_the_cam_frees_the_shackle_only_past_about_45_degrees():
    """A slowly growing torque turns an inserted key's cylinder; the shackle must stay down
    until the cam is out of its way (the spec's ~45 deg), not a third of the turn."""
    env = _lock_env("key_in_not_turned")
    settle(env, 0.3)
    dof = env.model.jnt_dofadr[env.model.joint("lock_cylinder").id]
    released = None
    try:
        for k in range(300):
            env.data.qfrc_applied[dof] = 0.0005 + k * 5e-5
            env.step(env.data.ctrl[env.robot.actuator_ids].astype(np.float32))
            m = env.task.mechanism(env.data)
            if m["shackle"] > 0.002:
                released = np.rad2deg(m["cylinder"])
                break
    finally:
        env.data.qfrc_applied[:] = 0
    assert released is not None and 40 <= released <= 55, released


@pytest.mark.parametrize("state", [None, "key_in_not_turned"])
def test_a_lock_knocked_over_or_dropped_stays_shut(state):
    """Tipped onto its side, or dropped from 10 cm (with the key in but not turned, too): the
    mechanism holds, so the shackle never comes out."""
    from scipy.spatial.transform import Rotation

    for pose in ("side", "drop") if state is None else ("drop",):
        env = _lock_env(state)
        settle(env, 0.2)
        lock = env.model.body("lock").id
        adr = env.model.jnt_qposadr[env.model.body_jntadr[lock]]
        if pose == "side":  # on its side, as a knock leaves it
            q = Rotation.from_euler("x", 90, degrees=True) * Rotation.from_quat(env.data.qpos[adr + 3 : adr + 7],
                                                                                scalar_first=True)  # fmt: skip
            env.data.qpos[adr + 3 : adr + 7] = q.as_quat(scalar_first=True)
            env.data.qpos[adr + 2] += 0.03
        else:
            env.data.qpos[adr + 2] += 0.10
        if state is not None:  # the key in its keyway falls with the lock
            key = env.model.body("key").id
            env.data.qpos[env.model.jnt_qposadr[env.model.body_jntadr[key]] + 2] += 0.10
        mujoco.mj_forward(env.model, env.data)
        rise, ever = 0.0, False
        for _ in range(60):
            env.step(env.data.ctrl[env.robot.actuator_ids].astype(np.float32))
            rise = max(rise, env.task.mechanism(env.data)["shackle"])
            ever |= bool(env.task.evaluate(env.data).success)
        assert rise < 0.008 and not ever, (pose, rise)
