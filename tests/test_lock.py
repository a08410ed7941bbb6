"""The padlock is a mechanism: only a key pushed home and turned lets the shackle out."""

from __future__ import annotations

import mujoco
import numpy as np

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
    _force(env, 1.0, shackle_n=20.0)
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
    settle(env, 1.0)  # the cylinder springs back; the shackle stays open
    assert env.task.evaluate(env.data).success
