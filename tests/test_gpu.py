"""GPU-parallel simulation path (PhysX GPU + batched rendering). Skipped where no CUDA device exists,
unless ``MV_REQUIRE_GPU=1`` (then a machine without one fails here instead of passing by skipping)."""

from __future__ import annotations

import math
import os

import pytest
import torch

import mv_maniskill  # noqa: F401
from mv_maniskill import interface as itf
from mv_maniskill import scene as sc

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available() and os.environ.get("MV_REQUIRE_GPU") != "1",
    reason="needs a CUDA GPU (MV_REQUIRE_GPU=1 makes this a failure)",
)


def test_batched_envs_draw_noise_per_env_and_step():
    from mv_maniskill.envs import make_vec_env

    n = 8
    env = make_vec_env("MVStackLarge-v1", n, backend="gpu", obs_mode="rgb+depth")
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (n, 3, 64, 64, 3) and obs["rgb"].dtype == torch.uint8
    u = env.unwrapped
    noise = u.camera_params - torch.tensor(sc.nominal_camera_params(u.cameras), device=u.device)
    assert noise.abs().max() <= 0.01 * math.sqrt(3) + 1e-6
    assert (noise[0] - noise[1]).abs().min() > 0  # each env draws its own camera noise
    bins = u.bin_poses["left"]
    assert (bins[0] - bins[1]).abs().max() > 0
    # different envs see different images
    assert (obs["rgb"][0].float() - obs["rgb"][1].float()).abs().mean() > 0.5
    a = torch.zeros(n, 6, device=u.device)
    for _ in range(5):
        obs, r, te, tr, info = env.step(a)
    assert r.shape == (n,) and torch.allclose(r, torch.full_like(r, -itf.DEFAULT_STEP_PENALTY))
    env.close()
