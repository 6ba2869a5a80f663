"""The QT-Opt update step: online Q-network, two target networks, Adam, checkpointable state.

Beyond QT-Opt's clipped double-Q targets, the field's sample-efficiency recipes are options here
(each measured in the ablation of docs/recipe.md): n-step returns and the Monte-Carlo lower bound
(:mod:`.targets`, with the replay), random-shift augmentation (:mod:`.augment`), and a conservative
term that regresses the Q-values of uniformly random actions toward 0, the lowest return
(Q-Transformer's treatment of actions the data never tried), against over-estimation.
"""

from __future__ import annotations

import copy
import os
import random
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn
from torch.profiler import record_function

from mv_maniskill.agents.augment import random_shift
from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.losses import q_loss
from mv_maniskill.agents.networks import QNetwork, State, bf16_supported, obs_to_tensors
from mv_maniskill.agents.targets import compute_targets
from mv_maniskill.interface import ACTION_DIM


@dataclass
class LearnerConfig:
    """Optimisation settings of the learner. The discount factor is the replay's (``TrainConfig.gamma``):
    the replay computes every stored step's discounted returns, and the learner reads them."""

    lr: float = 1e-3
    """Adam learning rate."""
    tau: float = 0.01
    """Polyak rate of the first target network (``target1 += tau * (online - target1)`` every update)."""
    lag_every: int = 100
    """Updates between copies of the first target network into the second (the lagged one)."""
    grad_clip: float = 10.0
    """Maximum gradient norm (0 disables clipping)."""
    batch_size: int = 64
    """Transitions per update."""
    n_step: int = 1
    """Steps of real reward before bootstrapping (n-step returns; 1 is QT-Opt's one-step target)."""
    bootstrap_truncation: bool = False
    """Bootstrap from the last observation of an episode cut by the time limit. Off: the tasks judge
    success at the time limit and pay the reward there, so the limit is part of the task and a
    truncated episode ends as a terminated one does (Pardo et al. 2018, "Time Limits in RL"). With
    bootstrapping, every failure at the limit took the value of the state as if it could go on: on the
    synthetic task Q sat at 0.88 for every action and greedy success fell to 0.15-0.25."""
    mc_bound: bool = True
    """Lower-bound every TD target by the stored episode's discounted return-to-go (Q-Transformer)."""
    conservative_weight: float = 0.5
    """Weight of the term regressing random actions' Q-values toward 0 (0 disables it)."""
    conservative_terminate_prob: float = 0.1
    """Share of the conservative term's random actions that terminate. With canonical action features
    every terminating sample is one of two actions, so this share decides how hard "terminate here" is
    pushed toward 0 in every state. At 0.5 (fair coins) the state diagnosis never terminated (0 of 50
    greedy episodes; successes only at the time limit); at 0 it terminated after 8 steps on average
    after the offline phase (0/20, all terminated), because terminating mid-episode is in no
    demonstration and nothing held its extrapolated value down."""
    conservative_samples: int = 4
    """Uniformly random actions per state for the conservative term."""
    conservative_policy: bool = False
    """Also regress the action the greedy policy (CEM on the online network) picks in each replay state
    toward 0, as CQL pushes down the policy's actions (uniform samples rarely land near the data). Off
    by default: at weight 0.5 on the state diagnosis it drove every Q-value toward 0 (0/20)."""
    cql_weight: float = 0.1
    """Weight of CQL's gap term (Kumar et al. 2020) in probabilities: ``Q(s, a_pi) - Q(s, a_data)``
    with ``a_pi`` the action CEM picks on the online network in each replay state. It pushes down what
    the maximiser would exploit and pushes up the data's own action by the same amount, so it does
    nothing where CEM's pick has the data's value (unlike ``conservative_policy``, which regresses
    the pick toward 0 in every state). 0 disables it. State diagnosis of Stacking I (seed 0, offline phase,
    100 held-out episodes, 32 / 64 CEM samples when acting): 0: 51 / 40 %, 0.1: 69 / 77 %,
    1.0: 79 / 89 %; the synthetic image test: 0: 0.64, 0.1: 0.62, 1.0: 0.23. Hence 0.1 by default
    and 1.0 for the state diagnosis."""
    propose_data: bool = False
    """Score the data's own action at each next state (the episode's action there) beside the first
    iteration of the TD targets' search: the maximum over actions is then never below the value of
    what the data did, which a small search misses when the value is peaked around it
    (``scripts/lab/cem_regret.py --propose-demo``). CQL's pick gets no such proposal: it must push
    down what the acting maximiser, which has none, would choose, and with the data's action among
    its candidates it would push nothing down wherever that action scores best (measured in
    docs/results.md, "Agent speed")."""
    augment_pad: int = 4
    """Random-shift augmentation of the images by up to this many pixels per view (0 disables it)."""
    precision: Literal["float32", "bfloat16"] = "float32"
    """Arithmetic of the convolutional towers (where the time goes): bfloat16 autocast (oneDNN,
    AMX/AVX-512-BF16 on CPU) or float32. The Q-head, the CEM scores and the TD targets stay float32:
    with bfloat16 there too (8 bits of mantissa, steps of 0.004 near 1, coarser than the 0.005 step
    penalty) the synthetic learning test fell from 0.58 to 0.02. Falls back to float32, with a
    warning, on a CPU without bf16 support."""

    def __post_init__(self) -> None:
        ranges = {  # written so that NaN fails every one
            "lr": (self.lr > 0 and self.lr < float("inf"), "a finite number above 0"),
            "tau": (0 < self.tau <= 1, "in (0, 1]"),
            "lag_every": (self.lag_every >= 1, "at least 1"),
            "grad_clip": (0 <= self.grad_clip < float("inf"), "finite and at least 0 (0: no clipping)"),
            "batch_size": (self.batch_size >= 1, "at least 1"),
            "conservative_weight": (0 <= self.conservative_weight < float("inf"), "finite and at least 0"),
            "cql_weight": (0 <= self.cql_weight < float("inf"), "finite and at least 0"),
        }
        for name, (ok, valid) in ranges.items():
            if not ok:
                raise ValueError(f"learner.{name} must be {valid}, got {getattr(self, name)}")
        if not 0.0 <= self.conservative_terminate_prob <= 1.0:
            raise ValueError(
                f"conservative_terminate_prob must be in [0, 1], got {self.conservative_terminate_prob}"
            )
        if self.n_step < 1 or self.conservative_samples < 1 or self.augment_pad < 0 or self.cql_weight < 0:
            raise ValueError(
                f"learner needs n_step >= 1, conservative_samples >= 1, augment_pad >= 0, cql_weight >= 0: {self}"
            )


PROFILE_TARGETS = "learner/td_targets"
PROFILE_PICK = "learner/cql_pick"
PROFILE_SCORE = "learner/score"
PROFILE_BACKWARD = "learner/backward"
PROFILE_STEP = "learner/optimizer_and_targets"
PROFILE_PARTS = (PROFILE_TARGETS, PROFILE_PICK, PROFILE_SCORE, PROFILE_BACKWARD, PROFILE_STEP)
"""The parts of :meth:`Learner.update` labelled for ``torch.profiler`` (``scripts/bench/bench_agent.py
--profile``): the TD targets (both target networks' encodings, CEM on the first, the clipped
double-Q), CEM's pick on the online network (for the CQL gap and ``conservative_policy``), the
scoring of the data's, random and picked actions (the online encoder included), the backward pass,
and gradient clipping, Adam and the target networks' updates."""


def _detached(state: State | tuple[State, ...]) -> State | tuple[State, ...]:
    """``state`` with its embeddings cut from the graph (each member's, for an ensemble)."""
    if isinstance(state, tuple) and not isinstance(state, State):
        return tuple(_detached(s) for s in state)
    return state._replace(embedding=state.embedding.detach())


def set_deterministic(seed: int, deterministic: bool = True) -> None:
    """Seed Python, numpy and torch, and switch torch's deterministic kernels on or off."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.backends.cudnn.benchmark = False
    torch.use_deterministic_algorithms(deterministic)


class Learner:
    """Owns the online network, both target networks, the optimiser and the CEM generator."""

    def __init__(
        self,
        qnet: QNetwork,
        config: LearnerConfig | None = None,
        cem: CEMSampler | None = None,
        seed: int = 0,
    ):
        self.config = config or LearnerConfig()
        self.cem = cem or CEMSampler()
        self.q = qnet
        self.device = next(qnet.parameters()).device
        self.precision = self.config.precision
        if self.precision == "bfloat16" and not bf16_supported(self.device):
            warnings.warn(
                f"bfloat16 is not supported natively on {self.device}; the learner uses float32", stacklevel=2
            )
            self.precision = "float32"
        # the towers of the online network (which also acts in training) and of both target networks
        qnet.tower_precision = self.precision
        self.target1 = copy.deepcopy(qnet).eval()
        self.target2 = copy.deepcopy(qnet).eval()
        for p in list(self.target1.parameters()) + list(self.target2.parameters()):
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=self.config.lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0
        self.frozen: list[nn.Module] = []

    def freeze(self, parts: list[nn.Module]) -> None:
        """Keep ``parts`` of the online network fixed: no gradient, and in eval mode during updates
        too, so a frozen ``mv_dropout`` estimator sees every view as the target networks do (its view
        dropout would otherwise feed the Q-head estimates from random view subsets in training only)."""
        names = {id(m): n for n, m in self.q.named_modules()}
        for part in parts:
            part.requires_grad_(False)
            part.eval()
            # the target networks hold the same fixed part: share it, so one batch is encoded once
            path = names[id(part)].split(".")
            for target in (self.target1, self.target2):
                parent = target.get_submodule(".".join(path[:-1])) if len(path) > 1 else target
                setattr(parent, path[-1], part)
        self.frozen = list(parts)

    def estimate_frames(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """The frozen state read-out's estimates (N, D) of N frames of images (N, V, H, W, 3) uint8:
        what :meth:`EpisodeReplay.cache_estimates` stores in place of the images."""
        if not self.frozen:
            raise ValueError("cached estimates need a frozen state read-out (Learner.freeze first)")
        d = None if depth is None or not self.q.uses_depth else torch.as_tensor(depth, device=self.device)
        return self.q.estimate_frames(torch.as_tensor(rgb, device=self.device), d).cpu().numpy()

    def encode(self, net: QNetwork, obs: dict[str, Tensor]) -> State:
        """``net``'s state of a batch's observations: images, or the cached estimates of its frozen read-out."""
        if "estimate" in obs:
            if not self.frozen:
                raise ValueError("a batch of cached estimates needs a frozen state read-out")
            return net.encode_estimate(obs["estimate"], obs["gripper"])
        return net.encode(obs)

    def batch_to_tensors(self, batch: dict[str, Any]) -> dict[str, Any]:
        d, depth = self.device, self.q.uses_depth

        def obs(o: dict[str, Any]) -> dict[str, Tensor]:
            if "estimate" in o:
                return {k: torch.as_tensor(o[k], device=d) for k in ("estimate", "gripper")}
            return obs_to_tensors(o, d, depth)

        out = {
            "obs": obs(batch["obs"]),
            "next_obs": obs(batch["next_obs"]),
            "action": torch.as_tensor(batch["action"], device=d),
            "reward": torch.as_tensor(batch["reward"], device=d),
            "discount": torch.as_tensor(batch["discount"], device=d),
        }
        for key in ("mc_return", "next_action"):
            if key in batch:
                out[key] = torch.as_tensor(batch[key], device=d)
        return out

    def augment(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        """Random-shift the images of ``obs`` (RGB and depth of a view share one shift)."""
        keys = [k for k in ("rgb", "depth") if k in obs]
        if self.config.augment_pad == 0 or not keys:
            return obs
        shifted = random_shift([obs[k] for k in keys], self.config.augment_pad, self.generator)
        return {**obs, **dict(zip(keys, shifted))}

    def update(self, batch: dict[str, Any]) -> dict[str, float]:
        """One gradient step on a batch of :meth:`EpisodeReplay.sample` (n-step ``reward`` and its
        bootstrap ``discount``, optional ``mc_return`` and ``next_action``); returns scalar metrics."""
        b = self.batch_to_tensors(batch)
        c = self.config
        if c.propose_data and "next_action" not in b:
            raise ValueError(
                "learner.propose_data needs the batch's next_action (EpisodeReplay.sample gives it)"
            )
        obs, next_obs = self.augment(b["obs"]), self.augment(b["next_obs"])
        with record_function(PROFILE_TARGETS):
            target, _ = compute_targets(
                self.target1,
                self.target2,
                self.cem,
                next_obs,
                b["reward"],
                b["discount"],
                self.generator,
                b.get("mc_return") if c.mc_bound else None,
                self.encode,
                b["next_action"][:, None] if c.propose_data else None,
            )
        self.q.train()
        for part in self.frozen:
            part.eval()
        with record_function(PROFILE_SCORE):
            state = self.encode(self.q, obs)
        actions = b["action"][:, None]
        if c.conservative_weight > 0:
            n = len(target)
            rand = torch.rand(n, c.conservative_samples, ACTION_DIM, generator=self.generator).to(self.device)
            rand[..., :3] = rand[..., :3] * 2 - 1
            # open and close are fair coins; terminate as often as conservative_terminate_prob says
            on = torch.tensor([0.5, 0.5, c.conservative_terminate_prob], device=self.device)
            rand[..., 3:] = (rand[..., 3:] < on).float()
            actions = torch.cat([actions, rand], 1)
        uses_pick = c.conservative_policy or c.cql_weight > 0  # CEM's pick joins the scored actions
        if uses_pick:
            frozen = _detached(state)
            with torch.no_grad(), record_function(PROFILE_PICK):
                picked, _ = self.cem.select(
                    lambda a: self.q.score(frozen, a), len(target), self.generator, self.device
                )
            actions = torch.cat([actions, picked[:, None]], 1)
        with record_function(PROFILE_SCORE):
            # (B, K, N): every member's logits, K = 1 for one Q-network, ``critics`` for a
            # QEnsemble trained as one; each member regresses the same targets
            all_logits = self.q.member_scores(state, actions)
        logits = all_logits[:, :, 0]
        loss = td_loss = q_loss(logits, target[:, None].expand_as(logits))
        metrics: dict[str, float] = {}
        if c.conservative_weight > 0:
            end = all_logits.shape[2] if c.conservative_policy else 1 + c.conservative_samples
            cons = q_loss(all_logits[:, :, 1:end], torch.zeros_like(all_logits[:, :, 1:end]))
            loss = td_loss + c.conservative_weight * cons
            metrics["losses/conservative"] = float(cons.detach())
            metrics["q/random_action_mean"] = float(
                torch.sigmoid(all_logits[:, :, 1 : 1 + c.conservative_samples].detach()).mean()
            )
        if uses_pick:
            metrics["q/policy_action_mean"] = float(torch.sigmoid(all_logits[:, :, -1].detach()).mean())
        if c.cql_weight > 0:
            gap = (torch.sigmoid(all_logits[:, :, -1]) - torch.sigmoid(logits)).mean()
            loss = loss + c.cql_weight * gap
            metrics["losses/cql_gap"] = float(gap.detach())
        self.optimizer.zero_grad(set_to_none=True)
        with record_function(PROFILE_BACKWARD):
            # the sum over members of each one's loss: every member gets the gradient it would alone
            # (the metrics are the means)
            (loss * all_logits.shape[1]).backward()
        with record_function(PROFILE_STEP):
            grad_norm = torch.nn.utils.clip_grad_norm_(
                self.q.parameters(), c.grad_clip if c.grad_clip > 0 else float("inf")
            )
            self.optimizer.step()
            self.q.eval()
            self.updates += 1
            self.update_targets()
        q = torch.sigmoid(logits.detach())
        metrics.update(
            {
                "losses/td": float(td_loss.detach()),
                "losses/grad_norm": float(grad_norm),
                "q/mean": float(q.mean()),
                "q/target_mean": float(target.mean()),
            }
        )
        if "mc_return" in b:  # over-estimation shows as q/mean above q/mc_return_mean
            metrics["q/mc_return_mean"] = float(b["mc_return"].clamp(0, 1).mean())
        return metrics

    @torch.no_grad()
    def sync_targets(self) -> None:
        """Copy the online network into both target networks (after it was trained elsewhere)."""
        self.target1.load_state_dict(self.q.state_dict())
        self.target2.load_state_dict(self.q.state_dict())

    @torch.no_grad()
    def update_targets(self) -> None:
        for t, p in zip(self.target1.parameters(), self.q.parameters()):
            t.lerp_(p, self.config.tau)
        for t, p in zip(self.target1.buffers(), self.q.buffers()):
            t.copy_(p)
        if self.updates % self.config.lag_every == 0:
            self.target2.load_state_dict(self.target1.state_dict())

    @torch.no_grad()
    def q_values(self, obs: dict[str, Tensor], actions: Tensor, view_mask: Tensor | None = None) -> Tensor:
        """Q-values (probabilities) of the online network, in eval mode."""
        self.q.eval()
        return torch.sigmoid(self.q(obs, actions, view_mask))

    def state_dict(self) -> dict[str, Any]:
        """Weights, optimiser, both target nets, the update counter and the RNG states."""
        return {
            "q": self.q.state_dict(),
            "target1": self.target1.state_dict(),
            "target2": self.target2.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "cem_generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": np.random.get_state(),
            "python_rng": random.getstate(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q.load_state_dict(state["q"])
        self.target1.load_state_dict(state["target1"])
        self.target2.load_state_dict(state["target2"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["cem_generator"])
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
        random.setstate(state["python_rng"])
