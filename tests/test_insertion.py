"""Insertion (MVInsertion-v1): hand-placed success cases, fixture geometry and placement."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
from helpers import put, settle

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import scene as sc
from mv_maniskill.tasks import insertion as ins


@pytest.fixture(scope="module")
def env():
    e = gym.make("MVInsertion-v1", obs_mode="state")
    yield e
    e.close()


def seat(env, dy: float = 0.0) -> list[float]:
    """Where block 0's centre goes to rest on the floor of the slot ``dy`` along the row from the middle."""
    x, y, z = env.unwrapped.slot_position()[0].tolist()
    return [x, y + dy, z + 0.001]


def test_slot_geometry_matches_the_paper():
    assert ins.SLOT - 2 * ins.HALF == pytest.approx(0.009)  # 9 mm of clearance for the 5 cm cube
    assert ins.SLOT_DEPTH < ins.HALF * 2  # slots shallower than the block
    # the whole fixture fits in the bin with room to move in both directions
    assert all(sc.BIN_INNER / 2 - h - ins.FIXTURE_WALL_GAP > 0.015 for h in ins.FIXTURE_HALF)


def test_fixture_is_built_from_boxes(env):
    comp = env.unwrapped.fixture._objs[0].find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
    shapes = comp.collision_shapes
    assert len(shapes) == 1 + 2 + (ins.NUM_SLOTS + 1)  # base, two long walls, the cross walls
    assert all(isinstance(s, sapien.physx.PhysxCollisionShapeBox) for s in shapes)
    assert not comp.kinematic and 0.5 < comp.mass < 2.0


def test_block_seated_in_middle_slot_is_success(env):
    env.reset(seed=0)
    put(env.unwrapped.blocks[0], seat(env))
    out = settle(env)
    assert out["block_seated"] and out["fixture_in_left_bin"] and out["success"]


def test_block_off_centre_within_clearance_still_seats(env):
    # 3.5 mm off in x and y is inside the 4.5 mm clearance: the block drops onto the slot floor
    env.reset(seed=1)
    x, y, z = seat(env)
    put(env.unwrapped.blocks[0], [x + 0.0035, y - 0.0035, z + 0.003])
    assert settle(env)["success"]


def test_block_in_side_slot_is_not_success(env):
    env.reset(seed=2)
    put(env.unwrapped.blocks[0], seat(env, dy=ins.PITCH))
    out = settle(env)
    block = env.unwrapped.blocks[0].pose.p[0]
    assert abs(float(block[2]) - seat(env)[2]) < 0.003  # it did go down into the side slot
    assert not out["success"] and not out["block_seated"]


def test_block_resting_on_top_of_the_fixture_is_not_success(env):
    # turned 45 degrees, the cube's 7.1 cm diagonal cannot enter the 5.9 cm slot: it rests on the rim
    env.reset(seed=3)
    x, y, z = seat(env)
    put(env.unwrapped.blocks[0], [x, y, z + ins.SLOT_DEPTH + 0.01], yaw=math.pi / 4)
    out = settle(env)
    block = env.unwrapped.blocks[0].pose.p[0]
    assert float(block[2]) > seat(env)[2] + 0.01  # it is still up on the walls
    assert out["block_above_middle_slot"] and not out["success"]


def test_fixture_pushed_out_of_the_left_bin_is_not_success(env):
    # the fixture with a block seated in its middle slot, but on the ground in front of the bins
    env.reset(seed=4)
    u = env.unwrapped
    put(u.fixture, [0.85, 0.2, 0.0])
    put(u.blocks[0], [0.85, 0.2, ins.BASE + ins.HALF + 0.001])
    out = settle(env)
    assert out["block_seated"] and not out["fixture_in_left_bin"] and not out["success"]


@pytest.mark.parametrize("resets", [50, pytest.param(200, marks=pytest.mark.slow)])
def test_fixture_and_blocks_placement_over_resets(env, resets):
    u = env.unwrapped
    lim = np.array(sc.BIN_INNER / 2 - np.array(ins.FIXTURE_HALF) - ins.FIXTURE_WALL_GAP) + 1e-4
    seen = []
    for seed in range(resets):
        env.reset(seed=seed)
        f = u.fixture.pose.p[0].numpy()
        d = f - u.bin_poses["left"][0].numpy()
        assert np.all(np.abs(d[:2]) <= lim) and abs(d[2]) < 1e-4, (seed, d)
        assert torch.allclose(u.fixture.pose.q[0], torch.tensor([1.0, 0, 0, 0]))
        blocks = torch.stack([b.pose.p[0] for b in u.blocks]).numpy()
        gap = np.abs(blocks[:, None, :2] - blocks[None, :, :2]).max(axis=-1) + np.eye(3)
        assert gap.min() >= 2 * ins.HALF + 0.01 - 1e-5, seed
        assert u.in_bin(torch.tensor(blocks)[None], "right").all()
        seen.append(d[:2])
        assert not u.evaluate()["success"].item()
    # the fixture position really varies over (most of) its range
    spread = np.ptp(np.array(seen), axis=0)
    assert np.all(spread > 1.5 * lim * 0.8), spread
