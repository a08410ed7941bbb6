"""stair-bench: the STAIR paper's six dual-arm PiPER tasks in MuJoCo.

Importing the package registers every task as a gymnasium env "StairBench/<Name>-v0";
`gymnasium.make("stair_bench:StairBench/<Name>-v0")` imports it on demand.
"""

from __future__ import annotations

import gymnasium

from stair_bench import gl_backend  # noqa: F401 (first: it sets MUJOCO_GL before anything imports mujoco)
from stair_bench.errors import StairBenchError
from stair_bench.tasks import TASKS, get_task

__version__ = "0.1.0"


def _register_envs() -> None:
    for cls in TASKS.values():
        if cls.env_id() not in gymnasium.registry:
            gymnasium.register(
                id=cls.env_id(),
                entry_point="stair_bench.env:make_gym_env",
                kwargs={"task": cls.name},
                max_episode_steps=cls.max_episode_steps,
            )


_register_envs()

__all__ = ["TASKS", "StairBenchError", "__version__", "get_task"]
