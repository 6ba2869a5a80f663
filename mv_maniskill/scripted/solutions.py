"""What the scripted policies do on each task, kept apart from the tasks (as ManiSkill keeps its
motion-planning solutions apart from its envs): which object to move, where to grip it and where to put
it, read from the task's privileged state (its actors and geometry).

A :class:`Solution` is what :class:`~mv_maniskill.scripted.oracle.PickPlaceOracle` follows:

- ``begin(env, mask)``: at the start of the episodes in ``mask`` (the oracle's first step after a
  reset, before anything moved), choose the object to move;
- ``held(env)``: (N, 3) the grip point of that object now (the oracle corrects its place target for
  where the object sits in the hand);
- ``place(env)``: (N, 3) where that grip point goes.

A new task adds one class here and one entry in :data:`SOLUTIONS`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from ..scene import freest_block
from ..tasks import MVInsertionEnv, MVStackLargeEnv, MVStackSmallEnv


class Solution(Protocol):
    def begin(self, env, mask: np.ndarray) -> None: ...

    def held(self, env) -> torch.Tensor: ...

    def place(self, env) -> torch.Tensor: ...


class StackLargeSolution:
    """Stacking I: the right bin's block onto the left bin's block."""

    def begin(self, env, mask: np.ndarray) -> None:
        pass

    def held(self, env) -> torch.Tensor:
        return env.right_block.pose.p

    def place(self, env) -> torch.Tensor:
        return env.on_top_of(env.left_block, env.block_half)


class FreestBlockSolution:
    """Tasks with several blocks to pick from: the one with the most room beside it for the open
    fingers (:func:`freest_block`), chosen at the start of the episode and kept."""

    grip_height = 0.0
    """Height (m) above a block's centre at which it is gripped."""

    def __init__(self):
        self.chosen: torch.Tensor | None = None

    def candidates(self, env) -> torch.Tensor:
        """(N, K, 3) centres of the blocks that may be picked."""
        raise NotImplementedError

    def begin(self, env, mask: np.ndarray) -> None:
        pos = self.candidates(env)
        if self.chosen is None or len(self.chosen) != len(pos):
            self.chosen = torch.zeros(len(pos), dtype=torch.long, device=pos.device)
        m = torch.as_tensor(mask, device=pos.device)
        self.chosen[m] = freest_block(pos[m], env.block_half)

    def held(self, env) -> torch.Tensor:
        pos = self.candidates(env)
        p = pos[torch.arange(len(pos), device=pos.device), self.chosen]
        return p + torch.tensor([0.0, 0.0, self.grip_height], device=p.device)


class StackSmallSolution(FreestBlockSolution):
    """Stacking II: the freest of the six right-bin blocks onto the left bin's block."""

    def candidates(self, env) -> torch.Tensor:
        return torch.stack([b.pose.p for b in env.right_blocks], dim=1)

    def place(self, env) -> torch.Tensor:
        return env.on_top_of(env.left_block, env.block_half)


class InsertionSolution(FreestBlockSolution):
    """Insertion: the freest block into the fixture's middle slot."""

    grip_height = 0.015
    """The blocks are gripped this far above their centre: the fingertips (1.5 cm below the tool centre)
    then end 1 cm above the block's mid-height, clear of the slot walls once the block is seated."""

    def candidates(self, env) -> torch.Tensor:
        return torch.stack([b.pose.p for b in env.blocks], dim=1)

    def place(self, env) -> torch.Tensor:
        return env.slot_position() + torch.tensor([0.0, 0.0, self.grip_height], device=env.device)


SOLUTIONS: dict[type, type] = {
    MVStackLargeEnv: StackLargeSolution,
    MVStackSmallEnv: StackSmallSolution,
    MVInsertionEnv: InsertionSolution,
}
"""Task class -> its solution's class."""


def solution_for(env) -> Solution:
    """A fresh :class:`Solution` for the task of ``env`` (any wrapper of it); ``ValueError`` if none."""
    u = env.unwrapped
    for cls, sol in SOLUTIONS.items():
        if isinstance(u, cls):
            return sol()
    raise ValueError(
        f"no scripted solution for {type(u).__name__}; tasks with one: {[c.__name__ for c in SOLUTIONS]}"
    )
