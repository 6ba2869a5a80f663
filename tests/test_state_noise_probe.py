"""``scripts/lab/state_noise_probe.py --policy oracle``: the oracle reads each object through the
noise asked for, and nothing else, on the real Insertion scene."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "lab"))

from state_noise_probe import NoisySolution  # noqa: E402

import mv_maniskill  # noqa: E402,F401
from mv_maniskill.scripted import make_policy, run_episode  # noqa: E402
from mv_maniskill.scripted.solutions import solution_for  # noqa: E402


def test_noisy_solution_offsets_only_the_chosen_estimate_by_a_bias_fixed_per_episode():
    env = gym.make("MVInsertion-v1", obs_mode="state")
    try:
        env.reset(seed=5)
        u = env.unwrapped
        inner = solution_for(env)
        noisy = NoisySolution(inner, 0.003, "episode", "place", np.random.default_rng(0))
        noisy.begin(u, np.ones(1, bool))
        expect = np.random.default_rng(0).normal(0.0, 0.003, (2, 1, 3))[1]  # "held" is drawn first
        np.testing.assert_allclose(noisy.place(u) - inner.place(u), expect, atol=1e-6)
        np.testing.assert_allclose(noisy.place(u) - inner.place(u), expect, atol=1e-6)  # the same bias again
        torch.testing.assert_close(noisy.held(u), inner.held(u))  # held is exact
        step = NoisySolution(inner, 0.003, "step", "held", np.random.default_rng(1))
        step.begin(u, np.ones(1, bool))
        d1, d2 = step.held(u) - inner.held(u), step.held(u) - inner.held(u)
        assert float((d1 - d2).abs().max()) > 1e-4  # drawn afresh on every read
    finally:
        env.close()


def test_the_oracle_through_noiseless_estimates_acts_as_the_oracle():
    episodes = []
    for wrap in (False, True):  # a fresh env each (PhysX keeps contact history through a plain reset)
        env = gym.make("MVInsertion-v1", obs_mode="state")
        try:
            policy = make_policy("MVInsertion-v1", "oracle")
            if wrap:
                policy.solution = NoisySolution(
                    solution_for(env), 0.0, "step", "both", np.random.default_rng(0)
                )
            episodes.append(run_episode(env, policy, seed=5))
        finally:
            env.close()
    plain, through = episodes
    assert plain.success and through.success and len(plain) == len(through)
    np.testing.assert_array_equal(np.array(plain.actions), np.array(through.actions))
