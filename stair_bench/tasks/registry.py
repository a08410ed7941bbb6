"""The task registry: one table that the env registration, the CLI, the generator and the
evaluator all read. A task joins it with the `@register` decorator in its own file."""

from __future__ import annotations

from stair_bench.errors import ConfigError, StairBenchError, UnknownNameError
from stair_bench.tasks.base import LEVELS, Task

TASKS: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    """Add a task class to the registry; names and env names must be unique."""
    for other in TASKS.values():
        if cls.name == other.name or cls.env_name == other.env_name:
            raise StairBenchError(f"task {cls.name!r} ({cls.env_name}) is registered twice")
    TASKS[cls.name] = cls
    return cls


def get_task(name: str) -> type[Task]:
    """A task class by snake_case name, env name or env id ("stack_bowls", "StackBowls", ...)."""
    if name in TASKS:
        return TASKS[name]
    for cls in TASKS.values():
        if name in (cls.env_name, cls.env_id()):
            return cls
    raise UnknownNameError("task", name, TASKS)


def planned_task(name: str) -> type[Task]:
    """A task that has a scripted plan (a paper task), for what needs demonstrations: another
    name, a reference task like lift_block included, fails naming only the tasks that have one."""
    planned = [t.name for t in paper_tasks()]
    try:
        cls = get_task(name)
    except UnknownNameError:
        raise UnknownNameError("task", name, planned) from None  # the valid ones listed: those with a plan
    if cls.name not in planned:
        raise ConfigError(
            f"task {cls.name!r} has no scripted plan, so no demonstrations to generate or train on; "
            f"give one of: {', '.join(planned)}"
        )
    return cls


def paper_tasks() -> list[type[Task]]:
    """The paper's tasks (easy to hard), without reference tasks."""
    return sorted((t for t in TASKS.values() if t.level in LEVELS), key=lambda t: LEVELS.index(t.level))
