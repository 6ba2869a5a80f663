"""State-supervised pretraining of the image encoder (a deviation from the paper, named so).

The paper's towers learn from the TD loss alone. On this machine that signal is too weak for the
budget: image runs stayed at 0 % through 40,000 offline updates, and even supervised, the towers
localise the blocks only slowly (``scripts/state_probe.py``). Here the encoder is first trained to
regress the privileged state (tool and object positions) of the demonstration frames from their
images, through a linear layer on its embedding, as simulation-trained vision models often learn
from simulator labels. The labels come from a state-mode episode folder recorded with the same seeds
as the image demonstrations (``mv-collect --state`` with the image run's ``--seed`` and
``--episodes``: the scripted policy acts on the simulator, not on the images, so the episodes are
the same). **The agent still acts on images and the gripper bit alone**; the labels are used in
training only, and runs that use them say so in their config (``pretrain_state_dir``).

    states = paired_states(EpisodeDir("demos_rgb"), EpisodeDir("demos_state"))
    probe = pretrain_encoder(qnet.encoder, [ep["rgb"] for ep in replay.demos], states, steps=8000)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from mv_maniskill.agents.augment import random_shift
from mv_maniskill.agents.networks import autocast
from mv_maniskill.data import EpisodeDir

STATE_SCALE = 10.0
"""Positions arrive in metres; the regression works in decimetres (as ``state_mlp`` sees them)."""
HUBER_DELTA = 0.5
"""Errors above 5 cm (0.5 dm) cost linearly, not quadratically: a block knocked out of the bins, out
of every camera's view, sits 30-50 cm off (444 mm RMSE on those 1.7 % of frames, 19-25 mm on the
frames of the first three quarters of the episodes) and a squared loss spent the steps on them."""


def paired_states(images: EpisodeDir, states: EpisodeDir) -> list[np.ndarray]:
    """The state observations (T+1, D) of every episode of ``images``, read from ``states``.

    Episodes pair by index, and each pair must share its task, reset seed and actions (the same
    scripted episode recorded in both observation modes); ``ValueError`` names the first that does not.
    """
    if images.meta.get("task") != states.meta.get("task"):
        raise ValueError(
            f"{images.root} holds {images.meta.get('task')} but {states.root} holds {states.meta.get('task')}"
        )
    if states.meta.get("obs_mode") != "state":
        raise ValueError(f"{states.root} holds {states.meta.get('obs_mode')!r} observations, not 'state'")
    a_idx, b_idx = images.indices(), set(states.indices())
    missing = [i for i in a_idx if i not in b_idx]
    if missing:
        raise ValueError(
            f"{states.root} lacks episode {missing[0]} of {images.root} ({len(missing)} missing)"
        )
    out = []
    for i in a_idx:
        a, b = images.read(i, ("seed", "action")), states.read(i)  # the images are not needed here
        if int(a["seed"]) != int(b["seed"]) or a["action"].shape != b["action"].shape:
            raise ValueError(
                f"episode {i} differs between {images.root} (seed {int(a['seed'])}, {len(a['action'])} steps) "
                f"and {states.root} (seed {int(b['seed'])}, {len(b['action'])} steps); record both with one seed"
            )
        if not np.allclose(a["action"], b["action"], atol=1e-5):
            raise ValueError(f"episode {i} has other actions in {states.root} than in {images.root}")
        out.append(np.asarray(b["state"], np.float32))
    return out


class StateHead(nn.Module):
    """A linear read-out of the state from an encoder's embedding (mean over its heads' embeddings)."""

    def __init__(self, embed_dim: int, state_dim: int, mean: Tensor | None = None):
        super().__init__()
        self.linear = nn.Linear(embed_dim, state_dim)
        self.register_buffer("mean", torch.zeros(state_dim) if mean is None else mean.float().clone())

    def forward(self, embedding: Tensor, weight: Tensor) -> Tensor:
        w = weight.float()
        pooled = (embedding.float() * w[..., None]).sum(1) / w.sum(1, keepdim=True)
        return self.linear(torch.relu(pooled)) + self.mean


@dataclass
class PretrainResult:
    """What pretraining reached on held-out and on training frames, in metres: the RMSE of the state
    vector, and the median over frames of its error's norm (outliers such as a block knocked out of
    view dominate the RMSE)."""

    steps: int
    heldout_rmse: float
    train_rmse: float
    heldout_median: float
    head: StateHead


class StatePretrainer:
    """Trains ``encoder`` and a fresh :class:`StateHead` to regress the state of each frame from its
    images (Huber loss in decimetres, see :data:`HUBER_DELTA`; random-shift augmented, Adam).

    ``frames[i]`` (T+1, V, H, W, 3) uint8 and ``states[i]`` (T+1, D) are one episode. The last
    ``heldout`` share of the episodes is left out of training and measured, so over-fitting shows.
    """

    def __init__(
        self,
        encoder: nn.Module,
        frames: Sequence[np.ndarray],
        states: Sequence[np.ndarray],
        batch_size: int = 64,
        lr: float = 1e-3,
        augment_pad: int = 4,
        precision: str = "float32",
        seed: int = 0,
        heldout: float = 0.1,
    ):
        if len(frames) != len(states) or not frames:
            raise ValueError(
                f"pretraining needs one state array per image episode, got {len(frames)} and {len(states)}"
            )
        for i, (f, s) in enumerate(zip(frames, states)):
            if len(f) != len(s):
                raise ValueError(f"episode {i}: {len(f)} image frames but {len(s)} states")
        self.encoder, self.batch_size, self.augment_pad, self.precision = (
            encoder,
            batch_size,
            augment_pad,
            precision,
        )
        self.device = next(encoder.parameters()).device
        self.images = torch.from_numpy(np.concatenate(frames)).to(self.device)
        self.target = torch.from_numpy(np.concatenate(states).astype(np.float32) * STATE_SCALE).to(
            self.device
        )
        episode = np.concatenate([np.full(len(f), i) for i, f in enumerate(frames)])
        n_train = max(1, int(round((1 - heldout) * len(frames))))
        self.train_rows = np.flatnonzero(episode < n_train)
        self.test_rows = np.flatnonzero(episode >= n_train)
        if len(self.test_rows) == 0:
            self.test_rows = self.train_rows
        # as many training frames as held-out ones, spread over the run, for the train error
        self.train_probe = self.train_rows[:: max(1, len(self.train_rows) // len(self.test_rows))]
        self.generator = torch.Generator().manual_seed(seed)
        mean = self.target[torch.from_numpy(self.train_rows)].mean(0)
        self.head = StateHead(encoder.embed_dim, self.target.shape[1], mean).to(self.device)
        encoder.requires_grad_(True)
        self.optimizer = torch.optim.Adam(list(encoder.parameters()) + list(self.head.parameters()), lr=lr)
        self.steps = 0

    def step(self) -> float:
        """One Adam step on a random batch of training frames; returns its loss."""
        self.encoder.train()
        rows = self.train_rows[
            torch.randint(len(self.train_rows), (self.batch_size,), generator=self.generator)
        ]
        idx = torch.from_numpy(rows)
        (x,) = random_shift([self.images[idx]], self.augment_pad, self.generator)
        with autocast(self.precision, self.device):
            emb, w = self.encoder(x, None)
        err = self.head(emb, w) - self.target[idx]
        loss = torch.nn.functional.huber_loss(err, torch.zeros_like(err), delta=HUBER_DELTA, reduction="sum")
        loss = loss / len(idx)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.encoder.eval()
        self.steps += 1
        return float(loss.detach())

    @torch.no_grad()
    def errors(self, rows: np.ndarray) -> Tensor:
        """Prediction minus label (metres), (len(rows), D), in eval mode (all views)."""
        self.encoder.eval()
        pred = []
        for k in range(0, len(rows), 256):
            r = torch.from_numpy(rows[k : k + 256])
            with autocast(self.precision, self.device):
                emb, w = self.encoder(self.images[r], None)
            pred.append(self.head(emb, w))
        return (torch.cat(pred) - self.target[torch.from_numpy(rows)]) / STATE_SCALE

    def rmse(self, rows: np.ndarray) -> float:
        """Root mean squared error (metres) of the whole state vector over ``rows``."""
        return float(self.errors(rows).pow(2).sum(-1).mean().sqrt())

    def median_error(self, rows: np.ndarray) -> float:
        """Median over ``rows`` of the norm of the state's error (metres)."""
        return float(self.errors(rows).norm(dim=-1).median())

    def result(self) -> PretrainResult:
        return PretrainResult(
            self.steps,
            self.rmse(self.test_rows),
            self.rmse(self.train_probe),
            self.median_error(self.test_rows),
            self.head,
        )


def pretrain_encoder(
    encoder: nn.Module,
    frames: Sequence[np.ndarray],
    states: Sequence[np.ndarray],
    steps: int,
    progress: bool = False,
    **kwargs,
) -> PretrainResult:
    """``steps`` steps of :class:`StatePretrainer` (its keyword arguments pass through)."""
    from tqdm import tqdm

    trainer = StatePretrainer(encoder, frames, states, **kwargs)
    for _ in tqdm(range(steps), desc="encoder pretraining", disable=not progress):
        trainer.step()
    return trainer.result()
