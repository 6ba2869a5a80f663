"""Robots, registered with ManiSkill on import."""

from .kuka import KukaIiwa14Gripper

__all__ = ["KukaIiwa14Gripper"]
