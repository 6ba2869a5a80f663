"""Shared test helpers: placing objects by hand and letting physics settle them."""

from __future__ import annotations

import math

import numpy as np
import torch
from mani_skill.utils.structs.pose import Pose

HOLD_OPEN = np.array([0, 0, 0, 1, 0, 0], np.float32)
"""The paper's action that keeps the arm still with the gripper open."""


def put(actor, xyz, yaw: float = 0.0) -> None:
    """Teleport ``actor`` (of a one-env scene) to ``xyz`` with yaw ``yaw``, at rest."""
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    p = torch.tensor(np.asarray(xyz, dtype=np.float32)[None])
    actor.set_pose(Pose.create_from_pq(p=p, q=torch.tensor([q])))
    actor.set_linear_velocity(torch.zeros(1, 3))
    actor.set_angular_velocity(torch.zeros(1, 3))


def settle(env, steps: int = 15) -> dict:
    """Let hand-placed objects come to rest (``steps`` x 0.1 s), then judge the state."""
    for _ in range(steps):
        env.step(HOLD_OPEN)
    return {k: bool(v[0]) for k, v in env.unwrapped.evaluate().items()}
