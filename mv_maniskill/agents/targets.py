"""Clipped double-Q targets of QT-Opt.

``target = r + gamma * min(Q1'(s', a'), Q2'(s', a')) * (1 - terminated)``, clipped to ``[0, 1]``,
with ``a'`` chosen by CEM on the first target network and ``Q'`` the target networks' Q-values as
probabilities. Only a true end (terminate command) stops bootstrapping; a time-limit truncation
bootstraps from its final observation.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.networks import QNetwork

DEFAULT_GAMMA = 0.9


def td_targets(
    reward: Tensor, terminated: Tensor, next_q1: Tensor, next_q2: Tensor, gamma: float = DEFAULT_GAMMA
) -> Tensor:
    """The clipped TD target from the two target networks' next-state Q-values (probabilities)."""
    bootstrap = torch.minimum(next_q1, next_q2) * (1.0 - terminated.float())
    return (reward + gamma * bootstrap).clamp(0.0, 1.0)


@torch.no_grad()
def compute_targets(
    target1: QNetwork,
    target2: QNetwork,
    cem: CEMSampler,
    next_obs: Mapping[str, Tensor],
    reward: Tensor,
    terminated: Tensor,
    gamma: float,
    generator: torch.Generator,
) -> tuple[Tensor, Tensor]:
    """TD targets (B,) and the CEM-chosen next actions (B, 6) for a batch of transitions."""
    s1 = target1.encode(next_obs)
    s2 = target2.encode(next_obs)
    batch = reward.shape[0]
    next_a, _ = cem.select(lambda a: target1.score(s1, a), batch, generator, reward.device)
    q1 = torch.sigmoid(target1.score(s1, next_a[:, None])[:, 0])
    q2 = torch.sigmoid(target2.score(s2, next_a[:, None])[:, 0])
    return td_targets(reward, terminated, q1, q2, gamma), next_a
