"""Stacking II."""

from __future__ import annotations

import torch

from .. import scene as sc
from .base import MVBinEnv
from .registry import register_task

HALF = 0.019
"""Half edge of the small blocks (3.8 cm edge)."""
NUM_RIGHT = 6
PLACEMENT_MARGIN = 0.005
"""Gap (m) between blocks in the right bin: 6 blocks of 3.8 cm then fail to fit about once in 200 000
layouts (1 cm fails about once in 800), and every failure is retried."""


@register_task("MVStackSmall-v1", max_episode_steps=60)
class MVStackSmallEnv(MVBinEnv):
    """**Task:** Stacking II. Pick one of the six small blocks in the right bin and stack it on the small
    block in the left bin. The blocks are smaller than in Stacking I, which lowers the margin for error.

    **Randomisation (every episode):**

    - six 3.8 cm blocks, blue or orange, at uniformly random non-overlapping positions in the right bin
      (at least 5 mm apart, 3 cm from the walls; an env whose layout jams is drawn again, that env
      only, and after five jammed layouts it gets a fixed 3 x 2 grid over the bin instead,
      ``info["placement_fallback"]``); one 3.8 cm block, blue or orange, at a uniformly random
      position in the left bin; blocks axis-aligned;
    - bin positions: uniform noise of ±0.025, ±0.05, ±0.05 m in x, y, z;
    - each camera's position, look-at point and up vector: uniform noise of std ``camera_noise``.

    Blocks may lie closer than the open fingers need (1.6 cm past each face plus 1.2 cm finger
    thickness along y), so picking the right block is part of the task; the oracle picks the block
    with the most room beside it along y (:func:`mv_maniskill.scene.freest_block`).

    **Episode:** at most 60 steps (the oracle needs about 38); the terminate command ends it earlier.

    **Success** (judged at the end of the episode, on the terminate command or at the time limit):
    two blocks are in the left bin, one resting on the bin floor and the other on top of it (its
    centre within the lower block's footprint, 3.8 cm higher to within 1.2 cm), released and at rest.

    **Dense reward** (``reward_mode="dense"``): reach the freest right-bin block (the oracle's choice),
    grasp it, lift it, carry it over the left bin's block, lower it onto it and let go
    (:meth:`~.base.MVBinEnv.stacking_reward`); any right-bin block held or placed counts, the one
    furthest along.
    """

    block_half = HALF

    def _load_task(self, options: dict) -> None:
        self.right_blocks = self.build_blocks("small_block", NUM_RIGHT + 1, HALF)
        self.left_block = self.right_blocks.pop()
        self.blocks = [*self.right_blocks, self.left_block]

    def _initialize_task(self, env_idx: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        q = torch.tensor([1.0, 0, 0, 0]).expand(b, 4)
        right_xy = self.place_blocks("right", env_idx, [HALF] * NUM_RIGHT, margin=PLACEMENT_MARGIN)
        left_xy = self.place_blocks("left", env_idx, [HALF])
        for bin_name, xy, actors in (
            ("right", right_xy, self.right_blocks),
            ("left", left_xy, [self.left_block]),
        ):
            z = self.bin_floor_z(bin_name, env_idx)[:, None] + HALF
            for k, actor in enumerate(actors):
                sc.set_pose(actor, torch.cat([xy[:, k], z], dim=1), q)

    def _right_positions(self) -> torch.Tensor:
        return sc.actor_positions(self.right_blocks)  # (N, 6, 3)

    def evaluate(self) -> dict:
        stacked, inside = self.stack_test(self.blocks, HALF, "left")  # blocks: [*right_blocks, left_block]
        moved = inside[:, :NUM_RIGHT].any(dim=1)
        return dict(success=stacked, right_block_in_left_bin=moved)

    def compute_dense_reward(self, obs, action, info: dict) -> torch.Tensor:
        return self.stacking_reward(info, self.right_blocks, self.left_block, HALF)

    def privileged_state(self):
        return dict(
            tcp_pos=self.agent.tcp_pos,
            right_blocks_pos=self._right_positions().flatten(1),
            left_block_pos=sc.actor_positions([self.left_block])[:, 0],
        )
