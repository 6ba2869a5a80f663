"""Scripted policies on a vector env, through the one rollout path (:class:`~mv_maniskill.agents.collect.Collector`).

A scripted policy reads the simulator, which lives in the vector env's worker processes, so it is
kept there: :class:`ScriptedPolicyWrapper` wraps each worker's env and holds that env's policy (a
reset starts the policy's next episode, seeded with the reset's seed, as :func:`.run_episode` does),
and :class:`ScriptedVectorPolicy` is the collector's side, asking every worker for its action with
Gymnasium's ``VectorEnv.call``::

    policy = make_policy("MVStackLarge-v1", "demo", num_envs=1, seed=0)
    envs = make_vec_env("MVStackLarge-v1", 2, wrappers=[scripted_wrapper(policy)])
    collector = Collector(envs, ScriptedVectorPolicy(envs), view_idx=[0, 1, 2])

``mv-collect`` records its demonstrations this way (one worker or several).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np

from .oracle import PickPlaceOracle


class ScriptedPolicyWrapper(gym.Wrapper):
    """An env with its own copy of a one-env scripted ``policy`` beside it: ``reset(seed=s)`` starts a
    new episode of the policy seeded with ``s`` (the demonstrator's errors depend on ``s`` only; an
    unseeded reset draws them from the policy's stream), ``scripted_action()`` is its (6,) action now."""

    def __init__(self, env: gym.Env, policy: PickPlaceOracle):
        super().__init__(env)
        if policy.n != 1:
            raise ValueError(f"ScriptedPolicyWrapper needs a policy for one env, got one for {policy.n}")
        self.policy = copy.deepcopy(policy)  # every env its own phases and error stream

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.policy.reset(seed=seed)
        return obs, info

    def scripted_action(self) -> np.ndarray:
        return self.policy.act(self.env.unwrapped)[0]


def scripted_wrapper(policy: PickPlaceOracle) -> Callable[[gym.Env], ScriptedPolicyWrapper]:
    """``env -> ScriptedPolicyWrapper(env, policy)`` (picklable, for ``make_vec_env(wrappers=...)``)."""
    return partial(ScriptedPolicyWrapper, policy=policy)


class ScriptedVectorPolicy:
    """The collector's policy for a vector env whose workers are wrapped in :class:`ScriptedPolicyWrapper`:
    ``act(obs)`` returns every worker's scripted action (the observation is not read: the policies
    read the simulator) and a value of 0 for each."""

    def __init__(self, envs: gym.vector.VectorEnv):
        self.envs = envs

    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        actions = np.stack(self.envs.call("scripted_action")).astype(np.float32)
        return actions, np.zeros(len(actions), np.float32)
