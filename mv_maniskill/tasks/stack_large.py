"""Stacking I."""

from __future__ import annotations

import torch

from .. import scene as sc
from .base import MVBinEnv
from .registry import register_task

HALF = 0.025


@register_task("MVStackLarge-v1", max_episode_steps=50)
class MVStackLargeEnv(MVBinEnv):
    """**Task:** Stacking I. Pick the block from the right bin and stack it on the block in the left bin.

    **Randomisation (every episode):**

    - one 5 cm block, blue or orange, at a uniformly random position in the right bin; one 5 cm block,
      blue or orange, at a uniformly random position in the left bin; blocks axis-aligned, never
      closer than 3 cm to a wall (room for the open fingers);
    - bin positions: uniform noise of ±0.025, ±0.05, ±0.05 m in x, y, z;
    - each camera's position, look-at point and up vector: uniform noise of std ``camera_noise``.

    **Success** (judged at the end of the episode, on the terminate command or at the time limit):
    two blocks are in the left bin, one resting on the bin floor and the other on top of it (its
    centre within the lower block's footprint, 5 cm higher to within 1.2 cm), released and at rest.

    **Dense reward** (``reward_mode="dense"``): reach the right bin's block, grasp it, lift it, carry it
    over the left bin's block, lower it onto it and let go (:meth:`~.base.MVBinEnv.stacking_reward`).
    """

    block_half = HALF

    def _load_task(self, options: dict) -> None:
        self.right_block, self.left_block = self.build_blocks("block", 2, HALF)
        self.blocks = [self.right_block, self.left_block]

    def _initialize_task(self, env_idx: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        for actor, bin_name in ((self.right_block, "right"), (self.left_block, "left")):
            xy = self.place_blocks(bin_name, env_idx, [HALF])[:, 0]
            z = self.bin_floor_z(bin_name, env_idx)[:, None] + HALF
            sc.set_pose(actor, torch.cat([xy, z], dim=1), torch.tensor([1.0, 0, 0, 0]).expand(b, 4))

    def evaluate(self) -> dict:
        stacked, inside = self.stack_test(self.blocks, HALF, "left")  # blocks: [right_block, left_block]
        return dict(success=stacked, right_block_in_left_bin=inside[:, 0])

    def compute_dense_reward(self, obs, action, info: dict) -> torch.Tensor:
        return self.stacking_reward(info, [self.right_block], self.left_block, HALF)

    def privileged_state(self):
        p = sc.actor_positions([self.right_block, self.left_block])
        return dict(tcp_pos=self.agent.tcp_pos, right_block_pos=p[:, 0], left_block_pos=p[:, 1])
