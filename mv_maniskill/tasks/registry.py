"""The package's task list, fed by the decorator every task registers with.

    @register_task("MVStackLarge-v1", max_episode_steps=50)
    class MVStackLargeEnv(MVBinEnv): ...

:func:`register_task` is ManiSkill's ``register_env`` (so ``gym.make`` and ManiSkill's tools find the
task) that also appends the id to :data:`TASKS`, the simulated tasks every CLI and
:func:`check_task` read. ``simulated=False`` registers a plain Gymnasium env instead (the synthetic
check task, ``MVSynthetic-v0``), listed in :data:`ALL_TASKS` only: ``make_env`` / ``make_vec_env``
and training take it like any task; the robot-only tools (scripted demonstrations, the views
figure, ManiSkill's wrappers) take :data:`TASKS`. A new task is one decorated class in its own module
plus one import in ``tasks/__init__.py``.
"""

from __future__ import annotations

from typing import Any

TASKS: list[str] = []
"""Ids of the simulated (ManiSkill) tasks, in registration order."""
ALL_TASKS: list[str] = []
"""Ids of every registered task: :data:`TASKS` and the plain Gymnasium ones."""
DEFAULT_RESOLUTION: dict[str, int] = {}
"""Camera resolution of each task when none is asked for (64 unless registered otherwise)."""
TASK_CLASSES: dict[str, type] = {}
"""Each registered id's env class."""


def register_task(env_id: str, *, simulated: bool = True, resolution: int = 64, **kwargs: Any):
    """Class decorator: ``register_env(env_id, **kwargs)`` (or, with ``simulated=False``,
    ``gymnasium.register``) and ``env_id`` added to the task lists; ``resolution``: its default."""

    def decorate(cls):
        if simulated:
            from mani_skill.utils.registration import register_env

            cls = register_env(env_id, **kwargs)(cls)
        else:
            import gymnasium as gym

            if env_id not in gym.registry:
                gym.register(env_id, entry_point=cls, **kwargs)
        for lst, on in ((TASKS, simulated), (ALL_TASKS, True)):
            if on and env_id not in lst:
                lst.append(env_id)
        DEFAULT_RESOLUTION[env_id] = resolution
        TASK_CLASSES[env_id] = cls
        return cls

    return decorate


def is_simulated(task: str) -> bool:
    """Whether ``task`` is a simulated (ManiSkill) task, with a robot, a state observation and scripted solutions."""
    return task in TASKS


def block_half(task: str) -> float | None:
    """Half the edge (m) of the blocks ``task`` picks from (its class's ``block_half``), or ``None``
    for a task without blocks or an unknown id."""
    return getattr(TASK_CLASSES.get(task), "block_half", None)


def check_task(task: str, simulated: bool = True) -> str:
    """``task`` if it is registered (among the simulated tasks unless ``simulated=False``);
    ``ValueError`` naming the valid tasks otherwise."""
    valid = TASKS if simulated else ALL_TASKS
    if task not in valid:
        raise ValueError(f"unknown task {task!r}; valid tasks are {', '.join(valid)}")
    return task
