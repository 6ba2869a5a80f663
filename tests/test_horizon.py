"""The reward horizon can be learned: on every task the oracle's discounted return from the first
state of its episode, from the rewards the env really paid, is at least 0.3 under the learner's
default gamma and the env's default step penalty (so neither default can change without the other).
With QT-Opt's grasping numbers (gamma 0.9, penalty 0.05) it would be 0: the clipped value of a state
more than 10 steps before success."""

import gymnasium as gym
import numpy as np
import pytest

import mv_maniskill  # noqa: F401
from mv_maniskill import interface as itf
from mv_maniskill.agents.config import TrainConfig
from mv_maniskill.agents.targets import returns_to_go
from mv_maniskill.scripted import make_policy, run_episode
from mv_maniskill.tasks import TASKS

SEEDS = (0, 1, 2)


@pytest.mark.parametrize("task", TASKS)
def test_oracle_return_from_the_first_state(task):
    gamma = TrainConfig().gamma
    assert gamma == itf.DEFAULT_GAMMA
    env = gym.make(task, obs_mode="state")
    assert env.unwrapped.step_penalty == itf.DEFAULT_STEP_PENALTY
    policy = make_policy(task, "oracle", 1, seed=0)
    try:
        returns = []
        for seed in SEEDS:
            ep = run_episode(env, policy, seed)
            assert ep.success, f"{task}: the oracle failed seed {seed}"
            returns.append(float(returns_to_go(np.array(ep.rewards), gamma)[0]))
    finally:
        env.close()
    # by hand for a 36-step success: 0.98^35 * (1 - 0.005) - 0.005 * (1 - 0.98^35) / 0.02 = 0.36
    assert min(returns) >= 0.3, f"{task}: oracle returns {returns}"
    old = returns_to_go(np.array([-0.05] * 35 + [0.95]), 0.9)[0]
    assert max(old, 0.0) < 0.05  # what the old defaults left to learn from the first state
