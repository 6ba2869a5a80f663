"""Registered multi-view tasks (importing this module registers them with ManiSkill and Gymnasium)."""

from .base import MVBinEnv
from .stack_large import MVStackLargeEnv

TASKS = ("MVStackLarge-v1",)

__all__ = ["MVBinEnv", "MVStackLargeEnv", "TASKS"]
