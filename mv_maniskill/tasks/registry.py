"""The package's task list, fed by the decorator every task registers with.

    @register_task("MVStackLarge-v1", max_episode_steps=50)
    class MVStackLargeEnv(MVBinEnv): ...

:func:`register_task` is ManiSkill's ``register_env`` (so ``gym.make`` and ManiSkill's tools find the
task) that also appends the id to :data:`TASKS`, the one list every CLI and :func:`check_task`
read. A new task is one decorated class in its own module plus one import in ``tasks/__init__.py``.
"""

from __future__ import annotations

from typing import Any

from mani_skill.utils.registration import register_env

TASKS: list[str] = []
"""Ids of the registered tasks, in registration order."""


def register_task(env_id: str, **kwargs: Any):
    """Class decorator: ``register_env(env_id, **kwargs)`` and ``env_id`` added to :data:`TASKS`."""

    def decorate(cls):
        cls = register_env(env_id, **kwargs)(cls)
        if env_id not in TASKS:
            TASKS.append(env_id)
        return cls

    return decorate


def check_task(task: str) -> str:
    """``task`` if it is registered; ``ValueError`` naming the valid tasks otherwise."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks are {', '.join(TASKS)}")
    return task
