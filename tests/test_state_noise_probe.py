"""``scripts/lab/state_noise_probe.py``: the oracle (``--policy oracle``) and a state agent's
observation (``--policy run``) carry the noise asked for on the objects asked for, and nothing else,
on the real Insertion scene."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "lab"))

from state_noise_probe import NoisySolution, noisy, noisy_rows  # noqa: E402

import mv_maniskill  # noqa: E402,F401
from mv_maniskill.agents.collect import select_views  # noqa: E402
from mv_maniskill.agents.pretrain import state_positions  # noqa: E402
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


def test_a_state_agent_sees_noise_on_the_chosen_positions_only_and_consistent_offsets():
    env = gym.make("MVInsertion-v1", obs_mode="state")
    try:
        obs, _ = env.reset(seed=5)
        state = select_views(obs, [], False)["state"].astype(np.float64)
    finally:
        env.close()
    pos = state_positions(state)[0]
    assert pos.shape == (5, 3)  # the tool, three blocks, the fixture
    noise = np.random.default_rng(0).normal(0.0, 0.003, pos.shape)
    for objects, moved in (("tool", [0]), ("blocks", [1, 2, 3]), ("target", [4]), ("all", [0, 1, 2, 3, 4])):
        out = noisy(state, noisy_rows(objects, 5) * noise)
        assert out.shape == state.shape and out[0, 0] == state[0, 0]  # the gripper bit is untouched
        got = state_positions(out)[0]
        for i in range(5):
            np.testing.assert_allclose(got[i] - pos[i], noise[i] if i in moved else 0.0, atol=1e-9)
        # the offsets from the tool are those of the noisy positions
        np.testing.assert_allclose(out[0, 16:].reshape(4, 3), got[1:] - got[0], atol=1e-9)
