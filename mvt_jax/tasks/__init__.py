"""The task registry: each task is one module (its env and presets, data, representations,
policies, baselines, scoring, report) behind one name, as MuJoCo Playground's registry.

    task = get_task("peg"); cfg = task.make_config("cpu-smoke")

A task defined outside this package registers itself with `register_task(name, task)` and is
then run by `train.py --config.task=NAME` like the built-in ones.
"""

from __future__ import annotations

from mvt_jax.tasks import group, peg
from mvt_jax.tasks.base import Task

TASKS: dict[str, Task] = {"group": group.TASK, "peg": peg.TASK}


def register_task(name: str, task: Task) -> None:
    """Adds a task to the registry (a name already taken is refused)."""
    if name in TASKS and TASKS[name] is not task:
        raise ValueError(f"a task named {name!r} is already registered")
    if task.name != name:
        raise ValueError(f"task.name is {task.name!r}, registered as {name!r}")
    TASKS[name] = task


def get_task(name: str) -> Task:
    """The registered task `name`; a clear error listing the others when there is none."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[name]
