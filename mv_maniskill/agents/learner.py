"""The QT-Opt update step: online Q-network, two target networks, Adam, checkpointable state."""

from __future__ import annotations

import copy
import os
import random
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.losses import q_loss
from mv_maniskill.agents.networks import QNetwork, obs_to_tensors
from mv_maniskill.agents.targets import DEFAULT_GAMMA, compute_targets


@dataclass
class LearnerConfig:
    """Optimisation settings of the learner."""

    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = DEFAULT_GAMMA
    """Discount factor."""
    tau: float = 0.01
    """Polyak rate of the first target network (``target1 += tau * (online - target1)`` every update)."""
    lag_every: int = 100
    """Updates between copies of the first target network into the second (the lagged one)."""
    grad_clip: float = 10.0
    """Maximum gradient norm (0 disables clipping)."""
    batch_size: int = 64
    """Transitions per update."""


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
        self.target1 = copy.deepcopy(qnet).eval()
        self.target2 = copy.deepcopy(qnet).eval()
        for p in list(self.target1.parameters()) + list(self.target2.parameters()):
            p.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=self.config.lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0

    def batch_to_tensors(self, batch: dict[str, Any]) -> dict[str, Any]:
        d, depth = self.device, self.q.uses_depth
        return {
            "obs": obs_to_tensors(batch["obs"], d, depth),
            "next_obs": obs_to_tensors(batch["next_obs"], d, depth),
            "action": torch.as_tensor(batch["action"], device=d),
            "reward": torch.as_tensor(batch["reward"], device=d),
            "terminated": torch.as_tensor(batch["terminated"], device=d),
        }

    def update(self, batch: dict[str, Any]) -> dict[str, float]:
        """One gradient step on a replay batch; returns scalar metrics."""
        b = self.batch_to_tensors(batch)
        c = self.config
        target, _ = compute_targets(
            self.target1,
            self.target2,
            self.cem,
            b["next_obs"],
            b["reward"],
            b["terminated"],
            c.gamma,
            self.generator,
        )
        self.q.train()
        logits = self.q(b["obs"], b["action"])
        loss = q_loss(logits, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.q.parameters(), c.grad_clip if c.grad_clip > 0 else float("inf")
        )
        self.optimizer.step()
        self.q.eval()
        self.updates += 1
        self.update_targets()
        q = torch.sigmoid(logits.detach())
        return {
            "losses/td": float(loss.detach()),
            "losses/grad_norm": float(grad_norm),
            "q/mean": float(q.mean()),
            "q/target_mean": float(target.mean()),
        }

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
