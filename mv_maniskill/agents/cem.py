"""Cross-entropy-method action selection (QT-Opt's sampler), batched over states and samples.

The action is :mod:`mv_maniskill.interface`'s ``[dx, dy, dz, open, close, terminate]``. Three ways to
treat the three binary commands (``CEMConfig.binary``):

- ``"distinct"`` (default): only the four commands whose effects differ in the env are searched.
  Open and close both on, or both off, leave the gripper as it is, which is what one of "open" and
  "close" does in any state, and the env ignores the displacement of a terminating step. So "open"
  and "close" each get their own CEM over the displacement (``num_samples`` samples, ``num_elites``
  elites), and "open and terminate" and "close and terminate" are scored once, at zero
  displacement, in the first iteration. The best of all wins. Every outcome the env can produce is
  covered at a quarter of the cost of ``"enumerate"``;
- ``"enumerate"``, as TF-Agents' continuous-and-one-hot QT-Opt sampler: every one of the
  ``2^3`` bit combinations gets its own CEM over the displacement, and the best action over all
  combinations wins. A dominant command (close, terminate) can then never be lost to an unlucky
  coin flip (nor with ``"distinct"``);
- ``"sample"``: each binary is a Bernoulli (a fair coin first, then the elites' mean kept in
  ``[min_prob, 1 - min_prob]``), fitted jointly with the displacement.

In both, the first iteration samples the displacement uniformly in ``[-1, 1]^3``; later iterations
sample it from a diagonal Gaussian fitted to the elites (standard deviation floored at ``min_std``,
samples clipped to the bounds). Binary commands are always exactly 0 or 1. The best action seen in
any iteration is returned with its score.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from mv_maniskill.interface import ACTION_DIM

CONTINUOUS = 3
"""The first three action entries are continuous, the rest binary."""
BINARY_MODES = ("distinct", "enumerate", "sample")


@dataclass
class CEMConfig:
    """CEM settings; the QT-Opt defaults live here and nowhere else."""

    num_samples: int = 32
    """Actions sampled per state and iteration (per searched bit combination with ``"distinct"`` and
    ``"enumerate"``, so 2 x 32 (+ 2 terminating actions once) per state and iteration by default;
    QT-Opt sampled 64 with coin-flip binaries)."""
    num_elites: int = 4
    """Best samples the next distribution is fitted to (per searched bit combination)."""
    iterations: int = 3
    """Sampling rounds."""
    min_std: float = 0.05
    """Floor on the Gaussian's standard deviation (per displacement axis)."""
    min_prob: float = 0.05
    """Floor (and 1 - ceiling) on each binary command's Bernoulli probability (``binary="sample"``)."""
    binary: Literal["distinct", "enumerate", "sample"] = "distinct"
    """How the binary commands are searched: the combinations with distinct effects, every
    combination, or sampled as coins."""

    def __post_init__(self) -> None:
        if not 0 < self.num_elites <= self.num_samples or self.iterations < 1:
            raise ValueError(f"CEM needs 0 < num_elites <= num_samples and iterations >= 1, got {self}")
        if not 0 < self.min_std <= 1:  # written so that NaN fails
            raise ValueError(f"CEM min_std must be in (0, 1] action units, got {self.min_std}")
        if not 0 <= self.min_prob < 0.5:
            raise ValueError(f"CEM min_prob must be in [0, 0.5), got {self.min_prob}")
        if self.binary not in BINARY_MODES:
            raise ValueError(
                f"unknown CEM binary mode {self.binary!r}; valid modes are {', '.join(BINARY_MODES)}"
            )


ScoreFn = Callable[[Tensor], Tensor]
"""Maps actions (B, N, 6) to scores (B, N); higher is better."""


class CEMSampler:
    """Maximises a batched score function over the action space with CEM."""

    def __init__(self, config: CEMConfig | None = None):
        self.config = config or CEMConfig()

    @torch.no_grad()
    def select(
        self,
        score_fn: ScoreFn,
        batch: int,
        generator: torch.Generator,
        device: torch.device | str = "cpu",
        proposals: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Best actions (B, 6) and their scores (B,), one ``score_fn`` call per iteration.
        ``proposals`` (B, P, 6), if given, are scored beside the first iteration's samples and win
        where they score best (a proposer's actions, as :mod:`mv_maniskill.agents.bc`'s clone)."""
        if proposals is not None:
            proposals = proposals.detach().float().cpu().reshape(batch, -1, ACTION_DIM)
        if self.config.binary == "enumerate":
            return self._select_enumerated(score_fn, batch, generator, device, BIT_COMBOS, None, proposals)
        if self.config.binary == "distinct":
            return self._select_enumerated(
                score_fn, batch, generator, device, MOVE_COMBOS, TERMINATE_ACTIONS, proposals
            )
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
            if it == 0 and proposals is not None:
                actions = torch.cat([actions, proposals], 1)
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

    def _select_enumerated(
        self,
        score_fn: ScoreFn,
        batch: int,
        generator: torch.Generator,
        device: torch.device | str,
        combos: Tensor,
        once: Tensor | None = None,
        proposals: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """CEM over the displacement for each bit combination in ``combos`` (K, 3); the full actions
        ``once`` (T, 6) and the per-state ``proposals`` (B, P, 6), if given, are scored in the first
        iteration only (beside the samples; they compete for the best action, not for the elites)."""
        c = self.config
        n, nb = c.num_samples, ACTION_DIM - CONTINUOUS
        k = len(combos)
        bits = combos[None, :, None, :].expand(batch, k, n, nb)
        mean = torch.zeros(batch, k, 1, CONTINUOUS)
        std = torch.ones(batch, k, 1, CONTINUOUS)
        best_a = torch.zeros(batch, ACTION_DIM)
        best_s = torch.full((batch,), -torch.inf)
        for it in range(c.iterations):
            if it == 0:
                cont = torch.rand(batch, k, n, CONTINUOUS, generator=generator) * 2 - 1
            else:
                noise = torch.randn(batch, k, n, CONTINUOUS, generator=generator)
                cont = (mean + std * noise).clamp(-1, 1)
            actions = torch.cat([cont, bits], -1).reshape(batch, k * n, ACTION_DIM)
            if it == 0 and once is not None:
                actions = torch.cat([actions, once[None].expand(batch, -1, -1)], 1)
            if it == 0 and proposals is not None:
                actions = torch.cat([actions, proposals], 1)
            all_scores = score_fn(actions.to(device)).float().cpu()
            scores = all_scores[:, : k * n].reshape(batch, k, n)
            flat = all_scores.max(1)
            better = flat.values > best_s
            best_s = torch.where(better, flat.values, best_s)
            best_a = torch.where(better[:, None], actions[torch.arange(batch), flat.indices], best_a)
            top = scores.topk(c.num_elites, dim=2).indices  # (B, K, E)
            elites = cont.gather(2, top[..., None].expand(-1, -1, -1, CONTINUOUS))
            mean = elites.mean(2, keepdim=True)
            std = elites.std(2, keepdim=True, unbiased=False).clamp_min(c.min_std)
        return best_a.to(device), best_s.to(device)


BIT_COMBOS = torch.tensor(
    [
        [(code >> j) & 1 for j in range(ACTION_DIM - CONTINUOUS)]
        for code in range(2 ** (ACTION_DIM - CONTINUOUS))
    ],
    dtype=torch.float32,
)
"""Every combination of the binary commands, (8, 3)."""
MOVE_COMBOS = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Open or close, and move (``"distinct"`` searches the displacement for these), (2, 3)."""
TERMINATE_ACTIONS = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0, 1.0, 1.0]])
"""Open or close, and terminate (the displacement of a terminating step is ignored), (2, 6)."""
