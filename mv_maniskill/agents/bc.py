"""Behaviour cloning of the successful demonstrations, from privileged state: a policy of its own (the
filtered-BC baseline) and the proposer of QT-Opt's CEM (IBRL's idea, Hu et al. 2023: an imitation
policy proposes an action beside the RL agent's own search, and the Q-function picks between them,
when acting and in the TD targets).

The demonstrator (:class:`mv_maniskill.scripted.oracle.DemoPolicy`) draws its errors per episode (a
place offset of 4 mm std, drops, missed grasps, early releases) and per step (displacement noise);
the episodes it solves are those whose errors happened to be small. A regression on their actions
averages those errors out, so the clone can be more precise than the demonstrator it copies.

The action is :mod:`mv_maniskill.interface`'s ``[dx, dy, dz, open, close, terminate]``: the
displacement is regressed (tanh, squared error) and the three commands are classified (a logit
each); acting decodes the commands to one of the four the env distinguishes (open or close, with or
without terminate), as :class:`mv_maniskill.agents.cem.CEMSampler`'s ``"distinct"`` mode searches.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from mv_maniskill import interface as itf
from mv_maniskill.agents.encoders import STATE_SCALE

CONTINUOUS = 3


@dataclass
class BCConfig:
    """Settings of the clone's fit."""

    hidden: int = 256
    """Width of the MLP's two hidden layers."""
    updates: int = 3000
    """Adam steps."""
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("hidden", "updates", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"BC {name} must be >= 1, got {getattr(self, name)!r}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"BC lr must be a finite number > 0, got {self.lr!r}")


class BCNet(nn.Module):
    """State (the gripper bit first, then positions in metres) -> displacement (tanh) and command logits."""

    def __init__(self, state_dim: int, hidden: int = 256):
        super().__init__()
        self.state_dim = state_dim
        self.mlp = nn.Sequential(
            nn.Linear(state_dim, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, itf.ACTION_DIM),
        )

    def forward(self, state: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([state[:, :1], state[:, 1:] * STATE_SCALE], 1)
        out = self.mlp(x)
        return torch.tanh(out[:, :CONTINUOUS]), out[:, CONTINUOUS:]

    @torch.no_grad()
    def act(self, state: Tensor) -> Tensor:
        """(B, 6) actions: the regressed displacement and one of the four distinct commands."""
        disp, logits = self(state)
        p = torch.sigmoid(logits)
        close = (p[:, 1] > p[:, 0]).float()
        term = (p[:, 2] > 0.5).float()
        disp = disp * (1 - term)[:, None]  # the env ignores a terminating step's displacement
        return torch.cat([disp, (1 - close)[:, None], close[:, None], term[:, None]], 1)


def demo_transitions(episodes: Iterable[dict[str, np.ndarray]], successes_only: bool = True):
    """(states (T, D), actions (T, 6)) of the episodes (the successful ones by default)."""
    states, actions = [], []
    for ep in episodes:
        if successes_only and not bool(ep["success"]):
            continue
        states.append(np.asarray(ep["state"][:-1], np.float32))
        actions.append(np.asarray(ep["action"], np.float32))
    if not states:
        raise ValueError(
            "no successful demonstration to clone" if successes_only else "no demonstration to clone"
        )
    return np.concatenate(states), np.concatenate(actions)


def fit_bc(
    states: np.ndarray, actions: np.ndarray, config: BCConfig | None = None, progress=None
) -> tuple[BCNet, dict]:
    """A :class:`BCNet` fitted to ``(states, actions)``; returns it (in eval mode) and the last losses.
    ``progress``: an optional callable receiving ``(update, losses)`` every 500 updates."""
    c = config or BCConfig()
    g = torch.Generator().manual_seed(c.seed)
    torch.manual_seed(c.seed)
    s = torch.as_tensor(states)
    a = torch.as_tensor(actions)
    bits = a[:, CONTINUOUS:]  # the open, close and terminate targets, 0 or 1
    net = BCNet(s.shape[1], c.hidden)
    opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, c.updates)
    bce = nn.BCEWithLogitsLoss()
    losses = {}
    net.train()
    for k in range(c.updates):
        idx = torch.randint(len(s), (min(c.batch_size, len(s)),), generator=g)
        disp, logits = net(s[idx])
        l_disp = ((disp - a[idx, :CONTINUOUS]) ** 2).sum(1).mean()
        l_bits = bce(logits, bits[idx])
        loss = l_disp + l_bits
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses = {"bc/disp_mse": l_disp.item(), "bc/command_bce": l_bits.item()}
        if progress is not None and (k + 1) % 500 == 0:
            progress(k + 1, losses)
    return net.eval(), losses


class BCPolicy:
    """The clone acting alone, with :class:`mv_maniskill.agents.collect.QPolicy`'s interface (its
    "values" are zeros: a clone has none)."""

    def __init__(self, net: BCNet):
        self.net = net

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        a = self.net.act(torch.as_tensor(obs["state"]))
        return a.numpy(), np.zeros(len(a), np.float32)


def save_bc(net: BCNet, config: BCConfig, path) -> None:
    """Write the clone and its settings to ``path`` atomically (plain data, read with ``weights_only``)."""
    from dataclasses import asdict

    from mv_maniskill.data import atomic_write_bytes

    payload = {"state_dict": net.state_dict(), "state_dim": net.state_dim, "config": asdict(config)}
    atomic_write_bytes(path, lambda f: torch.save(payload, f))


def load_bc(path) -> BCNet:
    """The clone :func:`save_bc` wrote; one-line ``ValueError`` for a file that is not one."""
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
        net = BCNet(int(d["state_dim"]), int(d["config"]["hidden"]))
        net.load_state_dict(d["state_dict"])
    except FileNotFoundError:
        raise ValueError(f"no behaviour-cloning file at {path}") from None
    except Exception as e:
        raise ValueError(
            f"{path} is not a behaviour-cloning file ({type(e).__name__}: {str(e).splitlines()[0]})"
        ) from None
    return net.eval()
