"""Registered multi-view tasks (importing this module registers them with ManiSkill and Gymnasium)."""

from .base import MVBinEnv
from .insertion import MVInsertionEnv
from .stack_large import MVStackLargeEnv
from .stack_small import MVStackSmallEnv

TASKS = ("MVStackLarge-v1", "MVStackSmall-v1", "MVInsertion-v1")

__all__ = ["MVBinEnv", "MVInsertionEnv", "MVStackLargeEnv", "MVStackSmallEnv", "TASKS"]
