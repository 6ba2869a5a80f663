"""Registered multi-view tasks (importing this module registers them with ManiSkill and Gymnasium).

A task is one module with a class decorated by :func:`register_task`, imported here; the import
order is the registration order of :data:`TASKS` (the paper's: Stacking I, Stacking II, Insertion).
"""

from .base import MVBinEnv
from .registry import (
    ALL_TASKS,
    DEFAULT_RESOLUTION,
    TASKS,
    block_half,
    check_task,
    is_simulated,
    register_task,
)

# isort: off
from .stack_large import MVStackLargeEnv
from .stack_small import MVStackSmallEnv
from .insertion import MVInsertionEnv
from ..synthetic import MVSyntheticEnv
# isort: on

__all__ = [
    "ALL_TASKS",
    "DEFAULT_RESOLUTION",
    "MVBinEnv",
    "MVSyntheticEnv",
    "is_simulated",
    "MVInsertionEnv",
    "MVStackLargeEnv",
    "MVStackSmallEnv",
    "TASKS",
    "block_half",
    "check_task",
    "register_task",
]
