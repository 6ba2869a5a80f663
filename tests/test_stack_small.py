"""Stacking II (MVStackSmall-v1): hand-placed success cases, placement, seeded resets."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import put, settle

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import scene as sc
from mv_maniskill.scene import PlacementError, grasp_room, place_with_retries
from mv_maniskill.scripted import solution_for
from mv_maniskill.tasks.stack_small import HALF, PLACEMENT_MARGIN


@pytest.fixture(scope="module")
def env():
    e = gym.make("MVStackSmall-v1", obs_mode="state")
    yield e
    e.close()


def test_block_on_block_in_left_bin_is_success(env):
    env.reset(seed=0)
    u = env.unwrapped
    lower = u.left_block.pose.p[0].tolist()
    put(u.right_blocks[0], [lower[0], lower[1], lower[2] + 2 * HALF + 0.001])
    assert settle(env)["success"]


def test_side_by_side_in_left_bin_is_not_success(env):
    env.reset(seed=1)
    u = env.unwrapped
    x, y, z = u.left_block.pose.p[0].tolist()
    centre = u.bin_poses["left"][0].tolist()
    side = 1.0 if y < centre[1] else -1.0  # towards the bin centre, so both fit
    put(u.right_blocks[0], [x, y + side * (2 * HALF + 0.01), z])
    out = settle(env)
    assert out["right_block_in_left_bin"] and not out["success"]


def test_stacked_in_right_bin_is_not_success(env):
    env.reset(seed=2)
    u = env.unwrapped
    x, y, z = u.right_blocks[1].pose.p[0].tolist()
    put(u.right_blocks[0], [x, y, z + 2 * HALF + 0.001])
    out = settle(env)
    # the pair really is stacked (one block 3.8 cm above the other), only in the wrong bin
    p0, p1 = u.right_blocks[0].pose.p[0], u.right_blocks[1].pose.p[0]
    assert abs(float(p0[2] - p1[2]) - 2 * HALF) < 0.005
    assert not out["success"]


def test_placement_never_overlaps_in_500_resets(env):
    """7 blocks: the 6 right ones at least PLACEMENT_MARGIN apart (Chebyshev distance between square
    footprints), every block inside its bin with the 3 cm wall margin, resting on the floor."""
    u = env.unwrapped
    lim = sc.BIN_INNER / 2 - HALF - sc.WALL_MARGIN + 1e-4
    for seed in range(500):
        env.reset(seed=seed)
        right = torch.stack([b.pose.p[0] for b in u.right_blocks]).numpy()
        left = u.left_block.pose.p[0].numpy()
        for p, name in [(q, "right") for q in right] + [(left, "left")]:
            d = p - u.bin_poses[name][0].numpy()
            assert np.abs(d[:2]).max() <= lim, (seed, name, d)
            assert abs(d[2] - HALF) < 1e-3, (seed, name, d)
        gap = np.abs(right[:, None, :2] - right[None, :, :2]).max(axis=-1) + np.eye(6)
        assert gap.min() >= 2 * HALF + PLACEMENT_MARGIN - 1e-5, seed


def test_placement_that_cannot_fit_raises_clearly():
    # at most 4 x 4 blocks of 3.8 cm fit 5 mm apart: their centres lie in a 16.2 cm square (bin minus
    # wall margins), and 4.3 cm apart only 4 fit along each side
    with pytest.raises(PlacementError, match="without overlap"):
        place_with_retries(torch.zeros(1, 2), [HALF] * 17, margin=PLACEMENT_MARGIN, tries=64)


def test_grasp_room_measures_the_gap_beside_each_block():
    # blocks 0 and 1 side by side along y (centres 6 cm apart: 4.1 cm from 0's centre to 1's face);
    # block 2 far away in x, so it does not limit anyone
    pos = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.06, 0.0], [0.2, 0.0, 0.0]]])
    room = grasp_room(pos, HALF)[0]
    assert room[0] == pytest.approx(0.06 - HALF)
    assert room[1] == pytest.approx(0.06 - HALF)
    assert torch.isinf(room[2])


def test_seeded_reset_repeats_and_oracle_picks_a_right_block(env):
    u = env.unwrapped
    env.reset(seed=7)
    a = torch.stack([b.pose.p[0] for b in u.blocks]).clone()
    sol = solution_for(env)
    sol.begin(u, np.ones(1, bool))
    pick, place = sol.held(u), sol.place(u)
    env.reset(seed=8)
    env.reset(seed=7)
    b = torch.stack([b.pose.p[0] for b in u.blocks])
    assert torch.equal(a, b)
    assert u.in_bin(pick, "right").item()
    assert place[0, 2].item() == pytest.approx(u.left_block.pose.p[0, 2].item() + 2 * HALF)
