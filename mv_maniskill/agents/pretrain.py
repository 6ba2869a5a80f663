"""State-supervised pretraining of the image encoder (a deviation from the paper, named so).

The paper's towers learn from the TD loss alone. On this machine that signal is too weak for the
budget: image runs stayed at 0 % through 40,000 offline updates, and even supervised, the towers
localise the blocks only slowly (``scripts/lab/state_probe.py``). Here the encoder is first trained to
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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mv_maniskill.agents.augment import shift_with_offsets
from mv_maniskill.agents.encoders import StateHead
from mv_maniskill.agents.networks import autocast
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir


@dataclass
class PretrainConfig:
    """Where a run's encoder starts: pretrained here on state labels, taken from an earlier run that
    was, or neither (the paper); and whether Q-learning then keeps it fixed."""

    pretrain_state_dir: Path | None = None
    """State-mode episode folder holding the same episodes as demo_dir (recorded with one seed): the
    labels of pretrain_updates. Privileged labels at training time only (a deviation from the paper,
    see mv_maniskill.agents.pretrain); the agent still acts on images and the gripper bit."""
    pretrain_updates: int = 0
    """Supervised steps (batch 64, Adam 1e-3) training the image encoder to regress the state of the
    demonstration frames from their images before the offline phase; 0: none (the paper)."""
    pretrain_report_interval: int = 2000
    """Pretraining steps between its held-out errors in metrics.csv and a checkpoint, from which a
    killed pretraining resumes (``--resume``) at that step, as an uninterrupted one would go on."""
    pretrain_checkpoint_seconds: float = 600.0
    """Wall-clock seconds after which a pretraining also checkpoints between two reports (0: at the
    reports only), so that a killed one loses at most this much: 2,000 steps took over half an hour
    on two cores shared with three other jobs. Such a checkpoint resumes as one at a report does."""
    pretrained_from: Path | None = None
    """Run folder of an earlier run with pretrain_updates whose encoder (and state read-out) this run
    starts from instead of pretraining again (one pretraining, several Q-learning runs): its encoder,
    tower, views, resolution, embed_dim, channels and state_readout must be this run's. The weights
    are those of its checkpoint (the pretrained ones where that run froze its encoder)."""
    freeze_encoder: bool = False
    """Keep the pretrained encoder fixed during Q-learning (only the Q-head learns; with
    state_readout, the read-out's MLP and the Q-head)."""
    cache_estimates: bool = False
    """With freeze_encoder and state_readout: compute the frozen read-out's state estimate of every
    stored frame once (demonstrations after pretraining, online episodes as they arrive) and learn
    from those instead of running the towers twice per update. The Q-phase then sees unshifted
    images (random shifts still augment the pretraining); acting always reads the images."""
    pretrain_keypoints: float = 0.0
    """Weight of per-view 2-D keypoint labels in pretraining: each view's tower also learns where
    the state's positions lie in its own image (cameras recomputed from the episode seeds); 0: none."""

    @property
    def pretrains(self) -> bool:
        """Whether the encoder starts pretrained (here, or in the run ``pretrained_from`` names)."""
        return self.pretrain_updates > 0 or self.pretrained_from is not None

    def validate(self) -> None:
        """``UsageError`` naming the first bad setting and what is valid (those that concern the
        task, the demonstrations or the Q-network are ``TrainConfig.validate``'s)."""
        if self.pretrain_updates < 0:
            raise UsageError(f"pretrain_updates must be at least 0, got {self.pretrain_updates}")
        if not 0 <= self.pretrain_checkpoint_seconds < float("inf"):  # written so that NaN fails
            raise UsageError(
                "pretrain_checkpoint_seconds must be finite and at least 0 (0: at the reports only), "
                f"got {self.pretrain_checkpoint_seconds}"
            )
        if self.pretrain_report_interval < 1:
            raise UsageError(
                f"pretrain_report_interval must be at least 1 step, got {self.pretrain_report_interval}"
            )
        if self.pretrained_from is not None:
            if self.pretrain_updates > 0:
                raise UsageError(
                    "pretrain_updates and pretrained_from both give the encoder; pass one of them"
                )
            if not (Path(self.pretrained_from) / "checkpoint.pt").exists():
                raise UsageError(
                    f"pretrained_from: {self.pretrained_from} holds no checkpoint.pt; pass a run folder of mv-train"
                )
        if not math.isfinite(self.pretrain_keypoints):
            raise UsageError(f"pretrain_keypoints must be a finite weight, got {self.pretrain_keypoints}")
        if self.pretrain_keypoints < 0:
            raise UsageError(f"pretrain_keypoints must be at least 0, got {self.pretrain_keypoints}")
        if self.pretrain_keypoints > 0 and self.pretrain_updates == 0:
            raise UsageError("pretrain_keypoints weighs labels of pretraining; set pretrain_updates too")
        if self.freeze_encoder and not self.pretrains:
            raise UsageError(
                "freeze_encoder keeps a pretrained encoder fixed; set pretrain_updates (or pretrained_from) too"
            )


STATE_SCALE = StateHead.SCALE
HUBER_DELTA = 0.5
"""Errors above 5 cm (0.5 dm) cost linearly, not quadratically: a block knocked out of the bins, out
of every camera's view, sits 30-50 cm off (444 mm RMSE on those 1.7 % of frames, 19-25 mm on the
frames of the first three quarters of the episodes) and a squared loss spent the steps on them."""


KEYPOINT_SCALE = 10.0
"""Image coordinates of the keypoint labels, in tenths of the image side: one pixel at 64x64 is
0.16, about what a centimetre is (0.1) in the state's decimetres, so the two losses weigh alike."""


def state_positions(state: np.ndarray) -> np.ndarray:
    """The P world positions (T, P, 3) in states (T, D) laid out as every task's state observation is:
    the gripper bit, P positions (the tool's first), then the P - 1 offsets of the others from the tool."""
    d = state.shape[-1]
    if (d + 2) % 6:
        raise ValueError(f"a state of {d} numbers is not [gripper, P positions, P-1 offsets from the tool]")
    p = (d + 2) // 6
    return state[:, 1 : 1 + 3 * p].reshape(len(state), p, 3)


def paired_keypoints(
    images: EpisodeDir, states: Sequence[np.ndarray], views: Sequence[str] | None = None
) -> list[np.ndarray]:
    """Per-view 2-D labels for the first ``len(states)`` episodes of ``images``: where each position
    of the state (:func:`state_positions`) lies in each camera's image, (T+1, V, P, 2) as (x right,
    y down) in units of :data:`KEYPOINT_SCALE` across the image. ``views``: the cameras to label, in
    that order (as the replay selects them); default every camera of the folder.

    The cameras of an episode are those its reset seed draws (per-env episode RNG), recomputed with
    no rendering (:func:`mv_maniskill.framing.episode_cameras`); an episode whose reset no longer gives
    the recorded state (recorded by an older version of the tasks) raises ``ValueError``.
    """
    from mv_maniskill import interface
    from mv_maniskill.framing import episode_cameras, project

    meta = images.meta
    cams = tuple(meta.get("cameras", interface.CAMERAS))
    view_idx = interface.camera_indices(list(views if views is not None else cams), cams)
    idx = images.indices()[: len(states)]
    seeds = [int(images.read(i, ("seed",))["seed"]) for i in idx]
    ks, es, first = episode_cameras(meta["task"], seeds, meta["cameras"], int(meta["resolution"]))
    out = []
    for j, (i, seed, st) in enumerate(zip(idx, seeds, states)):
        if first[j].shape != st[0].shape or not np.allclose(first[j], st[0], atol=1e-4):
            raise ValueError(
                f"episode {i} (seed {seed}) of {images.root}: a reset with its seed gives another scene than "
                "the one recorded (recorded by an older version of the tasks); record the demonstrations again"
            )
        pos = state_positions(np.asarray(st, np.float64)).reshape(-1, 3)
        uv = np.stack([project(k, e, pos) for k, e in zip(ks[j], es[j])], 1)  # (T+1 * P, V, 2)
        uv = uv.reshape(len(st), -1, len(ks[j]), 2).transpose(0, 2, 1, 3)
        out.append((uv[:, view_idx] / float(meta["resolution"]) * KEYPOINT_SCALE).astype(np.float32))
    return out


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


class KeypointHead(nn.Module):
    """Per view, a linear read-out of the image coordinates of P points from that view's own tower
    embedding (:meth:`mv_maniskill.agents.encoders.Encoder.view_embeddings`)."""

    def __init__(self, embed_dim: int, num_views: int, num_points: int, mean: Tensor):
        super().__init__()
        self.num_points = num_points
        self.linear = nn.ModuleList(nn.Linear(embed_dim, 2 * num_points) for _ in range(num_views))
        self.register_buffer("mean", mean.float().clone())  # (V, P, 2)

    def forward(self, views: Tensor) -> Tensor:
        """(B, V, E) -> (B, V, P, 2)."""
        b = views.shape[0]
        out = [
            lin(torch.relu(views[:, v].float())).reshape(b, self.num_points, 2)
            for v, lin in enumerate(self.linear)
        ]
        return torch.stack(out, 1) + self.mean


@dataclass
class PretrainResult:
    """What pretraining reached on held-out and on training frames, in metres: the root mean squared
    and the median distance of the predicted positions (tool and blocks, over frames and positions;
    outliers such as a block knocked out of view dominate the RMSE)."""

    steps: int
    heldout_rmse: float
    train_rmse: float
    heldout_median: float
    head: StateHead
    heldout_keypoint_px: float | None = None
    """Median over held-out frames, views and points of the keypoint error, in pixels (None: no keypoints)."""


class StatePretrainer:
    """Trains ``encoder`` and a fresh :class:`StateHead` to regress the state of each frame from its
    images (Huber loss in decimetres, see :data:`HUBER_DELTA`; random-shift augmented, Adam).

    ``frames[i]`` (T+1, V, H, W, 3) uint8 and ``states[i]`` (T+1, D) are one episode. The last
    ``heldout`` share of the episodes is left out of training and measured, so over-fitting shows.

    With ``keypoints`` (per episode (T+1, V, P, 2), :func:`paired_keypoints`), each view's tower is
    also trained to say where the state's positions lie in its own image (a :class:`KeypointHead`,
    Huber loss weighted by ``keypoint_weight``, labels moved with the random shift of their image),
    a label a convolutional tower can learn locally, where the 3-D state needs every view's geometry.
    Points outside an image are left out of its loss. ``head``: the read-out to train (a state
    read-out encoder's own), else a fresh one. ``total_steps``: anneal the learning rate along a
    cosine to 2 % of ``lr`` over that many steps (constant when None). ``depth``: per episode
    (T+1, V, H, W, 1) uint16, for an encoder that reads depth (``sv_rgbd``), shifted with its RGB.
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
        keypoints: Sequence[np.ndarray] | None = None,
        keypoint_weight: float = 1.0,
        head: StateHead | None = None,
        total_steps: int | None = None,
        depth: Sequence[np.ndarray] | None = None,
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
        self.depth = None
        if depth is not None:
            if [len(d) for d in depth] != [len(f) for f in frames]:
                raise ValueError("pretraining needs one depth array per image episode, frame for frame")
            self.depth = torch.from_numpy(np.concatenate(depth)).to(self.device)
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
        if head is None:
            head = StateHead(encoder.embed_dim, self.target.shape[1])
        if head.out_features != self.target.shape[1]:
            raise ValueError(
                f"the head reads out {head.out_features} numbers, the states hold {self.target.shape[1]}"
            )
        head.mean.copy_(mean)
        self.head = head.to(self.device)
        params = list(encoder.parameters()) + list(self.head.parameters())
        self.keypoints = self.keypoint_head = None
        self.keypoint_weight = keypoint_weight
        if keypoints is not None:
            if len(keypoints) != len(frames):
                raise ValueError(f"{len(keypoints)} keypoint arrays for {len(frames)} image episodes")
            for i, (f, k) in enumerate(zip(frames, keypoints)):
                if k.shape[:2] != (len(f), f.shape[1]):
                    raise ValueError(f"episode {i}: keypoints {k.shape} do not match frames {f.shape}")
            self.keypoints = torch.from_numpy(np.concatenate(keypoints).astype(np.float32)).to(self.device)
            kp_mean = self.keypoints[torch.from_numpy(self.train_rows)].mean(0)
            v, p = self.keypoints.shape[1:3]
            self.keypoint_head = KeypointHead(encoder.embed_dim, v, p, kp_mean).to(self.device)
            params += list(self.keypoint_head.parameters())
        encoder.requires_grad_(True)
        self.optimizer = torch.optim.Adam(params, lr=lr)
        self.schedule = None
        if total_steps is not None:
            self.schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
                self.optimizer, T_max=max(1, total_steps), eta_min=0.02 * lr
            )
        self.steps = 0

    def step(self) -> float:
        """One Adam step on a random batch of training frames; returns its loss."""
        self.encoder.train()
        rows = self.train_rows[
            torch.randint(len(self.train_rows), (self.batch_size,), generator=self.generator)
        ]
        idx = torch.from_numpy(rows)
        images = [self.images[idx]] + ([] if self.depth is None else [self.depth[idx]])
        shifted, shift = shift_with_offsets(images, self.augment_pad, self.generator)
        x, d = shifted[0], (shifted[1] if self.depth is not None else None)
        with autocast(self.precision, self.device):
            if self.keypoints is None and not self.head.per_view:
                emb, w = self.encoder(x, d)
            else:
                views = self.encoder.view_embeddings(x, d)
                emb, w = (views, self.view_mask(views)) if self.head.per_view else self.pool(views)
        err = self.residual(self.head(emb, w), self.target[idx])
        loss = torch.nn.functional.huber_loss(err, torch.zeros_like(err), delta=HUBER_DELTA, reduction="sum")
        if err.dim() == 3:  # one estimate per view (mv_qagg's read-out): the mean over the views
            loss = loss / err.shape[1]
        if self.keypoints is not None:
            target = self.keypoints[idx]  # (B, V, P, 2) in KEYPOINT_SCALE units; shift: (2, B, V) pixels
            if shift is not None:
                moved = torch.stack([shift[1], shift[0]], -1).float() * (KEYPOINT_SCALE / x.shape[3])
                target = target - moved[:, :, None, :]
            kerr = self.keypoint_head(views) - target
            inside = ((target >= 0) & (target <= KEYPOINT_SCALE)).all(-1, keepdim=True)
            kloss = torch.nn.functional.huber_loss(
                kerr * inside, torch.zeros_like(kerr), delta=HUBER_DELTA, reduction="sum"
            )
            loss = loss + self.keypoint_weight * kloss
        loss = loss / len(idx)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        if self.schedule is not None and self.steps < self.schedule.T_max:
            self.schedule.step()
        self.encoder.eval()
        self.steps += 1
        return float(loss.detach())

    def state_dict(self) -> dict:
        """What a resumed pretraining needs besides the encoder's weights (the caller keeps those, in
        its Q-network): the step count, the optimiser and learning-rate schedule, the batch generator,
        the global torch RNG (``mv_dropout``'s view subsets) and the heads a Q-network does not hold."""
        return {
            "steps": self.steps,
            "optimizer": self.optimizer.state_dict(),
            "schedule": None if self.schedule is None else self.schedule.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "head": self.head.state_dict(),
            "keypoint_head": None if self.keypoint_head is None else self.keypoint_head.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Go on from :meth:`state_dict` (the encoder's weights restored by the caller): the steps
        that follow are those an uninterrupted pretraining would have taken."""
        if (state["keypoint_head"] is None) != (self.keypoint_head is None):
            raise ValueError("the saved pretraining and this one differ in keypoint labels")
        self.head.load_state_dict(state["head"])
        if self.keypoint_head is not None:
            self.keypoint_head.load_state_dict(state["keypoint_head"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.schedule is not None and state["schedule"] is not None:
            self.schedule.load_state_dict(state["schedule"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.steps = int(state["steps"])

    def depth_rows(self, rows: Tensor) -> Tensor | None:
        return None if self.depth is None else self.depth[rows]

    @staticmethod
    def residual(pred: Tensor, target: Tensor) -> Tensor:
        """Prediction minus label: (B, D), or (B, V, D) where every view estimates the state alone."""
        return pred - target[:, None] if pred.dim() == 3 else pred - target

    def view_mask(self, views: Tensor) -> Tensor:
        """(B, V) bool: the views the encoder fuses in its current mode (``mv_dropout``: a random
        subset in training)."""
        m = torch.ones(views.shape[:2], dtype=torch.bool, device=views.device)
        return self.encoder.training_mask(m)  # the identity outside mv_dropout's training mode

    def pool(self, views: Tensor) -> tuple[Tensor, Tensor]:
        """The fused embedding (B, 1, E) and weight of per-view embeddings, as the encoder's forward
        fuses them (the mean of its views; ``mv_dropout`` over a random subset in training)."""
        mf = self.view_mask(views).float()[..., None]
        pooled = (views * mf).sum(1, keepdim=True) / mf.sum(1, keepdim=True)
        return pooled, torch.ones(views.shape[0], 1, dtype=torch.bool, device=views.device)

    @torch.no_grad()
    def keypoint_errors(self, rows: np.ndarray) -> Tensor:
        """Distance in pixels between predicted and labelled image points, (len(rows), V, P), in eval
        mode (NaN where the point lies outside the image)."""
        self.encoder.eval()
        pred = []
        for k in range(0, len(rows), 256):
            r = torch.from_numpy(rows[k : k + 256])
            with autocast(self.precision, self.device):
                views = self.encoder.view_embeddings(self.images[r], self.depth_rows(r))
            pred.append(self.keypoint_head(views))
        target = self.keypoints[torch.from_numpy(rows)]
        px = (torch.cat(pred) - target).norm(dim=-1) * (self.images.shape[3] / KEYPOINT_SCALE)
        inside = ((target >= 0) & (target <= KEYPOINT_SCALE)).all(-1)
        return torch.where(inside, px, torch.full_like(px, float("nan")))

    @torch.no_grad()
    def errors(self, rows: np.ndarray) -> Tensor:
        """Prediction minus label (metres), (len(rows), D), in eval mode (all views); where every view
        estimates the state alone, each view's (len(rows) * V, D)."""
        self.encoder.eval()
        pred = []
        for k in range(0, len(rows), 256):
            r = torch.from_numpy(rows[k : k + 256])
            with autocast(self.precision, self.device):
                if self.head.per_view:
                    emb = self.encoder.view_embeddings(self.images[r], self.depth_rows(r))
                    w = self.view_mask(emb)
                else:
                    emb, w = self.encoder(self.images[r], self.depth_rows(r))
            pred.append(self.head(emb, w))
        return (
            self.residual(torch.cat(pred), self.target[torch.from_numpy(rows)]).flatten(0, -2) / STATE_SCALE
        )

    @staticmethod
    def position_errors(err: Tensor) -> Tensor:
        """Distances (N, P) between predicted and true positions, from errors (N, D) of a task state
        (:func:`state_positions`: the gripper bit and the offsets from the tool left out); the norm of
        the whole vector (N, 1) for states of another layout."""
        d = err.shape[1]
        if (d + 2) % 6:
            return err.norm(dim=-1, keepdim=True)
        p = (d + 2) // 6
        return err[:, 1 : 1 + 3 * p].reshape(len(err), p, 3).norm(dim=-1)

    def rmse(self, rows: np.ndarray) -> float:
        """Root mean squared distance (metres) of the predicted positions over ``rows``."""
        return float(self.position_errors(self.errors(rows)).pow(2).mean().sqrt())

    def median_error(self, rows: np.ndarray) -> float:
        """Median distance (metres) of the predicted positions over ``rows`` (frames x positions)."""
        return float(self.position_errors(self.errors(rows)).median())

    def result(self) -> PretrainResult:
        kp = None
        if self.keypoints is not None:
            kp = float(self.keypoint_errors(self.test_rows).nanmedian())
        return PretrainResult(
            self.steps,
            self.rmse(self.test_rows),
            self.rmse(self.train_probe),
            self.median_error(self.test_rows),
            self.head,
            kp,
        )


def pretrain_encoder(
    encoder: nn.Module,
    frames: Sequence[np.ndarray],
    states: Sequence[np.ndarray],
    steps: int,
    progress: bool = False,
    report_every: int = 0,
    on_report: Callable[[PretrainResult, dict], None] | None = None,
    resume: dict | None = None,
    checkpoint_seconds: float = 0.0,
    on_checkpoint: Callable[[dict], None] | None = None,
    **kwargs,
) -> PretrainResult:
    """``steps`` steps of :class:`StatePretrainer` (its keyword arguments pass through), the
    learning rate annealed over them; every ``report_every`` steps (0: never) ``on_report`` gets
    the errors so far and the pretrainer's :meth:`~StatePretrainer.state_dict` (a long pretraining
    can be watched and checkpointed), and between reports, once ``checkpoint_seconds`` (0: never)
    have passed since the last of either, ``on_checkpoint`` gets the state alone. ``resume``: such
    a state, to go on from its step."""
    from tqdm import tqdm

    kwargs.setdefault("total_steps", steps)
    trainer = StatePretrainer(encoder, frames, states, **kwargs)
    if resume is not None:
        trainer.load_state_dict(resume)
    saved = time.monotonic()
    for k in tqdm(
        range(trainer.steps + 1, steps + 1),
        desc="encoder pretraining",
        initial=trainer.steps,
        total=steps,
        disable=not progress,
    ):
        trainer.step()
        if k == steps:
            break
        if on_report is not None and report_every > 0 and k % report_every == 0:
            on_report(trainer.result(), trainer.state_dict())
            saved = time.monotonic()
        elif (
            on_checkpoint is not None
            and checkpoint_seconds > 0
            and time.monotonic() - saved >= checkpoint_seconds
        ):
            on_checkpoint(trainer.state_dict())
            saved = time.monotonic()
    return trainer.result()
