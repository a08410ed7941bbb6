"""The tasks: one file per task, each registered (`tasks/registry.py`) on import."""

from __future__ import annotations

# Importing the task modules registers them.
from stair_bench.tasks import (  # noqa: F401
    coin_into_safe,
    insert_flowers,
    insert_pen_cap,
    lift_block,
    open_lock,
    stack_bowls,
    stack_lego,
)
from stair_bench.tasks.base import LEVELS, Evaluation, Task
from stair_bench.tasks.registry import TASKS, get_task, paper_tasks, register

__all__ = ["LEVELS", "TASKS", "Evaluation", "Task", "get_task", "paper_tasks", "register"]
