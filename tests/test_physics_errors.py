"""A physics blow-up ends the episode as a failure on every task, and never turns into success."""

from __future__ import annotations

import numpy as np
import pytest

from stair_bench.env import StairBenchEnv
from stair_bench.tasks import paper_tasks


@pytest.mark.parametrize("task", [t.name for t in paper_tasks()])
@pytest.mark.parametrize(("field", "value"), [("qvel", 1e12), ("qpos", np.nan)])
def test_a_blow_up_is_a_failure_named_in_info(task, field, value):
    env = StairBenchEnv(task, obs_mode="state")
    env.reset(seed=5)
    getattr(env.data, field)[-1] = value  # the last task object's last coordinate
    hold = env.robot.home_ctrl.astype(np.float32)
    _, reward, terminated, _, info = env.step(hold)
    assert terminated and reward == 0.0 and not info["is_success"]
    assert ("bad qvel" if field == "qvel" else "bad q") in info["physics_error"]
    for _ in range(8):  # MuJoCo reset the data; the episode stays failed whatever that state is
        _, reward, terminated, _, info = env.step(hold)
        assert terminated and not info["is_success"] and "physics_error" in info
    env.reset(seed=5)
    _, _, terminated, _, info = env.step(hold)  # a new episode starts clean
    assert "physics_error" not in info and not terminated
    env.close()


def test_an_object_knocked_off_the_table_lands_on_the_floor():
    """The floor collides: an object pushed over the table's edge comes to rest on it instead of
    falling without end (the room's floor was once visual only)."""
    env = StairBenchEnv("stack_bowls", obs_mode="state")
    env.reset(seed=5)
    floor_z = env.model.geom("floor").pos[2]
    table_edge = env.model.geom("table").pos[0] + env.model.geom("table").size[0]
    adr = env.task.qpos_adr["small_bowl"]
    env.data.qpos[adr : adr + 3] = [table_edge + 0.15, 0.0, 0.2]  # beyond the far edge, in the air
    env.data.qvel[:] = 0.0
    hold = env.robot.home_ctrl.astype(np.float32)
    for _ in range(round(2.0 / (env.model.opt.timestep * env.substeps))):  # 2 s
        _, _, terminated, _, info = env.step(hold)
        assert not terminated and not info["is_success"]
    body = env.model.body("small_bowl").id
    z, speed = env.data.xpos[body][2], np.linalg.norm(env.data.cvel[body][3:])
    assert floor_z - 0.005 < z < floor_z + 0.1, (z, floor_z)  # resting on the floor, not below it
    assert speed < 0.05
    env.close()
