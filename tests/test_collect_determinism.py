"""mv-collect's promise: episode i depends only on seed + i, so a collection that is stopped and
extended holds exactly what one uninterrupted run would (state observations: fast, no rendering)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill.cli import collect
from mv_maniskill.data import EpisodeDir
from mv_maniskill.scripted import DemoConfig, make_policy, run_episode

KEYS = ("state", "gripper", "action", "reward", "terminated", "truncated", "success", "seed")


def _collect(out, episodes: int, task: str, workers: int = 1) -> dict:
    cfg = collect.CollectConfig(
        task=task, out=out, episodes=episodes, state=True, progress=False, workers=workers
    )
    return collect.collect(cfg)


def _same(a: dict, b: dict) -> bool:
    return all(a[k].shape == b[k].shape and np.array_equal(a[k], b[k]) for k in KEYS)


@pytest.mark.parametrize("task", ["MVStackLarge-v1"])
def test_extended_collection_equals_uninterrupted_one(tmp_path, task):
    # seed 0 then seed 1 in one env gives another episode 1 than seed 1 alone (before the fix)
    _collect(tmp_path / "one_run", 3, task)
    _collect(tmp_path / "extended", 1, task)
    _collect(tmp_path / "extended", 3, task)  # a new process would do the same: a new env
    a, b = EpisodeDir(tmp_path / "one_run"), EpisodeDir(tmp_path / "extended")
    assert a.indices() == b.indices() == [0, 1, 2]
    for i in range(3):
        assert _same(a.read(i), b.read(i)), f"episode {i} depends on the episodes before it"


def test_collection_in_two_processes_writes_the_same_episodes(tmp_path):
    task = "MVStackLarge-v1"
    one = _collect(tmp_path / "one", 4, task)
    seen = []
    cfg = collect.CollectConfig(
        task=task, out=tmp_path / "two", episodes=4, state=True, progress=False, workers=2
    )
    two = collect.collect(cfg, on_episode=lambda i, ep: seen.append(i))
    assert two["written"] == 4 and two["successes"] == one["successes"] and sorted(seen) == [0, 1, 2, 3]
    a, b = EpisodeDir(tmp_path / "one"), EpisodeDir(tmp_path / "two")
    assert a.meta == b.meta and b.indices() == [0, 1, 2, 3]
    for i in range(4):
        assert _same(a.read(i), b.read(i)), f"episode {i} differs when two processes record"


def test_reconfigured_env_matches_a_fresh_one():
    # what the fix relies on: with a fresh scene per episode, episode k after others equals a fresh env's episode k
    task = "MVStackLarge-v1"
    env = gym.make(task, obs_mode="state", reconfiguration_freq=1)
    policy = make_policy(task, "demo", 1, noise=DemoConfig(), seed=0)
    try:
        long = [run_episode(env, policy, s, record=True).to_arrays() for s in range(3)]
    finally:
        env.close()
    fresh = gym.make(task, obs_mode="state")
    try:
        ep = run_episode(fresh, make_policy(task, "demo", 1, noise=DemoConfig(), seed=0), 2, record=True)
    finally:
        fresh.close()
    assert _same(long[2], ep.to_arrays())


def test_a_folder_from_before_fresh_scenes_is_read_but_not_extended(tmp_path, capsys):
    out = tmp_path / "old"
    _collect(out, 1, "MVStackLarge-v1")
    meta = json.loads((out / "meta.json").read_text())
    del meta["fresh_scene_per_episode"]  # as mv-collect wrote folders before the fix
    (out / "meta.json").write_text(json.dumps(meta))
    before = EpisodeDir(out).read(0)
    _collect(out, 1, "MVStackLarge-v1")  # complete: nothing to do, accepted (scripts/main.sh re-runs)
    assert _same(EpisodeDir(out).read(0), before)
    argv = ["--task", "MVStackLarge-v1", "--out", str(out), "--episodes", "2", "--state", "--no-progress"]
    assert collect.main(argv) == 2
    assert "collect into a new folder" in capsys.readouterr().err
    assert EpisodeDir(out).indices() == [0]


def test_collected_episode_is_the_scripted_policy_run_alone(tmp_path):
    # mv-collect rolls out through the agent's Collector with the policy inside the env's wrapper; its
    # episode 1 is what run_episode gives for seed 1 with a fresh env and a fresh demonstrator
    task = "MVStackLarge-v1"
    _collect(tmp_path / "c", 2, task)
    env = gym.make(task, obs_mode="state", reconfiguration_freq=1)
    try:
        ep = run_episode(env, make_policy(task, "demo", 1, noise=DemoConfig(), seed=0), 1, record=True)
    finally:
        env.close()
    assert _same(EpisodeDir(tmp_path / "c").read(1), ep.to_arrays())


def test_scripted_wrapper_takes_a_one_env_policy():
    from mv_maniskill.scripted.vector import ScriptedPolicyWrapper

    env = gym.make("MVStackLarge-v1", obs_mode="state")
    try:
        with pytest.raises(ValueError, match="the env holds 1 envs but the scripted policy is for 2"):
            ScriptedPolicyWrapper(env, make_policy("MVStackLarge-v1", num_envs=2))
    finally:
        env.close()


def test_batched_scripted_policy_restarts_with_maniskill_autoreset():
    # the GPU path (ManiSkillVectorEnv over a batched env, policy inside it), here on one CPU env:
    # ManiSkillVectorEnv autoresets a finished env with a partial reset (options env_idx), which must
    # start the oracle's next episode; an oracle left in its DONE phase would terminate at once
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    from mv_maniskill.agents.collect import Collector
    from mv_maniskill.envs import sync_time_limit
    from mv_maniskill.interface import PaperObservationWrapper
    from mv_maniskill.scripted.vector import ScriptedVectorPolicy, scripted_wrapper

    task = "MVStackLarge-v1"
    env = PaperObservationWrapper(sync_time_limit(gym.make(task, num_envs=1, obs_mode="state")))
    env = scripted_wrapper(make_policy(task, "oracle", 1))(env)
    envs = ManiSkillVectorEnv(env, 1, auto_reset=True, ignore_terminations=False)
    try:
        col = Collector(envs, ScriptedVectorPolicy(envs), [])
        eps = []
        while len(eps) < 3:
            eps += [ep for _, ep in col.step()]
    finally:
        envs.close()
    # the oracle solves Stacking I in about 25 steps (README: 24.6 mean over 200 seeds)
    assert [bool(ep["success"]) for ep in eps] == [True, True, True]
    assert all(15 <= len(ep["action"]) <= 40 for ep in eps)
