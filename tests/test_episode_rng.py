"""Per-env episode randomness (tasks.base.episode_draws): an env's bins, cameras, layout and block colours
come from its own episode seed only, so a seed gives the same scene at any batch size and position in
the batch (on CPU and, by the same CPU generators, on GPU), and a CPU env draws exactly that scene."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch
from mani_skill.envs.utils.randomization.batched_rng import BatchedRNG

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import interface as itf
from mv_maniskill import scene as sc
from mv_maniskill.tasks import insertion as ins
from mv_maniskill.tasks import stack_large as sl
from mv_maniskill.tasks import stack_small as ss
from mv_maniskill.tasks.base import MVBinEnv, episode_draws

SEED = 1234
OTHERS = [7, 99, 3, 2**31 - 5, 0, 42, 17]
SEEDS8 = OTHERS[:4] + [SEED] + OTHERS[4:]
"""Eight episode seeds, ``SEED`` the 5th."""
N_BLOCKS = {"MVStackLarge-v1": 2, "MVStackSmall-v1": ss.NUM_RIGHT + 1, "MVInsertion-v1": ins.NUM_BLOCKS}


class _Batch:
    """The env's own draw methods on a batch of per-env generators, without a simulator."""

    episode_generators = MVBinEnv.episode_generators
    episode_rand = MVBinEnv.episode_rand
    placement_draw = MVBinEnv.placement_draw

    def __init__(self, generators):
        self._episode_generators = list(generators)
        self.device = torch.device("cpu")


def reference_scene(task: str, seeds, env_idx=None) -> dict[str, torch.Tensor]:
    """What each env's reset draws, in the env's order: colours, bins, cameras, then the task's layout,
    for a batch of envs whose episode seeds are ``seeds``, reset at ``env_idx`` (default: all)."""
    rngs = BatchedRNG.from_seeds(seeds)  # as ManiSkill builds _batched_episode_rng
    env_idx = torch.arange(len(seeds)) if env_idx is None else torch.as_tensor(env_idx)
    colors, gens = episode_draws([rngs[int(i)] for i in env_idx], [len(sc.BLOCK_COLORS)] * N_BLOCKS[task])
    all_gens = [None] * len(seeds)
    for i, g in zip(env_idx.tolist(), gens):
        all_gens[i] = g
    batch = _Batch(all_gens)
    b = len(env_idx)
    out = dict(colors=torch.as_tensor(colors))
    for name in ("left", "right"):
        out[f"bin_{name}"] = torch.tensor(sc.BIN_CENTERS[name]) + sc.sample_bin_offsets(b, 1.0, gens)
    out["cameras"] = torch.tensor(sc.nominal_camera_params(itf.CAMERAS))[None] + sc.camera_param_noise(
        b, len(itf.CAMERAS), 0.01, gens
    )

    def place(bin_name, halves, **kw):
        return sc.place_objects(
            out[f"bin_{bin_name}"][:, :2], halves, env_idx=env_idx, draw=batch.placement_draw(env_idx), **kw
        ).xy

    if task == "MVStackLarge-v1":
        out["right_xy"] = place("right", [sl.HALF])
        out["left_xy"] = place("left", [sl.HALF])
    elif task == "MVStackSmall-v1":
        out["right_xy"] = place("right", [ss.HALF] * ss.NUM_RIGHT, margin=ss.PLACEMENT_MARGIN)
        out["left_xy"] = place("left", [ss.HALF])
    else:
        out["right_xy"] = place("right", [ins.HALF] * ins.NUM_BLOCKS)
        lim = sc.BIN_INNER / 2 - torch.tensor(ins.FIXTURE_HALF) - ins.FIXTURE_WALL_GAP
        out["fixture_xy"] = out["bin_left"][:, :2] + (batch.episode_rand(env_idx, 2) * 2 - 1) * lim
    return out


@pytest.mark.parametrize("task", list(N_BLOCKS))
def test_an_env_scene_does_not_depend_on_the_batch(task):
    batch = reference_scene(task, SEEDS8)
    solo = reference_scene(task, [SEED])
    for key, v in solo.items():
        assert torch.equal(batch[key][4], v[0]), key
        assert not torch.equal(batch[key][3], v[0]) or key == "colors", key  # other seeds: other scenes
    # a partial reset of envs 6, 4 and 1 (in that order) gives each the scene of its own seed
    part = reference_scene(task, SEEDS8, env_idx=[6, 4, 1])
    for key, v in part.items():
        for row, env in enumerate([6, 4, 1]):
            assert torch.equal(v[row], batch[key][env]), key


def _scene(u) -> dict[str, torch.Tensor]:
    out = dict(
        colors=u.block_color_idx.clone(),
        bin_left=u.bin_poses["left"].clone(),
        bin_right=u.bin_poses["right"].clone(),
        cameras=u.camera_params.clone(),
    )
    if hasattr(u, "fixture"):
        out["right_xy"] = torch.stack([blk.pose.p[:, :2] for blk in u.blocks], dim=1)
        out["fixture_xy"] = u.fixture.pose.p[:, :2].clone()
    else:
        right = u.right_blocks if hasattr(u, "right_blocks") else [u.right_block]
        out["right_xy"] = torch.stack([blk.pose.p[:, :2] for blk in right], dim=1)
        out["left_xy"] = u.left_block.pose.p[:, None, :2].clone()
    return out


def _shown_colors(u) -> torch.Tensor:
    """(K, 4) the base colour each block's render material holds (env 0)."""
    rows = []
    for actor, _ in u._recolorable:
        comp = actor._objs[0].find_component_by_type(sapien.render.RenderBodyComponent)
        rows.append(comp.render_shapes[0].material.base_color)
    return torch.tensor(rows)


@pytest.mark.parametrize("task", list(N_BLOCKS))
def test_a_cpu_env_draws_the_scene_of_its_episode_seed(task):
    """The single CPU env reset with seed s shows the scene the batched draw gives env 5 of 8 with seed s."""
    want = {k: v[4:5] for k, v in reference_scene(task, SEEDS8).items()}
    env = gym.make(task, obs_mode="state")
    u = env.unwrapped
    try:
        for first in (True, False):  # the first reset builds the scene; a later one only re-draws it
            env.reset(seed=SEED)
            got = _scene(u)
            assert got.keys() == want.keys()
            for key in want:
                torch.testing.assert_close(got[key], want[key].to(got[key].dtype), atol=1e-6, rtol=0, msg=key)
            palette = torch.tensor(sc.BLOCK_COLORS)
            torch.testing.assert_close(_shown_colors(u), palette[got["colors"][0]])
            if first:
                env.reset(seed=SEED + 1)
                assert not torch.equal(_scene(u)["bin_left"], got["bin_left"])
    finally:
        env.close()


@pytest.mark.parametrize("cameras", [("shoulder",), ("right", "shoulder")])
def test_a_camera_subset_sees_the_scene_of_all_three_cameras(cameras):
    """An env that renders only some cameras (sv_shoulder's, sv_rgbd's) resets seed s to the scene
    of the three-camera env: the same bins, colours and blocks, and each of its cameras where the
    three-camera env puts that camera (noise is drawn for every camera, rendered or not)."""
    want = {k: v[4:5] for k, v in reference_scene("MVStackLarge-v1", SEEDS8).items()}
    env = gym.make("MVStackLarge-v1", obs_mode="state", cameras=cameras)
    try:
        env.reset(seed=SEED)
        got = _scene(env.unwrapped)
    finally:
        env.close()
    want["cameras"] = want["cameras"][:, itf.camera_indices(cameras)]
    assert got.keys() == want.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key].to(got[key].dtype), atol=1e-6, rtol=0, msg=key)


def test_successive_resets_differ_and_seeds_repeat():
    env = gym.make("MVStackSmall-v1", obs_mode="state")
    u = env.unwrapped
    try:
        env.reset(seed=5)
        a = _scene(u)
        env.reset(seed=6)
        b = _scene(u)
        env.reset(seed=5)
        c = _scene(u)
        for key in a:
            assert torch.equal(a[key], c[key]), key
            if key != "colors":
                assert not torch.equal(a[key], b[key]), key
        # reset(seed=s); reset() repeats (Gymnasium), and the unseeded reset is a new scene
        env.reset(seed=5)
        d1 = _scene(u)
        env.reset()
        e1 = _scene(u)
        env.reset(seed=5)
        env.reset()
        e2 = _scene(u)
        for key in a:
            assert torch.equal(e1[key], e2[key]), key
        assert not torch.equal(d1["right_xy"], e1["right_xy"])
        # colours change from episode to episode: each block shows both colours over a few seeds
        seen = []
        for s in range(12):
            env.reset(seed=100 + s)
            seen.append(u.block_color_idx[0].clone())
            torch.testing.assert_close(_shown_colors(u), torch.tensor(sc.BLOCK_COLORS)[seen[-1]])
        seen = torch.stack(seen)
        assert (seen.amin(dim=0) == 0).all() and (seen.amax(dim=0) == 1).all()
    finally:
        env.close()


def test_the_scene_ignores_torch_global_rng_without_enhanced_determinism():
    env = gym.make("MVInsertion-v1", obs_mode="state", enhanced_determinism=False)
    u = env.unwrapped
    try:
        torch.manual_seed(0)
        env.reset(seed=3)
        a = _scene(u)
        torch.manual_seed(1)
        env.reset(seed=3)
        b = _scene(u)
        for key in a:
            assert torch.equal(a[key], b[key]), key
        env.reset()  # unseeded, episode RNG not renewed by ManiSkill: still a fresh scene
        assert not torch.equal(_scene(u)["right_xy"], a["right_xy"])
    finally:
        env.close()


def test_rand_rows_checks_its_batch():
    gens = [torch.Generator().manual_seed(s) for s in range(3)]
    with pytest.raises(ValueError, match="3 generators for a batch of 2"):
        sc.sample_bin_offsets(2, 1.0, gens)
    assert sc.rand_rows([], (4, 2)).shape == (0, 4, 2)
    assert np.isfinite(sc.camera_param_noise(3, 2, 0.01, gens).numpy()).all()
