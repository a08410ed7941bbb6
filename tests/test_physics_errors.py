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
