"""Collection in both autoreset modes, on a tiny counting env and on the synthetic env."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from mv_maniskill.agents import CEMSampler, ModelConfig, build_qnetwork
from mv_maniskill.agents.collect import Collector, ExplorationConfig, QPolicy, evaluate
from mv_maniskill.data import validate_episode
from mv_maniskill.envs import make_vec_env
from mv_maniskill.synthetic import MVSyntheticEnv


class CountingEnv(gym.Env):
    """Frame pixels = step index within the episode; episodes last ``length`` steps, then time out."""

    def __init__(self, length: int):
        self.length = length
        self.observation_space = gym.spaces.Dict(
            {
                "rgb": gym.spaces.Box(0, 255, (3, 4, 4, 3), np.uint8),
                "gripper": gym.spaces.Box(0, 1, (1,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1, 1, (6,), np.float32)

    def _obs(self):
        return {"rgb": np.full((3, 4, 4, 3), self.t, np.uint8), "gripper": np.zeros(1, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        return self._obs(), 1.0 if done else -0.05, False, done, {"success": done}


@pytest.mark.parametrize("mode", [gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP])
def test_episodes_are_whole_in_both_autoreset_modes(mode):
    envs = gym.vector.SyncVectorEnv([lambda n=n: CountingEnv(2 + n) for n in range(2)], autoreset_mode=mode)
    qnet = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=8, channels=4), 3, 4)
    col = Collector(envs, QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0)), [0, 1, 2])
    got = {0: [], 1: []}
    for _ in range(12):
        for i, ep in col.step():
            got[i].append(ep)
    for i, eps in got.items():
        length = 2 + i
        assert len(eps) >= 2
        for ep in eps:
            validate_episode(ep)
            np.testing.assert_array_equal(ep["rgb"][:, 0, 0, 0, 0], np.arange(length + 1))
            assert ep["truncated"][-1] and not ep["truncated"][:-1].any() and not ep["terminated"].any()
            assert bool(ep["success"])


@pytest.mark.parametrize("mode", [gym.vector.AutoresetMode.NEXT_STEP, gym.vector.AutoresetMode.SAME_STEP])
def test_restart_drops_unfinished_episodes_and_starts_whole_ones(mode):
    # env 0's episodes last 3 steps, env 1's 4. After 5 vector steps, with SAME_STEP autoreset env 0
    # holds 2 transitions of its second episode and env 1 holds 1; with NEXT_STEP the step after an
    # episode's end only resets, so env 0 holds 1 and env 1 none
    envs = gym.vector.SyncVectorEnv([lambda n=n: CountingEnv(3 + n) for n in range(2)], autoreset_mode=mode)
    qnet = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=8, channels=4), 3, 4)
    col = Collector(envs, QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0)), [0, 1, 2])
    for _ in range(5):
        col.step()
    same = mode == gym.vector.AutoresetMode.SAME_STEP
    assert col.restart(seed=1) == (2 if same else 1) + (1 if same else 0)
    got = {0: [], 1: []}
    for _ in range(8):
        for i, ep in col.step():
            got[i].append(ep)
    for i, eps in got.items():  # every episode after the restart starts at frame 0 and is whole
        assert eps and all(len(ep["action"]) == 3 + i for ep in eps)
        for ep in eps:
            np.testing.assert_array_equal(ep["rgb"][:, 0, 0, 0, 0], np.arange(3 + i + 1))


def test_synthetic_env_collection_and_eval():
    envs = make_vec_env("MVSynthetic-v0", 3)
    qnet = build_qnetwork(ModelConfig(encoder="mv_qagg", embed_dim=8, channels=4), 3, 16)
    policy = QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0))
    col = Collector(envs, policy, [0, 1, 2], explore_config=ExplorationConfig(epsilon=1.0), seed=0)
    eps = [ep for _ in range(20) for _, ep in col.step()]
    assert eps and sum(len(e["action"]) for e in eps) <= col.transitions <= 60
    for ep in eps:
        validate_episode(ep)
        assert ep["rgb"].shape[1:] == (3, 16, 16, 3)
        assert ep["terminated"][-1] or ep["truncated"][-1]
    got: list = []
    out = evaluate(make_vec_env("MVSynthetic-v0", 2), policy, [0, 1, 2], 5, seed=1, episodes_out=got)
    assert out["eval/episodes"] == 5 and len(got) == 5
    for ep in got:  # the success flag is the env's: +1 on the last step exactly when solved
        validate_episode(ep)
        assert bool(ep["success"]) == (ep["reward"][-1] > 0.5)
    assert out["eval/success"] == np.mean([bool(e["success"]) for e in got])
    assert out["eval/length"] == np.mean([len(e["action"]) for e in got])


def test_synthetic_env_no_single_view_determines_the_target():
    # two states differing only in z look the same from the shoulder, differently from left and right
    env = MVSyntheticEnv()
    env.reset(seed=0)
    env.target[:] = (0.1, 0.2, -0.5)
    a = env._obs()["rgb"]
    env.target[2] = 0.5
    b = env._obs()["rgb"]
    assert (a[0] == b[0]).all() and (a[1] != b[1]).any() and (a[2] != b[2]).any()


class TorchBatchedFinalObs(gym.vector.VectorWrapper):
    """Mimics ManiSkill's GPU vector env: torch outputs, batched ``final_observation`` dict."""

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return {k: torch.as_tensor(v) for k, v in obs.items()}, info

    def step(self, actions):
        obs, r, term, trunc, info = self.env.step(actions)
        if "final_obs" in info:
            done = info.pop("_final_obs")
            final = info.pop("final_obs")
            batched = {
                k: np.stack([final[i][k] if done[i] else obs[k][i] for i in range(len(done))]) for k in obs
            }
            info["final_observation"] = {k: torch.as_tensor(v) for k, v in batched.items()}
        t = torch.as_tensor
        return {k: t(v) for k, v in obs.items()}, t(r), t(term), t(trunc), info


def test_torch_vector_env_with_batched_final_observation():
    base = gym.vector.SyncVectorEnv(
        [lambda n=n: CountingEnv(2 + n) for n in range(2)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    envs = TorchBatchedFinalObs(base)
    qnet = build_qnetwork(ModelConfig(encoder="mv_siamese", embed_dim=8, channels=4), 3, 4)
    col = Collector(envs, QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0)), [0, 1, 2])
    eps = [(i, ep) for _ in range(8) for i, ep in col.step()]
    assert len(eps) >= 4
    for i, ep in eps:
        np.testing.assert_array_equal(ep["rgb"][:, 0, 0, 0, 0], np.arange(2 + i + 1))
        assert bool(ep["success"])


@pytest.mark.parametrize("num_envs", [2, 16])
def test_final_observations_are_copied_once_per_step_however_many_envs_end(num_envs, monkeypatch):
    # every env's episode lasts 3 steps, so all of them end together on steps 3 and 6; the batched torch
    # final observation must be converted a fixed number of times per step, not once per finished env
    import mv_maniskill.agents.collect as collect

    base = gym.vector.SyncVectorEnv(
        [lambda: CountingEnv(3) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    envs = TorchBatchedFinalObs(base)
    qnet = build_qnetwork(ModelConfig(encoder="mv_siamese", embed_dim=8, channels=4), 3, 4)
    col = Collector(envs, QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0)), [0, 1, 2])
    calls = []
    real = collect.to_numpy
    # count the conversions of torch tensors (device-to-host copies on a GPU); numpy passes through
    monkeypatch.setattr(
        collect, "to_numpy", lambda x: (calls.append(1) if isinstance(x, torch.Tensor) else None) or real(x)
    )
    per_step, eps = [], []
    for _ in range(6):
        calls.clear()
        eps += col.step()
        per_step.append(len(calls))
    assert len(eps) == 2 * num_envs
    for _, ep in eps:  # whole episodes that end on the true final frame (3), not the reset frame (0)
        np.testing.assert_array_equal(ep["rgb"][:, 0, 0, 0, 0], np.arange(4))
        assert bool(ep["success"])
    assert per_step[2] == per_step[5] <= 10  # the same few conversions at 2 and at 16 envs
    assert per_step[2] > per_step[0]  # the end steps also convert the final observations, once


def test_synthetic_env_passes_gymnasium_checks_and_is_registered():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("MVSynthetic-v0", obs_mode="rgb+depth", cameras=("left", "right"))
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert obs["rgb"].shape == (2, 16, 16, 3) and obs["depth"].dtype == np.uint16


def test_exploration_noise_is_in_proportion_to_the_move():
    from mv_maniskill.agents.collect import explore

    # displacements 0.5, 0 and -1 with noise_std 0.2 and floor 0.1: stds 0.1, 0.02 and 0.2
    a = np.tile(np.array([[0.5, 0.0, -1.0, 1.0, 0.0, 0.0]], np.float32), (20_000, 1))
    out = explore(a, ExplorationConfig(epsilon=0.0, noise_std=0.2, noise_floor=0.1), np.random.default_rng(0))
    np.testing.assert_allclose(out[:, :2].std(0), [0.1, 0.02], rtol=0.03)
    # the -1 component is clipped at the bound: its noise only goes inward (a half-normal)
    assert (out[:, 2] >= -1).all() and abs((out[:, 2] + 1).mean() - 0.2 * np.sqrt(2 / np.pi) / 2) < 0.005
    np.testing.assert_array_equal(out[:, 3:], a[:, 3:])  # no random action at epsilon 0: bits kept
    rand = explore(a, ExplorationConfig(epsilon=1.0, random_terminate_prob=0.0), np.random.default_rng(0))
    assert (rand[:, 5] == 0).all() and 0.45 < rand[:, 3].mean() < 0.55


def test_the_timing_loop_steps_exactly_and_resets_single_envs():
    from mv_maniskill.envs import random_actions, steps_per_second

    class Counting(gym.Wrapper):
        steps = resets = 0

        def step(self, a):
            Counting.steps += 1
            return self.env.step(a)

        def reset(self, **kw):
            Counting.resets += 1
            return self.env.reset(**kw)

    env = Counting(MVSyntheticEnv())  # 4-step episodes
    rate = steps_per_second(env, 10, warmup=2, actions=lambda rng: np.zeros(6, np.float32))
    assert (
        rate > 0 and Counting.steps == 12 and Counting.resets == 1 + 3
    )  # zero moves: every episode runs 4 steps
    Counting.steps = Counting.resets = 0
    steps_per_second(env, 10, actions=lambda rng: np.zeros(6, np.float32), reset_on_end=False)
    assert Counting.steps == 10 and Counting.resets == 1
    a = random_actions(np.random.default_rng(0), 4000)
    assert a.shape == (4000, 6) and np.all(np.abs(a[:, :3]) <= 1)
    assert set(np.unique(a[:, 3:])) <= {0.0, 1.0}
    np.testing.assert_allclose(a[:, 3:].mean(0), [0.1, 0.1, 0.02], atol=0.015)


class SeededLengthEnv(CountingEnv):
    """A counting env whose episode length is 2 + seed % 3 and whose frames carry the seed (green)."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.seed_seen = -1 if seed is None else seed
        self.length = 2 + (seed % 3 if seed is not None else 5)
        return self._obs(), info

    def _obs(self):
        obs = super()._obs()
        obs["rgb"][..., 1] = getattr(self, "seed_seen", 0) % 256
        return obs


class StillPolicy:
    def act(self, obs):
        n = len(obs["gripper"])
        return np.zeros((n, 6), np.float32), np.zeros(n, np.float32)


def test_reset_seeds_give_one_whole_episode_per_seed_and_then_stop():
    # two envs and five seeds: lengths 2 + seed % 3 = 3, 4, 2, 3, 4; each env takes the next seed as it finishes
    envs = gym.vector.SyncVectorEnv(
        [lambda: SeededLengthEnv(0) for _ in range(2)], autoreset_mode=gym.vector.AutoresetMode.DISABLED
    )
    seeds = [10, 11, 12, 13, 14]
    col = Collector(envs, StillPolicy(), [0, 1, 2], reset_seeds=seeds)
    got, steps = [], 0
    while not col.exhausted:
        got += [ep for _, ep in col.step()]
        steps += 1
    assert sorted(int(ep["seed"]) for ep in got) == seeds
    for ep in got:
        s = int(ep["seed"])
        np.testing.assert_array_equal(
            ep["rgb"][:, 0, 0, 0, 0], np.arange(2 + s % 3 + 1)
        )  # whole, from frame 0
        assert (ep["rgb"][..., 1] == s).all()  # every frame is that seed's episode
    # env 0: seeds 10 (3 steps), 12 (2), 14 (4) = 9 steps; env 1: 11 (4), 13 (3) = 7 steps
    assert steps == 9 and col.transitions == 16
    assert all(not col.step() for _ in range(3))  # exhausted: nothing more is recorded


def test_reset_seeds_and_disabled_autoreset_go_together():
    def vec(mode):
        return gym.vector.SyncVectorEnv([lambda: CountingEnv(2)], autoreset_mode=mode)

    with pytest.raises(ValueError, match="reset_seeds and a vector env with autoreset_mode DISABLED"):
        Collector(vec(gym.vector.AutoresetMode.NEXT_STEP), StillPolicy(), [0], reset_seeds=[0])
    with pytest.raises(ValueError, match="got DISABLED"):
        Collector(vec(gym.vector.AutoresetMode.DISABLED), StillPolicy(), [0])


class FlatCountingEnv(gym.Env):
    """A flat state observation (gripper bit first, then the step index); episodes time out after 3 steps."""

    observation_space = gym.spaces.Box(-10, 10, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (6,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, 0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        return np.array([0.0, self.t], np.float32), 0.0, False, self.t >= 3, {}


def test_flat_state_episodes_are_whole_with_same_step_autoreset():
    # the final observation of a flat-state env arrives as Gymnasium's object array of per-env arrays
    envs = gym.vector.SyncVectorEnv(
        [FlatCountingEnv for _ in range(2)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )
    col = Collector(envs, StillPolicy(), [])
    eps = [ep for _ in range(7) for _, ep in col.step()]
    assert len(eps) == 4  # two per env (steps 3 and 6)
    for ep in eps:
        np.testing.assert_array_equal(ep["state"][:, 1], [0, 1, 2, 3])
        assert ep["truncated"][-1] and int(ep["seed"]) == -1
