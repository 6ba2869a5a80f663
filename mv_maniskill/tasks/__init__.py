"""Registered multi-view tasks (importing this module registers them with ManiSkill and Gymnasium).

A task is one module with a class decorated by :func:`register_task`, imported here; the import
order is the registration order of :data:`TASKS` (the paper's: Stacking I, Stacking II, Insertion).
"""

from .base import MVBinEnv
from .registry import TASKS, check_task, register_task

# isort: off
from .stack_large import MVStackLargeEnv
from .stack_small import MVStackSmallEnv
from .insertion import MVInsertionEnv
# isort: on

__all__ = [
    "MVBinEnv",
    "MVInsertionEnv",
    "MVStackLargeEnv",
    "MVStackSmallEnv",
    "TASKS",
    "check_task",
    "register_task",
]
