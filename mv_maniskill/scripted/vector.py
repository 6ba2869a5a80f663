"""Scripted policies on a vector env, through the one rollout path (:class:`~mv_maniskill.agents.collect.Collector`).

A scripted policy reads the simulator, which lives beside the env (in each CPU worker process, or
in the one GPU-batched env), so it is kept there: :class:`ScriptedPolicyWrapper` wraps the env and
holds its policy (a reset starts the policy's next episode, seeded with the reset's seed, as
:func:`.run_episode` does; a partial reset only those envs'), and :class:`ScriptedVectorPolicy` is
the collector's side, asking for the actions with ``VectorEnv.call``::

    policy = make_policy("MVStackLarge-v1", "demo", num_envs=1, seed=0)
    envs = make_vec_env("MVStackLarge-v1", 2, wrappers=[scripted_wrapper(policy)])
    collector = Collector(envs, ScriptedVectorPolicy(envs), view_idx=[0, 1, 2])

On the GPU the policy is one batched policy for all envs (``make_policy(task, kind, num_envs=N)``,
``make_vec_env(task, N, backend="gpu", wrappers=[scripted_wrapper(policy)])``); there the collector
autoresets, so episodes are not tied to given seeds. ``mv-collect`` and ``mv-scripted-eval`` roll out
this way on CPU workers (episode i reset with seed + i).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable, Iterator, Sequence
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np

from .oracle import PickPlaceOracle


class ScriptedPolicyWrapper(gym.Wrapper):
    """An env with its own copy of a scripted ``policy`` beside it, one policy env per env of the task
    (one for a CPU worker's env, ``num_envs`` for a GPU-batched one).

    ``reset(seed=s)`` starts new episodes of the policy in every env, seeded with ``s`` (the
    demonstrator's errors depend on ``s`` only; an unseeded reset draws them from the policy's stream);
    ``reset(options={"env_idx": idx})``, ManiSkill's partial reset (``ManiSkillVectorEnv`` autoresets
    finished envs so), starts new episodes in those envs only. ``scripted_action()`` is the policy's
    (num_envs, 6) action now.
    """

    def __init__(self, env: gym.Env, policy: PickPlaceOracle):
        super().__init__(env)
        n = int(getattr(env.unwrapped, "num_envs", 1))
        if policy.n != n:
            raise ValueError(f"the env holds {n} envs but the scripted policy is for {policy.n}")
        self.policy = copy.deepcopy(policy)  # every env its own phases and error stream

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        idx = (options or {}).get("env_idx")
        if idx is None:
            self.policy.reset(seed=seed)
        else:
            mask = np.zeros(self.policy.n, bool)
            mask[np.asarray(idx.cpu() if hasattr(idx, "cpu") else idx)] = True
            self.policy.reset(mask)
        return obs, info

    def scripted_action(self) -> np.ndarray:
        return self.policy.act(self.env.unwrapped)


def scripted_wrapper(policy: PickPlaceOracle) -> Callable[[gym.Env], ScriptedPolicyWrapper]:
    """``env -> ScriptedPolicyWrapper(env, policy)`` (picklable, for ``make_vec_env(wrappers=...)``)."""
    return partial(ScriptedPolicyWrapper, policy=policy)


class ScriptedVectorPolicy:
    """The collector's policy for a vector env whose envs are wrapped in :class:`ScriptedPolicyWrapper`
    (each CPU worker's env, or the GPU-batched env inside ``ManiSkillVectorEnv``): ``act(obs)`` returns
    every env's scripted action (the observation is not read: the policies read the simulator) and a
    value of 0 for each."""

    def __init__(self, envs: gym.vector.VectorEnv):
        self.envs = envs

    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        out = self.envs.call("scripted_action")
        # Gymnasium's vector envs answer one (1, 6) action per worker, ManiSkillVectorEnv the whole batch
        actions = np.concatenate(out) if isinstance(out, tuple) else np.asarray(out)
        return actions.astype(np.float32), np.zeros(len(actions), np.float32)


def scripted_episodes(
    task: str,
    policy: PickPlaceOracle,
    seeds: Iterable[int],
    *,
    workers: int = 1,
    view_idx: Sequence[int] = (),
    use_depth: bool = False,
    **env_kwargs: Any,
) -> Iterator[dict[str, np.ndarray]]:
    """One episode of the one-env scripted ``policy`` per reset seed in ``seeds`` (in the order they
    finish), rolled out by :func:`~mv_maniskill.agents.collect.seeded_episodes` on ``workers`` CPU env
    workers that each hold a copy of the policy; ``env_kwargs`` go to ``make_vec_env``."""
    from ..agents.collect import seeded_episodes

    return seeded_episodes(
        task,
        ScriptedVectorPolicy,
        seeds,
        workers=workers,
        view_idx=view_idx,
        use_depth=use_depth,
        wrappers=[scripted_wrapper(policy)],
        **env_kwargs,
    )
