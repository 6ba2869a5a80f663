"""Clipped double-Q targets of QT-Opt, with n-step returns and a Monte-Carlo lower bound.

For a transition sampled at step ``t`` of a stored episode the replay gives the n-step reward
``R = sum_(k < m) gamma^k r_(t+k)`` (``m = min(n, steps left)``), the observation ``s_(t+m)`` and the
bootstrap discount ``d = gamma^m`` (0 when the episode ended by the terminate command within those
``m`` steps, or by the time limit unless ``LearnerConfig.bootstrap_truncation``). The target is

``y = clip(R + d * min(Q1'(s_(t+m), a'), Q2'(s_(t+m), a')), 0, 1)``

with ``a'`` chosen by CEM on the first target network and ``Q'`` the target networks' Q-values as
probabilities. With the Monte-Carlo bound (Q-Transformer, Chebotar et al. 2023) the target is
``max(y, clip(G_t, 0, 1))`` where ``G_t`` is the discounted return-to-go of the stored episode: what
the episode really earned from ``t`` on is a lower bound of the optimal value, and it carries a
success back to the first step at once instead of one backup per update.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
from torch import Tensor

from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.networks import QNetwork
from mv_maniskill.interface import DEFAULT_GAMMA

__all__ = ["DEFAULT_GAMMA", "compute_targets", "nstep_returns", "returns_to_go", "td_targets"]


def td_targets(reward: Tensor, discount: Tensor, next_q1: Tensor, next_q2: Tensor) -> Tensor:
    """The clipped TD target ``clip(R + d * min(Q1', Q2'), 0, 1)`` (``d`` already holds gamma^m)."""
    return (reward + discount * torch.minimum(next_q1, next_q2)).clamp(0.0, 1.0)


def returns_to_go(reward: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = sum_(k >= t) gamma^(k-t) r_k`` for every step of one episode (float32, shape of ``reward``)."""
    g = np.zeros(len(reward), np.float64)
    acc = 0.0
    for t in range(len(reward) - 1, -1, -1):
        acc = float(reward[t]) + gamma * acc
        g[t] = acc
    return g.astype(np.float32)


def nstep_returns(
    reward: np.ndarray, terminated: np.ndarray, gamma: float, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step ``t`` of one episode: the n-step reward ``R_t``, the bootstrap discount ``d_t`` and the
    index ``t + m`` of the observation to bootstrap from (see the module docstring)."""
    if n < 1:
        raise ValueError(f"n-step returns need n >= 1, got {n}")
    steps = len(reward)
    r = np.zeros(steps, np.float64)
    d = np.zeros(steps, np.float64)
    nxt = np.zeros(steps, np.int64)
    for t in range(steps):
        m = min(n, steps - t)
        r[t] = sum(gamma**k * float(reward[t + k]) for k in range(m))
        ended = bool(terminated[t + m - 1])
        d[t] = 0.0 if ended else gamma**m
        nxt[t] = t + m
    return r.astype(np.float32), d.astype(np.float32), nxt


@torch.no_grad()
def compute_targets(
    target1: QNetwork,
    target2: QNetwork,
    cem: CEMSampler,
    next_obs: Mapping[str, Tensor],
    reward: Tensor,
    discount: Tensor,
    generator: torch.Generator,
    mc_return: Tensor | None = None,
    encode: Callable[[QNetwork, Mapping[str, Tensor]], object] | None = None,
    proposals: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """TD targets (B,) and the CEM-chosen next actions (B, 6) for a batch of (n-step) transitions.

    ``mc_return`` (B,), when given, is the Monte-Carlo lower bound of the targets; ``encode(net,
    obs)`` encodes the next observations (default ``net.encode(obs)``); ``proposals`` (B, P, 6), when
    given, are scored beside CEM's first iteration.
    """
    encode = encode or (lambda net, obs: net.encode(obs))
    s1 = encode(target1, next_obs)
    s2 = encode(target2, next_obs)
    batch = reward.shape[0]
    next_a, _ = cem.select(lambda a: target1.score(s1, a), batch, generator, reward.device, proposals)
    q1 = torch.sigmoid(target1.score(s1, next_a[:, None])[:, 0])
    q2 = torch.sigmoid(target2.score(s2, next_a[:, None])[:, 0])
    y = td_targets(reward, discount, q1, q2)
    if mc_return is not None:
        y = torch.maximum(y, mc_return.clamp(0.0, 1.0))
    return y, next_a
