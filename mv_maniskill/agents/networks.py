"""The Q-network of the paper: ``Q(s, a) = Q(f(images), g(gripper), h(action))``.

``f`` is an encoder from :mod:`mv_maniskill.agents.encoders` (convolutional towers); ``g`` and ``h``
are dense layers; the three embeddings are added and a small MLP gives one logit. The Q-value is
``sigmoid(logit)``, the probability-like value QT-Opt learns with a cross-entropy loss.

The state part (``f`` and ``g``) is computed once per state and shared by every action scored for it,
so CEM scores ``B x N`` actions with ``B`` encoder passes.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mv_maniskill.interface import ACTION_DIM, DEFAULT_MAX_STEP

OBS_KEYS = frozenset({"rgb", "depth", "gripper"})
"""The only observation keys the Q-network accepts: images and the gripper bit."""
RGB_SCALE = 1 / 255
DEPTH_SCALE = 1 / 1000
"""Depth arrives in uint16 millimetres; the network sees metres."""
EMBED_DIM = 64
"""Default width of the tower embeddings and of the Q-head's dense layers (``--embed-dim``)."""
CHANNELS = 32
"""Default channels of every conv layer of a tower (``--channels``)."""
STATE_SCALE = 10.0
"""Privileged positions arrive in metres; networks see them in decimetres, so centimetre offsets are
not drowned (``state_mlp``'s input, the state read-out's and pretraining's output)."""
FINE_SCALES = (0.02, 0.005)
"""Metres: the state encoders' fine offsets, ``tanh(offset / scale)`` at each scale (1 mm moves the
finer one by 0.2 near zero, against 0.01 in decimetres)."""


def bf16_supported(device: torch.device) -> bool:
    """Whether bfloat16 autocast runs natively on ``device`` (CUDA, or a CPU with AMX / AVX-512-BF16)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    cpu = getattr(torch, "cpu", None)
    amx = getattr(cpu, "_is_amx_tile_supported", lambda: False)
    avx512_bf16 = getattr(cpu, "_is_avx512_bf16_supported", lambda: False)
    return bool(cpu is not None and (amx() or avx512_bf16()))


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The autocast context of ``precision`` on ``device`` (a no-op for float32)."""
    if precision == "float32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def check_obs(obs: Mapping[str, Tensor]) -> None:
    """Raise ``ValueError`` if ``obs`` holds anything but images and the gripper bit."""
    extra = set(obs) - OBS_KEYS
    if extra:
        raise ValueError(
            f"the Q-network sees only {', '.join(sorted(OBS_KEYS))}; got extra keys {', '.join(sorted(extra))}"
        )
    if "rgb" not in obs or "gripper" not in obs:
        raise ValueError("the Q-network needs 'rgb' and 'gripper' observations")


class ConvTower(nn.Module):
    """``f_i``: one image (N, H, W, C) of uint8 RGB or uint16 depth -> embedding (N, E).

    3x3 stride-2 convs until the map is at most 4x4 (4 at most), preceded by stride-1 convs where
    that gives fewer than 3 layers (small images), then one dense layer. Images are scaled to float
    once, here. At 64x64 that is 4 strided convs (about 4 MMAC per image with 32 channels).
    """

    MIN_LAYERS, MAX_LAYERS = 3, 4

    def __init__(
        self,
        in_channels: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        scale: float = RGB_SCALE,
    ):
        super().__init__()
        self.scale = scale
        strides, size = [], resolution
        while size > 4 and len(strides) < self.MAX_LAYERS:
            strides.append(2)
            size = math.ceil(size / 2)
        strides = [1] * max(0, self.MIN_LAYERS - len(strides)) + strides
        layers: list[nn.Module] = []
        for k, stride in enumerate(strides):
            layers += [nn.Conv2d(in_channels if k == 0 else channels, channels, 3, stride, 1), nn.ReLU()]
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(channels * size * size, embed_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x.permute(0, 3, 1, 2).float() * self.scale
        return self.fc(self.conv(x).flatten(1))


class SpatialSoftmaxTower(nn.Module):
    """``f_i`` with keypoints: one image (N, H, W, C) -> embedding (N, E) through the expected image
    coordinates of ``channels`` feature maps (a spatial soft-argmax, Levine et al. 2016).

    3x3 stride-2 convs down to a quarter of the resolution (16x16 at 64x64), one 3x3 stride-1 conv
    giving ``channels`` keypoint maps, a softmax over each map's pixels with a learned temperature,
    and the maps' expected (x, y) in [-1, 1] through one dense layer. Positions survive the pooling
    at sub-cell precision, where :class:`ConvTower` flattens a 4x4 map in which every cell spans
    16 pixels. About 5.6 MMAC per image at 64x64 with 32 channels.
    """

    REFINE: tuple[int, ...] = ()
    """Stride-1 3x3 convs after each stride-2 conv (none here; see :class:`DeepSpatialSoftmaxTower`)."""

    def __init__(
        self,
        in_channels: int,
        resolution: int,
        embed_dim: int = EMBED_DIM,
        channels: int = CHANNELS,
        scale: float = RGB_SCALE,
    ):
        super().__init__()
        self.scale = scale
        layers: list[nn.Module] = []
        size, k = resolution, 0
        while size > max(4, resolution // 4):
            layers += [nn.Conv2d(in_channels if k == 0 else channels, channels, 3, 2, 1), nn.ReLU()]
            for _ in range(self.REFINE[k] if k < len(self.REFINE) else 0):
                layers += [nn.Conv2d(channels, channels, 3, 1, 1), nn.ReLU()]
            size, k = math.ceil(size / 2), k + 1
        layers.append(nn.Conv2d(in_channels if k == 0 else channels, channels, 3, 1, 1))
        self.conv = nn.Sequential(*layers)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        grid = torch.linspace(-1.0, 1.0, size)
        self.register_buffer("xs", grid[None, :].expand(size, size).reshape(-1), persistent=False)
        self.register_buffer("ys", grid[:, None].expand(size, size).reshape(-1), persistent=False)
        self.fc = nn.Linear(2 * channels, embed_dim)

    def keypoints(self, x: Tensor) -> Tensor:
        """(N, channels, 2): each feature map's expected (x, y), in [-1, 1] across the image."""
        maps = self.conv(x.permute(0, 3, 1, 2).float() * self.scale).flatten(2).float()
        attn = torch.softmax(maps / self.log_temperature.exp(), dim=-1)
        return torch.stack([attn @ self.xs, attn @ self.ys], -1)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.keypoints(x).flatten(1))


class DeepSpatialSoftmaxTower(SpatialSoftmaxTower):
    """:class:`SpatialSoftmaxTower` with three more 3x3 stride-1 convs: one at half the resolution,
    two at a quarter (at 64x64: 6 conv layers, a receptive field of 35 instead of 15 pixels, about
    19.7 MMAC per image with 32 channels; the convs' forward and backward pass on 64 x 3 images in
    bfloat16 took 296 ms against 146 ms on one core of this project's CPU, with other runs on the
    machine). A frozen spatial-softmax estimator's error was the same on training and held-out
    frames (13 mm RMSE of the tool): too little capacity, not too little data."""

    REFINE = (1, 2)


TOWERS: dict[str, type[nn.Module]] = {
    "strided": ConvTower,
    "spatial_softmax": SpatialSoftmaxTower,
    "deep_spatial_softmax": DeepSpatialSoftmaxTower,
}
"""Per-view convolutional towers by name (``--tower``)."""

MERGES = ("add", "concat")


class QHead(nn.Module):
    """``g`` (gripper), ``h`` (action), the merge and the dense layers down to one logit.

    ``merge="add"`` is the paper's (QT-Opt's) ``f + g + h(a)``; ``"concat"`` feeds ``[f + g, a]`` to the
    dense layers, the usual critic of continuous-control RL, which represents state-action
    interactions (move by exactly the offset to the block) with fewer units.
    """

    def __init__(
        self,
        embed_dim: int = EMBED_DIM,
        hidden: int = EMBED_DIM,
        layer_norm: bool = False,
        merge: str = "add",
        moved: int = 0,
        max_step: float = DEFAULT_MAX_STEP,
    ):
        super().__init__()
        if merge not in MERGES:
            raise ValueError(f"unknown head merge {merge!r}; valid merges are {', '.join(MERGES)}")
        if moved and merge != "concat":
            raise ValueError("a head that sees the offsets after the move needs merge='concat'")
        self.merge = merge
        self.moved = moved
        self.max_step = max_step
        self.register_buffer("inv_scales", 1.0 / torch.tensor(FINE_SCALES), persistent=False)
        norm = (lambda d: nn.LayerNorm(d)) if layer_norm else (lambda d: nn.Identity())
        self.g = nn.Linear(1, embed_dim)
        # RLPD (Ball et al. 2023): LayerNorm after each dense layer keeps Q from extrapolating wildly
        if merge == "add":
            self.h = nn.Sequential(
                nn.Linear(ACTION_DIM, embed_dim), nn.ReLU(), nn.Linear(embed_dim, embed_dim)
            )
            first: list[nn.Module] = [norm(embed_dim), nn.ReLU(), nn.Linear(embed_dim, hidden)]
        else:
            self.h = nn.Identity()
            first = [nn.Linear(embed_dim + ACTION_DIM + moved * 3 * (1 + len(FINE_SCALES)), hidden)]
        self.mlp = nn.Sequential(
            *first,
            norm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            norm(hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )

    def moved_features(self, moved: Tensor, actions: Tensor) -> Tensor:
        """(B, N, 3 M (1 + S)): the offsets ``moved`` (B, M, 3), metres, after each action's
        displacement (``max_step`` times its first three entries), in decimetres and as
        ``tanh(offset / s)`` for each ``s`` in :data:`FINE_SCALES`."""
        after = moved[:, None] - self.max_step * actions[..., None, :3]  # (B, N, M, 3)
        b, n = after.shape[:2]
        flat = after.reshape(b, n, 1, -1)
        fine = torch.tanh(flat * self.inv_scales[:, None]).reshape(b, n, -1)  # scale by scale
        return torch.cat([flat.reshape(b, n, -1) * STATE_SCALE, fine], -1)

    def forward(self, state: Tensor, gripper: Tensor, actions: Tensor, moved: Tensor | None = None) -> Tensor:
        """state (B, E), gripper (B, 1), actions (B, N, 6) -> logits (B, N); ``moved`` (B, M, 3),
        the offsets the move shifts, for a head built with ``moved=M``."""
        s = state + self.g(gripper)
        if self.merge == "add":
            return self.mlp(s[:, None, :] + self.h(actions)).squeeze(-1)
        # the first layer of [s, a] is W_s s + W_a a + b: the state's part once per state, not once
        # per scored action (CEM scores hundreds of actions per state)
        first = self.mlp[0]
        e = s.shape[-1]
        hs = F.linear(s, first.weight[:, :e], first.bias)[:, None, :]
        ha = F.linear(actions.to(s.dtype), first.weight[:, e : e + ACTION_DIM])
        if self.moved:
            if moved is None or moved.shape[1:] != (self.moved, 3):
                got = None if moved is None else tuple(moved.shape)
                raise ValueError(f"this head needs the ({self.moved}, 3) offsets after the move, got {got}")
            feats = self.moved_features(moved.to(s.dtype), actions.to(s.dtype))
            ha = ha + F.linear(feats, first.weight[:, e + ACTION_DIM :])
        return self.mlp[1:](hs + ha).squeeze(-1)


ACTION_FEATURES = ("canonical", "raw")


def canonical_actions(actions: Tensor, gripper: Tensor) -> Tensor:
    """Actions (B, N, 6) as what they do in the env, for gripper states (B, 1) (1 = closed).

    ``[dx, dy, dz, open, close, terminate]`` becomes ``[dx, dy, dz, 1 - c, c, terminate]`` with ``c``
    the commanded gripper state after the step (open and close both on, or both off, keep ``c`` as it
    is) and the displacement zeroed when terminating (the env ignores it then). Actions with the same
    effect then get the same Q-value, so the maximum over actions cannot pick a copy that the data
    never tried.
    """
    opn, cls, term = (actions[..., i] > 0.5 for i in (3, 4, 5))
    now = gripper[:, None, 0].expand_as(opn) > 0.5
    closed = torch.where(cls & ~opn, True, torch.where(opn & ~cls, False, now)).to(actions.dtype)
    move = actions[..., :3] * (~term)[..., None].to(actions.dtype)
    return torch.cat(
        [move, (1 - closed)[..., None], closed[..., None], term[..., None].to(actions.dtype)], -1
    )


class State(NamedTuple):
    """The encoded state: per-head embeddings (B, K, E), which heads count (B, K), gripper (B, 1), and
    for an encoder with ``num_moved`` the offsets (B, M, 3) its heads see after each move."""

    embedding: Tensor
    weight: Tensor
    gripper: Tensor
    moved: Tensor | None = None


def mean_probability_logit(logits: Tensor, weight: Tensor) -> Tensor:
    """Logit of the mean of ``sigmoid(logits)`` over the kept heads (dim 1); exact and stable.

    ``log mean p - log mean (1 - p)``; the ``1/K`` factors cancel. With one head this is the identity.
    """
    w = weight[..., None] if logits.dim() == 3 else weight
    neg_inf = torch.finfo(logits.dtype).min
    log_p = torch.where(w, F.logsigmoid(logits), neg_inf)
    log_q = torch.where(w, F.logsigmoid(-logits), neg_inf)
    return torch.logsumexp(log_p, 1) - torch.logsumexp(log_q, 1)


class QNetwork(nn.Module):
    """Encoder plus one :class:`QHead` per encoder output (one for fused encoders, V for ``mv_qagg``).

    With several heads the Q-value is the mean of the per-head Q-values *as probabilities*
    (``sigmoid``), the paper's "mean of the per view Q-values", returned as the logit of that mean.
    """

    tower_precision = "float32"
    """Arithmetic of the encoder (float32 or bfloat16); the heads always run in float32."""

    def __init__(
        self,
        encoder: nn.Module,
        hidden: int = EMBED_DIM,
        layer_norm: bool = False,
        merge: str = "add",
        action_features: str = "raw",
    ):
        super().__init__()
        if action_features not in ACTION_FEATURES:
            raise ValueError(
                f"unknown action features {action_features!r}; valid are {', '.join(ACTION_FEATURES)}"
            )
        self.action_features = action_features
        self.encoder = encoder
        moved = getattr(encoder, "num_moved", 0)
        self.heads = nn.ModuleList(
            QHead(encoder.embed_dim, hidden, layer_norm, merge, moved) for _ in range(encoder.num_heads)
        )

    @property
    def num_views(self) -> int:
        return self.encoder.num_views

    @property
    def uses_depth(self) -> bool:
        return self.encoder.uses_depth

    @property
    def privileged(self) -> bool:
        """The encoder reads privileged state (``state_mlp``, a diagnosis only), not images."""
        return getattr(self.encoder, "privileged", False)

    def encode(self, obs: Mapping[str, Tensor], view_mask: Tensor | None = None) -> State:
        """Encode ``obs`` (rgb (B, V, H, W, 3) uint8, optional depth, gripper (B, 1)) with views in ``view_mask``."""
        if self.privileged:
            if "state" not in obs or "gripper" not in obs:
                raise ValueError("the state_mlp encoder needs 'state' and 'gripper' observations")
            state = obs["state"].float()
            emb, weight = self.encoder(state, None, view_mask)
            moved = self.encoder.moved(state) if self.encoder.num_moved else None
            return State(emb, weight, obs["gripper"].float(), moved)
        check_obs(obs)
        with autocast(self.tower_precision, obs["rgb"].device):
            emb, weight = self.encoder(obs["rgb"], obs.get("depth"), view_mask)
        return State(emb.float(), weight, obs["gripper"].float())

    def encode_estimate(self, estimate: Tensor, gripper: Tensor) -> State:
        """The state of an estimate (B, D) that this network's own state read-out computed from the
        images earlier (the learner's cache of a frozen read-out, see
        :meth:`mv_maniskill.agents.replay.EpisodeReplay.cache_estimates`); acting always encodes images."""
        if not hasattr(self.encoder, "embed_estimate"):
            raise ValueError(f"{type(self.encoder).__name__} has no state read-out to embed an estimate with")
        emb, weight = self.encoder.embed_estimate(estimate)
        return State(emb, weight, gripper.float())

    @torch.no_grad()
    def estimate_frames(self, rgb: Tensor, depth: Tensor | None = None, chunk: int = 256) -> Tensor:
        """The state read-out's estimates (N, D), in eval mode and with every view, of N frames of
        images (N, V, H, W, 3) uint8 (and their depth (N, V, H, W, 1), for an encoder that reads
        it), ``chunk`` frames at a time."""
        if not hasattr(self.encoder, "estimate"):
            raise ValueError(f"{type(self.encoder).__name__} has no state read-out to estimate with")
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            out = []
            for i in range(0, len(rgb), chunk):
                with autocast(self.tower_precision, rgb.device):
                    d = None if depth is None else depth[i : i + chunk]
                    out.append(self.encoder.estimate(rgb[i : i + chunk], None, d).float())
            return torch.cat(out) if out else torch.zeros(0, self.encoder.estimate_size, device=rgb.device)
        finally:
            self.encoder.train(was_training)

    def score(self, state: State, actions: Tensor) -> Tensor:
        """Logits (B, N) of actions (B, N, 6) in the encoded states."""
        actions = actions.float()
        if self.action_features == "canonical":
            actions = canonical_actions(actions, state.gripper)
        if len(self.heads) == 1:
            return self.heads[0](state.embedding[:, 0], state.gripper, actions, state.moved)
        logits = torch.stack(
            [h(state.embedding[:, k], state.gripper, actions, state.moved) for k, h in enumerate(self.heads)],
            1,
        )
        return mean_probability_logit(logits, state.weight)

    def member_scores(self, state: State, actions: Tensor) -> Tensor:
        """Logits (B, 1, N): :meth:`score` as the one member of itself (as :meth:`QEnsemble.member_scores`)."""
        return self.score(state, actions)[:, None]

    def forward(self, obs: Mapping[str, Tensor], actions: Tensor, view_mask: Tensor | None = None) -> Tensor:
        """Logits of ``actions`` (B, 6) -> (B,), or (B, N, 6) -> (B, N)."""
        single = actions.dim() == 2
        out = self.score(self.encode(obs, view_mask), actions[:, None] if single else actions)
        return out[:, 0] if single else out


def obs_to_tensors(
    obs: Mapping[str, object], device: torch.device | str = "cpu", use_depth: bool = False
) -> dict[str, Tensor]:
    """Numpy observations (env dim first) -> the tensors the Q-network takes; other keys are dropped."""
    if "state" in obs:
        return {k: torch.as_tensor(obs[k], device=device) for k in ("state", "gripper")}
    out = {
        "rgb": torch.as_tensor(obs["rgb"], device=device),
        "gripper": torch.as_tensor(obs["gripper"], device=device),
    }
    if use_depth:
        out["depth"] = torch.as_tensor(obs["depth"], device=device)
    return out


class QEnsemble(nn.Module):
    """Several Q-networks acting as one: the Q-value of an action is the mean of the members'
    probabilities (each member encodes the observation with its own encoder). An ensemble of
    independently trained Q-functions averages out the errors of any one of them, the variance
    between training seeds among them; it has the :class:`QNetwork` interface the policies use.
    Trained as one (``ModelConfig.critics``), its members learn from the same batches toward the
    targets of the ensemble's own mean value (:class:`mv_maniskill.agents.learner.Learner`)."""

    def __init__(self, members: list[QNetwork], pessimism: float = 0.0):
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one Q-network")
        if len({m.uses_depth for m in members}) > 1:
            raise ValueError("the members of an ensemble must all read depth or all not")
        if not math.isfinite(pessimism):
            raise ValueError(f"an ensemble's pessimism is a finite number, got {pessimism}")
        self.members = nn.ModuleList(members)
        self.pessimism = pessimism
        """0: an action's value is the members' mean probability; otherwise that mean less
        ``pessimism`` times their standard deviation (above 0 a lower confidence bound: the ensemble
        prefers the actions its members agree on; below 0 an upper one, optimism)."""

    @property
    def uses_depth(self) -> bool:
        return self.members[0].uses_depth

    @property
    def num_views(self) -> int:
        return self.members[0].num_views

    @property
    def privileged(self) -> bool:
        return self.members[0].privileged

    @property
    def tower_precision(self) -> str:
        return self.members[0].tower_precision

    @tower_precision.setter
    def tower_precision(self, precision: str) -> None:
        for m in self.members:
            m.tower_precision = precision

    def encode(self, obs: Mapping[str, Tensor], view_mask: Tensor | None = None) -> tuple[State, ...]:
        return tuple(m.encode(obs, view_mask) for m in self.members)

    def member_scores(self, state: tuple[State, ...], actions: Tensor) -> Tensor:
        """Every member's logits (B, K, N) of actions (B, N, 6), K the members."""
        return torch.stack([m.score(s, actions) for m, s in zip(self.members, state)], 1)

    def score(self, state: tuple[State, ...], actions: Tensor) -> Tensor:
        """Logits (B, N): the logit of the members' mean probability (less ``pessimism`` times
        their standard deviation, clamped to (1e-6, 1 - 1e-6), when it is not 0)."""
        logits = self.member_scores(state, actions)
        if self.pessimism == 0:
            return mean_probability_logit(
                logits, torch.ones(logits.shape[:2], dtype=torch.bool, device=logits.device)
            )
        p = torch.sigmoid(logits)
        bound = p.mean(1) - self.pessimism * p.std(1, correction=0)
        return torch.logit(bound.clamp(1e-6, 1 - 1e-6))

    def forward(self, obs: Mapping[str, Tensor], actions: Tensor, view_mask: Tensor | None = None) -> Tensor:
        single = actions.dim() == 2
        out = self.score(self.encode(obs, view_mask), actions[:, None] if single else actions)
        return out[:, 0] if single else out
