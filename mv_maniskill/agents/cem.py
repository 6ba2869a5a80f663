"""Cross-entropy-method action selection (QT-Opt's sampler), batched over states and samples.

The action is :mod:`mv_maniskill.interface`'s ``[dx, dy, dz, open, close, terminate]``. The first
iteration samples the displacement uniformly in ``[-1, 1]^3`` and each binary command as a fair coin;
later iterations sample the displacement from a diagonal Gaussian fitted to the elites (standard
deviation floored at ``min_std``, samples clipped to the bounds) and each binary from a Bernoulli
whose probability is the elites' mean, kept in ``[min_prob, 1 - min_prob]``. Binary commands are
always exactly 0 or 1. The best action seen in any iteration is returned with its score.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from mv_maniskill.interface import ACTION_DIM

CONTINUOUS = 3
"""The first three action entries are continuous, the rest binary."""


@dataclass
class CEMConfig:
    """CEM settings; the QT-Opt defaults live here and nowhere else."""

    num_samples: int = 64
    """Actions sampled per state and iteration."""
    num_elites: int = 6
    """Best samples the next distribution is fitted to."""
    iterations: int = 2
    """Sampling rounds."""
    min_std: float = 0.05
    """Floor on the Gaussian's standard deviation (per displacement axis)."""
    min_prob: float = 0.05
    """Floor (and 1 - ceiling) on each binary command's Bernoulli probability."""

    def __post_init__(self) -> None:
        if not 0 < self.num_elites <= self.num_samples or self.iterations < 1:
            raise ValueError(f"CEM needs 0 < num_elites <= num_samples and iterations >= 1, got {self}")


ScoreFn = Callable[[Tensor], Tensor]
"""Maps actions (B, N, 6) to scores (B, N); higher is better."""


class CEMSampler:
    """Maximises a batched score function over the action space with CEM."""

    def __init__(self, config: CEMConfig | None = None):
        self.config = config or CEMConfig()

    @torch.no_grad()
    def select(
        self, score_fn: ScoreFn, batch: int, generator: torch.Generator, device: torch.device | str = "cpu"
    ) -> tuple[Tensor, Tensor]:
        """Best actions (B, 6) and their scores (B,), one ``score_fn`` call per iteration."""
        c = self.config
        n, nb = c.num_samples, ACTION_DIM - CONTINUOUS
        mean = torch.zeros(batch, 1, CONTINUOUS)
        std = torch.ones(batch, 1, CONTINUOUS)
        prob = torch.full((batch, 1, nb), 0.5)
        best_a = torch.zeros(batch, ACTION_DIM)
        best_s = torch.full((batch,), -torch.inf)
        for it in range(c.iterations):
            if it == 0:
                cont = torch.rand(batch, n, CONTINUOUS, generator=generator) * 2 - 1
            else:
                noise = torch.randn(batch, n, CONTINUOUS, generator=generator)
                cont = (mean + std * noise).clamp(-1, 1)
            bits = (torch.rand(batch, n, nb, generator=generator) < prob).float()
            actions = torch.cat([cont, bits], -1)
            scores = score_fn(actions.to(device)).float().cpu()
            top = scores.topk(c.num_elites, dim=1)
            elites = actions.gather(1, top.indices[..., None].expand(-1, -1, ACTION_DIM))
            better = top.values[:, 0] > best_s
            best_s = torch.where(better, top.values[:, 0], best_s)
            best_a = torch.where(better[:, None], elites[:, 0], best_a)
            mean = elites[..., :CONTINUOUS].mean(1, keepdim=True)
            std = elites[..., :CONTINUOUS].std(1, keepdim=True, unbiased=False).clamp_min(c.min_std)
            prob = elites[..., CONTINUOUS:].mean(1, keepdim=True).clamp(c.min_prob, 1 - c.min_prob)
        return best_a.to(device), best_s.to(device)
