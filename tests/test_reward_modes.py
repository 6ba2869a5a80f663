"""ManiSkill's reward modes on every task, in the real simulator (state observations, no rendering):
the dense reward climbs through its stages along the oracle's episodes and pays its maximum for
success, stays in the reach stage for a random policy, ``normalized_dense`` is it over its maximum,
``none`` pays nothing, the paper's sparse reward (the default) is as it was, and an unknown mode is
refused with the valid ones named."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import TASKS
from mv_maniskill import interface as itf
from mv_maniskill.scripted import LIFT, make_policy
from mv_maniskill.scripted.oracle import DESCEND_PICK
from mv_maniskill.tasks.base import DENSE_HELD, DENSE_REWARD_MAX, REWARD_MODES

ORACLE_SEEDS = (0, 1)
RANDOM_SEEDS = (100, 101)
DIP_TOL = 0.05
"""Along the oracle's episodes the dense reward never falls more than this below its best so far."""


def reward_now(env) -> float:
    """The reward of the state now (after a reset, before any step) in the env's reward mode."""
    u = env.unwrapped
    return float(u.get_reward(obs=None, action=None, info=u.get_info())[0])


def oracle_episode(env, task: str, seed: int) -> dict:
    """The oracle's episode from ``reset(seed)``: the reward at reset and after each step, the phase
    each step's action was chosen in, and each step's success flag."""
    policy = make_policy(task, "oracle")
    env.reset(seed=seed)
    policy.reset(seed=seed)
    rewards, phases, success = [reward_now(env)], [], []
    for _ in range(env.unwrapped.max_episode_steps):
        a = policy.act(env)
        phases.append(int(policy.phase[0]))
        _, r, term, trunc, info = env.step(a[0])
        rewards.append(float(r[0]))
        success.append(bool(info["success"][0]))
        if term or trunc:
            break
    return dict(rewards=np.array(rewards), phases=np.array(phases), success=np.array(success))


@pytest.fixture(scope="module", params=TASKS)
def dense_env(request):
    env = gym.make(request.param, obs_mode="state", reward_mode="dense")
    yield request.param, env
    env.close()


@pytest.mark.parametrize("seed", ORACLE_SEEDS)
def test_dense_reward_climbs_the_oracles_stages(dense_env, seed):
    task, env = dense_env
    ep = oracle_episode(env, task, seed)
    r, after_step, success = ep["rewards"], ep["rewards"][1:], ep["success"]
    assert success[-1], f"the oracle failed {task} seed {seed}"
    # before the gripper closes the tool is only reaching; once the block is lifted it is held
    assert r[0] < 1 and (after_step[ep["phases"] <= DESCEND_PICK] < 1).all()
    lifting = after_step[ep["phases"] == LIFT]
    assert len(lifting) and (lifting >= DENSE_HELD).all() and (lifting > r[0]).all()
    # success pays the maximum, which nothing else reaches
    first = int(np.argmax(success))
    assert after_step[first] == DENSE_REWARD_MAX == r.max()
    assert (after_step[success] == DENSE_REWARD_MAX).all() and (r[: first + 1] < DENSE_REWARD_MAX).all()
    # and on the way it climbs
    assert (r >= np.maximum.accumulate(r) - DIP_TOL).all(), np.round(r, 3)


@pytest.mark.parametrize("seed", RANDOM_SEEDS)
def test_a_random_policy_stays_below_the_grasp_stage(dense_env, seed):
    """Uniform random displacements and gripper commands, never terminating, for the whole episode."""
    _, env = dense_env
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    rewards = [reward_now(env)]
    for _ in range(env.unwrapped.max_episode_steps):
        a = np.zeros(itf.ACTION_DIM, np.float32)
        a[:3] = rng.uniform(-1, 1, 3)
        a[itf.OPEN if rng.random() < 0.5 else itf.CLOSE] = 1.0
        _, r, _, _, info = env.step(a)
        rewards.append(float(r[0]))
        assert not info["success"][0]
    assert 0 < min(rewards) and max(rewards) < DENSE_HELD, np.round(rewards, 3)


@pytest.mark.parametrize("task", TASKS)
def test_normalized_dense_is_dense_over_its_maximum(task):
    """Two fresh envs run the same oracle episode; one pays dense, the other normalized_dense."""
    eps = {}
    for mode in ("dense", "normalized_dense"):
        env = gym.make(task, obs_mode="state", reward_mode=mode)
        assert env.unwrapped.reward_mode == mode
        eps[mode] = oracle_episode(env, task, ORACLE_SEEDS[0])
        env.close()
    dense, norm = eps["dense"]["rewards"], eps["normalized_dense"]["rewards"]
    assert len(dense) == len(norm)
    np.testing.assert_allclose(norm, dense / DENSE_REWARD_MAX, rtol=1e-6)
    assert (norm >= 0).all() and (norm <= 1).all() and norm[-1] == 1.0


def test_reward_mode_none_pays_nothing():
    env = gym.make(TASKS[0], obs_mode="state", reward_mode="none")
    env.reset(seed=0)
    for _ in range(3):
        _, r, _, _, _ = env.step(np.array([0, 0, -1, 0, 1, 0], np.float32))
        assert torch.equal(r, torch.zeros(1))
    env.close()


def test_sparse_is_the_default_and_the_papers_reward():
    """Success at the episode's end (the oracle's terminate command) minus the step penalty, every step."""
    task = TASKS[0]
    penalty = 0.01
    env = gym.make(task, obs_mode="state", step_penalty=penalty)
    assert env.unwrapped.reward_mode == "sparse" == REWARD_MODES[0]
    policy = make_policy(task, "oracle")
    env.reset(seed=0)
    policy.reset(seed=0)
    rewards, want = [], []
    for _ in range(env.unwrapped.max_episode_steps):
        _, r, term, trunc, info = env.step(policy.act(env)[0])
        rewards.append(float(r[0]))
        want.append(float(info["success"][0] and (term[0] or trunc[0])) - penalty)
        if term or trunc:
            break
    env.close()
    assert rewards == pytest.approx(want, abs=1e-7)
    assert rewards[-1] == pytest.approx(1 - penalty) and set(np.round(rewards[:-1], 7)) == {-penalty}


def test_an_unknown_reward_mode_is_refused_with_the_valid_ones_named():
    with pytest.raises(
        ValueError, match="unknown reward_mode 'shaped'; choose one of sparse, dense, normalized_dense, none"
    ):
        gym.make(TASKS[0], obs_mode="state", reward_mode="shaped")


@pytest.mark.skipif(
    not torch.cuda.is_available() and os.environ.get("MV_REQUIRE_GPU") != "1",
    reason="needs a CUDA GPU (MV_REQUIRE_GPU=1 makes this a failure)",
)
@pytest.mark.parametrize("task", TASKS)
def test_dense_reward_is_batched_on_the_gpu(task):
    """A batch of envs on the GPU backend: one dense reward per env, on the env's device, the maximum
    where the oracle has succeeded (its terminated envs keep stepping with the terminate command)."""
    n = 4
    env = gym.make(task, num_envs=n, sim_backend="physx_cuda", obs_mode="state", reward_mode="dense")
    u = env.unwrapped
    policy = make_policy(task, "oracle", n)
    env.reset(seed=0)
    policy.reset()
    start = u.get_reward(obs=None, action=None, info=u.get_info())
    assert start.shape == (n,) and (start < 1).all()
    best = torch.zeros(n, device=u.device)
    for _ in range(u.max_episode_steps):
        a = torch.as_tensor(policy.act(env), dtype=torch.float32, device=u.device)
        _, r, _, _, info = env.step(a)
        assert r.shape == (n,) and r.device == u.device
        best = torch.maximum(best, r)
    env.close()
    success = info["success"]
    assert int(success.sum()) >= n - 1
    assert (r[success] == DENSE_REWARD_MAX).all() and (best >= DENSE_HELD).all()
