"""Acting in a vectorised Gymnasium env: the CEM policy, exploration, episode assembly, evaluation.

Works with any ``gymnasium.vector.VectorEnv`` whose observations follow
:mod:`mv_maniskill.interface` (numpy dict, env dimension first), in either autoreset mode:

- ``NEXT_STEP`` (Gymnasium's default): the step that ends an episode returns its final observation;
  the next ``step`` call resets that env, ignores its action and returns the first observation of
  the new episode with reward 0. That step is not a transition and is not recorded.
- ``SAME_STEP``: the ending step returns the new episode's first observation; the final observation
  and info are in ``info["final_obs"]`` (Gymnasium: an object array of per-env dicts) or
  ``info["final_observation"]`` (ManiSkill's GPU ``ManiSkillVectorEnv``: a batched dict), and
  ``info["final_info"]``.

Torch tensors (ManiSkill's GPU vector env) are converted to numpy on arrival.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from mv_maniskill import interface
from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.curriculum import Start
from mv_maniskill.agents.networks import QNetwork, obs_to_tensors
from mv_maniskill.data import episode_arrays


@dataclass
class ExplorationConfig:
    """Exploration around the CEM action while collecting."""

    epsilon: float = 0.03
    """Probability of replacing the CEM action by a random action. Random actions are the costly part
    of exploration on pick-and-place (a random "open" drops a carried block): the scripted oracle
    succeeds in 39 of 40 Stacking I episodes with the default noise alone, 24 with epsilon 0.03 on top,
    10 with epsilon 0.1 and no noise (``scripts/lab/exploration_cost.py``)."""
    noise_std: float = 0.2
    """Gaussian noise on each displacement component, with standard deviation ``noise_std`` times the
    component's magnitude, floored at ``noise_floor`` (noise in proportion to the move, as the
    demonstrator's). A fixed std of 0.1 (1 cm per step, also in the last millimetres of a grasp) took
    the oracle to 0 of 40 successes, and the online episodes of a state_mlp run to 1-3 %."""
    noise_floor: float = 0.1
    """Smallest move magnitude (action units) the noise is scaled by."""
    random_terminate_prob: float = 0.02
    """Probability that a random action has its terminate command on (open/close are fair coins). Kept
    small: at 0.1 with epsilon 0.2 half of all 36-step episodes ended by a random terminate."""

    def __post_init__(self) -> None:
        ranges = {  # written so that NaN fails every one
            "epsilon": (0 <= self.epsilon <= 1, "a probability in [0, 1]"),
            "noise_std": (0 <= self.noise_std < float("inf"), "finite and at least 0"),
            "noise_floor": (0 <= self.noise_floor < float("inf"), "finite and at least 0"),
            "random_terminate_prob": (0 <= self.random_terminate_prob <= 1, "a probability in [0, 1]"),
        }
        for name, (ok, valid) in ranges.items():
            if not ok:
                raise ValueError(f"exploration.{name} must be {valid}, got {getattr(self, name)}")


def autoreset_mode(envs: gym.vector.VectorEnv) -> gym.vector.AutoresetMode:
    mode = envs.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
    return mode if isinstance(mode, gym.vector.AutoresetMode) else gym.vector.AutoresetMode(mode)


def to_numpy(x: Any) -> np.ndarray:
    """A numpy array from a numpy array, a scalar or a (possibly CUDA) torch tensor."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def select_views(obs: Any, view_idx: Sequence[int], use_depth: bool) -> dict[str, np.ndarray]:
    """Keep only the agent's views (and depth only if it uses depth) of a batched observation.

    A flat state observation (``obs_mode="state"``: the gripper bit first, then privileged positions;
    for the ``state_mlp`` diagnosis only) becomes ``{"state", "gripper"}``.
    """
    if not isinstance(obs, dict):
        state = to_numpy(obs).astype(np.float32)
        return {"state": state, "gripper": state[:, :1].copy()}
    if "state" in obs:
        return {k: to_numpy(obs[k]).astype(np.float32) for k in ("state", "gripper")}
    out = {
        "rgb": to_numpy(obs["rgb"])[:, list(view_idx)],
        "gripper": to_numpy(obs["gripper"]).astype(np.float32),
    }
    if use_depth:
        out["depth"] = to_numpy(obs["depth"])[:, list(view_idx)]
    return out


class QPolicy:
    """Greedy CEM policy of a Q-network, optionally restricted to a subset of its views; ``proposer``
    (a module mapping the observation's state (B, D) to actions (B, 6), as
    :class:`mv_maniskill.agents.bc.BCNet`'s ``act``) adds its action to CEM's candidates."""

    def __init__(
        self,
        qnet: QNetwork,
        cem: CEMSampler,
        generator: torch.Generator,
        view_mask: Sequence[bool] | None = None,
        proposer=None,
    ):
        self.qnet, self.cem, self.generator = qnet, cem, generator
        self.view_mask = None if view_mask is None else torch.as_tensor(view_mask, dtype=torch.bool)
        self.proposer = proposer

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, 6) and their Q-values (B,) for view-selected numpy observations."""
        self.qnet.eval()
        device = next(self.qnet.parameters()).device
        state = self.qnet.encode(obs_to_tensors(obs, device, self.qnet.uses_depth), self.view_mask)
        proposals = None
        if self.proposer is not None:
            proposals = self.proposer(torch.as_tensor(obs["state"]))[:, None]
        a, s = self.cem.select(
            lambda x: self.qnet.score(state, x), len(obs["gripper"]), self.generator, device, proposals
        )
        return a.cpu().numpy(), torch.sigmoid(s).cpu().numpy()


class EpisodeSeededQPolicy(QPolicy):
    """A :class:`QPolicy` whose CEM draws for an env's step ``t`` of the episode reset with seed ``s``
    come from a generator seeded with ``(base_seed, s, t)`` alone, each env acted on by itself: an
    episode then depends on its reset seed only, not on which episodes share the batch or came before
    (``mv-collect --policy agent`` keeps its promise that a stopped and extended collection, or one
    with more workers, holds the same episodes). The :class:`Collector` calls :meth:`act_at`."""

    def __init__(self, qnet: QNetwork, cem: CEMSampler, base_seed: int = 0):
        super().__init__(qnet, cem, torch.Generator())
        self.base_seed = int(base_seed)

    def draw_seed(self, episode_seed: int, step: int) -> int:
        """The CEM generator's seed at step ``step`` of the episode reset with ``episode_seed``."""
        return int(np.random.SeedSequence([self.base_seed, episode_seed, step]).generate_state(1)[0])

    def act_at(
        self, obs: dict[str, np.ndarray], episode_seeds: Sequence[int], steps: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`QPolicy.act` one env at a time; env ``i`` is at step ``steps[i]`` of the episode
        reset with ``episode_seeds[i]`` (-1, an env with no episode left: its action is unused)."""
        actions, values = [], []
        for i in range(len(obs["gripper"])):
            self.generator.manual_seed(self.draw_seed(max(int(episode_seeds[i]), 0), int(steps[i])))
            a, q = self.act(_index(obs, slice(i, i + 1)))
            actions.append(a)
            values.append(q)
        return np.concatenate(actions), np.concatenate(values)


def explore(actions: np.ndarray, config: ExplorationConfig, rng: np.random.Generator) -> np.ndarray:
    """Epsilon-random actions and displacement noise in proportion to the move around ``actions`` (B, 6)."""
    a = actions.copy()
    scale = np.maximum(np.abs(a[:, :3]), config.noise_floor) * config.noise_std
    a[:, :3] = np.clip(a[:, :3] + rng.normal(0.0, 1.0, a[:, :3].shape) * scale, -1, 1)
    rand = rng.random(len(a)) < config.epsilon
    if rand.any():
        n = int(rand.sum())
        r = np.zeros((n, interface.ACTION_DIM), np.float32)
        r[:, :3] = rng.uniform(-1, 1, (n, 3))
        r[:, interface.OPEN] = rng.random(n) < 0.5
        r[:, interface.CLOSE] = rng.random(n) < 0.5
        r[:, interface.TERMINATE] = rng.random(n) < config.random_terminate_prob
        a[rand] = r
    return a.astype(np.float32)


def _index(tree: Any, i: int) -> Any:
    if isinstance(tree, dict):
        return {k: _index(v, i) for k, v in tree.items()}
    return tree[i]


class _EpisodeBuffer:
    def __init__(self, first_obs: dict[str, np.ndarray]):
        self.frames = [first_obs]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []

    def add(self, action, obs, reward, term, trunc) -> None:
        self.actions.append(np.asarray(action, np.float32))
        self.frames.append(obs)
        self.rewards.append(float(reward))
        self.terminated.append(bool(term))
        self.truncated.append(bool(trunc))

    def episode(self, success: bool, seed: int) -> dict[str, np.ndarray]:
        return episode_arrays(
            self.frames, self.actions, self.rewards, self.terminated, self.truncated, success, seed
        )


def _success(info: dict[str, Any], i: int, reward: float) -> bool:
    if "success" in info and ("_success" not in info or info["_success"][i]):
        return bool(info["success"].reshape(-1)[i])
    return reward > 0.5


def _numpy_info(info: dict[str, Any]) -> dict[str, Any]:
    """``success`` / ``_success`` of a step's info as numpy, converted once per step (not once per env)."""
    return {k: to_numpy(info[k]) for k in ("success", "_success") if k in info}


def _final_obs(info: dict[str, Any]) -> dict[str, np.ndarray] | Any:
    """A step's final observations, batched dicts converted to numpy once per step: with hundreds of
    GPU envs ending together, one copy of the batch instead of one copy per finished env."""
    final = info["final_obs"] if "final_obs" in info else info["final_observation"]
    if isinstance(final, dict):
        return {k: to_numpy(v) for k, v in final.items()}
    if isinstance(final, torch.Tensor):  # ManiSkill's vector env, flat state observations
        return to_numpy(final)
    return final


class _SeedStarts:
    """``reset_seeds`` as starts: each seed once, with no prefix; None once every seed is taken."""

    def __init__(self, seeds: Iterable[int]):
        self.seeds = iter(seeds)

    def next_start(self) -> Start | None:
        seed = next(self.seeds, None)
        return None if seed is None else Start(int(seed), np.zeros((0, interface.ACTION_DIM), np.float32))

    def report(self, start: Start, success: bool) -> None:
        pass


class Collector:
    """Steps a vector env with a policy and returns finished episodes in the episode-file format.

    ``policy``: anything with ``act(obs) -> (actions (N, 6), values (N,))`` (:class:`QPolicy`, the
    scripted policies' :class:`~mv_maniskill.scripted.vector.ScriptedVectorPolicy`).
    ``explore_config=None`` acts greedily. Episodes hold only the views in ``view_idx`` (and depth
    only with ``use_depth``). Partial episodes are lost if the collector is discarded.

    ``reset_seeds``: episodes with exactly these reset seeds, each env taking the next one when its
    episode ends (the vector env must have ``autoreset_mode=DISABLED``; the collector resets the
    finished envs itself, ``options={"reset_mask": ...}``); an env with no seed left stops collecting
    (its actions are still sent, and ignored) and :attr:`exhausted` says when all have stopped.
    Without it the env autoresets and episodes record seed -1 (the collector does not see the seeds).

    ``starts``: a start sampler (:class:`~mv_maniskill.agents.curriculum.ReverseCurriculum`: its
    ``next_start()`` gives a seed and a ``prefix`` of actions, its ``report(start, success)`` hears
    each episode's outcome), also with ``autoreset_mode=DISABLED``: each env resets with the start's
    seed and is sent its prefix (the policy's actions for that env are replaced, nothing is recorded,
    :attr:`replayed` counts those steps); the episode is recorded from the state the prefix leaves.
    """

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        policy: QPolicy,
        view_idx: Sequence[int],
        use_depth: bool = False,
        explore_config: ExplorationConfig | None = None,
        seed: int = 0,
        reset_seeds: Iterable[int] | None = None,
        starts: Any = None,
    ):
        self.envs, self.policy, self.view_idx, self.use_depth = envs, policy, list(view_idx), use_depth
        self.explore_config = explore_config
        self.mode = autoreset_mode(envs)
        disabled = self.mode == gym.vector.AutoresetMode.DISABLED
        if reset_seeds is not None and starts is not None:
            raise ValueError("reset_seeds and starts are two ways to choose resets; give one")
        self.restartable = reset_seeds is None  # a list of seeds, once taken, is not drawn again
        if reset_seeds is not None:
            starts = _SeedStarts(reset_seeds)
        if disabled != (starts is not None):
            raise ValueError(
                "reset_seeds and a vector env with autoreset_mode DISABLED go together, and so do starts "
                "(the collector then resets each finished env with the next seed); without them the env "
                f"must autoreset (NEXT_STEP or SAME_STEP), got {self.mode.name}"
            )
        self.starts = starts
        self.replayed = 0
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        n = envs.num_envs
        self.pending_reset = np.zeros(n, bool)
        self.transitions = 0
        self.last_q = np.zeros(n, np.float32)
        # the reset seed of each env's current episode (-1: begun by an autoreset); active: still collecting
        self.episode_seeds = np.full(n, -1, np.int64)
        self.active = np.ones(n, bool)
        # with starts: each env's current start and the actions of its prefix still to send
        self.current_starts: list[Start | None] = [None] * n
        self.prefix: list[np.ndarray] = [np.zeros((0, interface.ACTION_DIM), np.float32)] * n
        if starts is not None:
            obs, _ = envs.reset(seed=[self._take_start(i) for i in range(n)])
        else:
            obs, _ = envs.reset(seed=seed)
        self.obs = select_views(obs, self.view_idx, use_depth)
        self.buffers = [_EpisodeBuffer(_index(self.obs, i)) for i in range(n)]

    def _take_start(self, i: int) -> int | None:
        """Env ``i``'s next start from ``starts``: its prefix queued, its seed returned; None when
        there is none left (the env then stops collecting)."""
        start = self.starts.next_start()
        self.current_starts[i] = start
        self.active[i] = start is not None
        self.episode_seeds[i] = -1 if start is None else start.seed
        self.prefix[i] = np.zeros((0, interface.ACTION_DIM), np.float32) if start is None else start.prefix
        return None if start is None else int(start.seed)

    @property
    def exhausted(self) -> bool:
        """With ``reset_seeds``: every seed's episode is finished (no env is collecting any more)."""
        return not self.active.any()

    def restart(self, seed: int) -> int:
        """Reset every env with ``seed`` (after something else, an evaluation, stepped them) and start
        fresh episodes; returns how many transitions of the unfinished episodes were dropped."""
        if not self.restartable:
            raise ValueError("restart is for autoresetting envs; a collector with reset_seeds resets its own")
        dropped = sum(len(b.actions) for b in self.buffers)
        if self.starts is not None:  # fresh starts (the dropped ones are not reported)
            obs, _ = self.envs.reset(seed=[self._take_start(i) for i in range(self.envs.num_envs)])
        else:
            obs, _ = self.envs.reset(seed=seed)
        self.obs = select_views(obs, self.view_idx, self.use_depth)
        self.buffers = [_EpisodeBuffer(_index(self.obs, i)) for i in range(self.envs.num_envs)]
        self.pending_reset[:] = False
        return dropped

    def state_dict(self) -> dict[str, Any]:
        """The exploration RNG and the acting policy's CEM generator (what a resumed run must restore
        to act as an uninterrupted one would from the next reset on); with a start sampler, the
        prefix steps replayed so far (so :attr:`replayed` counts the whole run)."""
        state: dict[str, Any] = {"rng": self.rng.bit_generator.state}
        if hasattr(self.policy, "generator"):
            state["policy_generator"] = self.policy.generator.get_state()
        if self.restartable and self.starts is not None:
            state["replayed"] = self.replayed
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        if "policy_generator" in state:
            self.policy.generator.set_state(state["policy_generator"])
        self.replayed = int(state.get("replayed", self.replayed))

    def _final_frames(self, final: Any):
        """``i -> env i's final observation`` (the agent's views) from a step's final observations:
        a batched dict (ManiSkill's vector env) has its views selected once for the whole batch,
        Gymnasium's one observation per env (an object array) one env at a time."""
        if isinstance(final, dict) or (isinstance(final, np.ndarray) and final.dtype != object):
            views = select_views(final, self.view_idx, self.use_depth)
            return lambda i: _index(views, i)

        def one(i: int) -> dict[str, np.ndarray]:
            o = final[i]
            batch = (
                {k: np.asarray(v)[None] for k, v in o.items()} if isinstance(o, dict) else np.asarray(o)[None]
            )
            return _index(select_views(batch, self.view_idx, self.use_depth), 0)

        return one

    def step(self) -> list[tuple[int, dict[str, np.ndarray]]]:
        """One vector step; returns ``(env index, episode)`` for each episode it finished."""
        replaying = np.array([len(p) > 0 for p in self.prefix])
        if replaying.all():  # every env sends a start's prefix: nothing for the policy to choose
            actions = np.zeros((self.envs.num_envs, interface.ACTION_DIM), np.float32)
        else:
            if hasattr(self.policy, "act_at"):  # acts on what each env's episode is (EpisodeSeededQPolicy)
                steps = [len(b.actions) for b in self.buffers]
                actions, self.last_q = self.policy.act_at(self.obs, self.episode_seeds, steps)
            else:
                actions, self.last_q = self.policy.act(self.obs)
            if self.explore_config is not None:
                actions = explore(actions, self.explore_config, self.rng)
        for i in np.flatnonzero(replaying):  # a start's prefix: its recorded action, then the next
            actions[i], self.prefix[i] = self.prefix[i][0], self.prefix[i][1:]
        obs, reward, term, trunc, info = self.envs.step(actions)
        obs = select_views(obs, self.view_idx, self.use_depth)
        reward, term, trunc = (
            to_numpy(reward).reshape(-1),
            to_numpy(term).reshape(-1),
            to_numpy(trunc).reshape(-1),
        )
        finished = []
        finished_prefix: list[int] = []
        done_any = bool(((term | trunc) & self.active).any())
        same_step = self.mode == gym.vector.AutoresetMode.SAME_STEP
        step_info = _numpy_info(info) if done_any else {}
        if done_any and same_step:
            final_frame = self._final_frames(_final_obs(info))
            final_info = _numpy_info(info.get("final_info", {}))
        for i in range(self.envs.num_envs):
            if not self.active[i]:
                continue
            if self.pending_reset[i]:
                self.buffers[i] = _EpisodeBuffer(_index(obs, i))
                self.pending_reset[i] = False
                continue
            done = bool(term[i] or trunc[i])
            if replaying[i]:  # not the agent's transition: the episode begins where the prefix ends
                self.replayed += 1
                if done:  # a prefix that ended its episode (not a start's): start another
                    finished_prefix.append(i)
                elif not len(self.prefix[i]):
                    self.buffers[i] = _EpisodeBuffer(_index(obs, i))
                continue
            if done and same_step:
                last = final_frame(i)
                success = _success(final_info, i, float(reward[i]))
            else:
                last = _index(obs, i)
                success = _success(step_info, i, float(reward[i])) if done else False
            self.buffers[i].add(actions[i], last, reward[i], term[i], trunc[i])
            self.transitions += 1
            if done:
                finished.append((i, self.buffers[i].episode(success, int(self.episode_seeds[i]))))
                if self.starts is not None:
                    self.starts.report(self.current_starts[i], success)
                if same_step:
                    self.buffers[i] = _EpisodeBuffer(_index(obs, i))
                elif self.starts is None:
                    self.pending_reset[i] = True
        ended = [i for i, _ in finished] + finished_prefix
        if self.starts is not None and ended:
            obs = self._reset_finished(ended)
        self.obs = obs
        return finished

    def _reset_finished(self, ended: list[int]) -> dict[str, np.ndarray]:
        """Reset the envs in ``ended`` with the next seeds; those left without one stop collecting (they
        are reset unseeded all the same: a vector env without autoreset refuses to step an ended env).
        Returns the batch's observation with theirs replaced by the new episodes' first."""
        seeds: list[int | None] = [None] * self.envs.num_envs
        mask = np.zeros(self.envs.num_envs, bool)
        mask[ended] = True
        for i in ended:
            seeds[i] = self._take_start(i)
        new, _ = self.envs.reset(seed=seeds, options={"reset_mask": mask})
        new = select_views(new, self.view_idx, self.use_depth)
        for i in ended:
            self.buffers[i] = _EpisodeBuffer(_index(new, i))
        return new


def seeded_episodes(
    task: str,
    policy_for: Callable[[gym.vector.VectorEnv], Any],
    seeds: Iterable[int],
    *,
    workers: int = 1,
    view_idx: Sequence[int] = (),
    use_depth: bool = False,
    wrappers: Sequence[Callable[[gym.Env], gym.Env]] = (),
    **env_kwargs: Any,
) -> Iterator[dict[str, np.ndarray]]:
    """One episode per reset seed in ``seeds`` (in the order they finish), rolled out by the
    :class:`Collector` with the policy ``policy_for(envs)`` on ``workers`` CPU env workers (fewer when
    there are fewer seeds), each wrapped in ``wrappers``; ``env_kwargs`` go to ``make_vec_env``. The
    envs are closed when the iterator ends or is closed (mv-collect's and mv-scripted-eval's rollouts)."""
    from mv_maniskill.envs import make_vec_env

    seeds = list(seeds)
    envs = make_vec_env(
        task,
        max(1, min(workers, len(seeds))),
        wrappers=wrappers,
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
        **env_kwargs,
    )
    try:
        col = Collector(envs, policy_for(envs), view_idx, use_depth=use_depth, reset_seeds=seeds)
        while not col.exhausted:
            for _, ep in col.step():
                yield ep
    finally:
        envs.close()


def evaluate(
    envs: gym.vector.VectorEnv,
    policy: QPolicy,
    view_idx: Sequence[int],
    num_episodes: int,
    use_depth: bool = False,
    seed: int = 0,
    episodes_out: list[dict[str, np.ndarray]] | None = None,
) -> dict[str, float]:
    """Greedy success rate and return over ``num_episodes`` episodes (the first ones of each env, so
    short episodes are not over-counted); ``episodes_out``: a list that receives those episodes.
    Envs without autoreset (``DISABLED``) reset with seeds ``seed``, ``seed + 1``, ... in turn."""
    disabled = autoreset_mode(envs) == gym.vector.AutoresetMode.DISABLED
    col = Collector(
        envs, policy, view_idx, use_depth, None, seed, itertools.count(seed) if disabled else None
    )
    per_env = -(-num_episodes // envs.num_envs)
    counts = np.zeros(envs.num_envs, int)
    eps: list[dict[str, np.ndarray]] = []
    while counts.min() < per_env:
        for i, ep in col.step():
            if counts[i] < per_env:
                eps.append(ep)
                counts[i] += 1
    eps = eps[:num_episodes]
    if episodes_out is not None:
        episodes_out.extend(eps)
    return {
        "eval/success": float(np.mean([e["success"] for e in eps])),
        "eval/return": float(np.mean([e["reward"].sum() for e in eps])),
        "eval/length": float(np.mean([len(e["action"]) for e in eps])),
        "eval/terminated": float(np.mean([bool(e["terminated"][-1]) for e in eps])),
        "eval/episodes": float(len(eps)),
    }
