"""What Q-network to build: :class:`ModelConfig`, its one set of defaults and checks, and
:func:`build_qnetwork`, which builds the network a ``ModelConfig`` describes.

    model = ModelConfig(encoder="mv_dropout", embed_dim=16, channels=8)
    qnet = build_qnetwork(model, num_views=3, resolution=16)

The number of views and the resolution are the observation's, shared with the envs and the replay,
so they are arguments rather than settings of the model. It is ``mv-train``'s ``model`` settings
(:class:`mv_maniskill.agents.config.TrainConfig`; flags ``--encoder``, ``--embed-dim`` ...).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mv_maniskill.agents.encoders import (
    ENCODERS,
    READOUT_HEADS,
    SensorDropoutEncoder,
    StateMLPMovedEncoder,
    StateReadoutEncoder,
    encoder_class,
    make_encoder,
)
from mv_maniskill.agents.networks import (
    ACTION_FEATURES,
    CHANNELS,
    EMBED_DIM,
    MERGES,
    TOWERS,
    QEnsemble,
    QNetwork,
)
from mv_maniskill.cli.common import UsageError


@dataclass
class ModelConfig:
    """The Q-network ``Q(f(images), g(gripper), h(action))``: its encoder ``f`` and its head.
    :meth:`validate` (which :func:`build_qnetwork` calls) refuses a bad setting with a one-line
    ``UsageError`` (a ``ValueError``)."""

    encoder: str = "mv_dropout"
    """Encoder name: sv_shoulder, sv_rgbd, mv_towers, mv_siamese, mv_dropout or mv_qagg; state_mlp (and
    its variants state_mlp_fine, state_mlp_rel, state_mlp_moved and the *_sorted ones) reads
    privileged object positions instead of images (a diagnosis of the RL recipe, never a paper
    result)."""
    embed_dim: int = EMBED_DIM
    """Width of the tower embeddings and of the Q-network's dense layers (the head's unless head_hidden)."""
    head_hidden: int | None = None
    """Width of the Q-head's dense layers; None: embed_dim. The head scores every CEM sample of the
    learner's maximisers, so its width sets most of a state agent's update cost (a 256-wide layer
    costs four times a 128-wide one)."""
    channels: int = CHANNELS
    """Channels of every conv layer of a tower."""
    tower: str = "strided"
    """Per-view conv tower: strided (stride-2 convs to a 4x4 map, flattened) or spatial_softmax
    (stride-2 convs to a quarter of the resolution, keypoint maps, their expected image coordinates)."""
    layer_norm: bool = True
    """LayerNorm in the Q-network's dense layers (RLPD)."""
    head_merge: str = "add"
    """How the Q-head joins state and action: add (the paper's f + g + h(a)) or concat ([f + g, a])."""
    action_features: str = "canonical"
    """What the Q-head reads of an action: canonical (what it does: the gripper state it leaves, the
    displacement zeroed on terminate, so equivalent actions share one value) or raw (the six numbers)."""
    state_readout: bool = False
    """The Q-network reads the images through the pretraining head's state estimate (the image
    encoder, a linear read-out to the D numbers of the state, then state_mlp's MLP), so Q-learning
    sees the positions the towers were trained to show. Needs pretrain_updates; images only at run time."""
    dropout_all_views: float | None = None
    """mv_dropout only: the share of training samples (pretraining and unfrozen Q-learning) that keep
    all views, the smaller non-empty subsets sharing the rest uniformly; unset: the paper's uniform
    draw over all 2^V - 1 subsets (1/7 keep all three views)."""
    readout_head: str = "linear"
    """The state read-out of state_readout: linear (a linear map of the views' mean embedding) or
    view_mlp (an MLP on every view's own embedding and the view mask, a non-linear triangulation),
    or per_view (mv_qagg's and only its: each view's own MLP estimates the state from that view alone,
    for that view's own Q-network)."""
    critics: int = 1
    """Q-networks trained together as one ensemble (a critic ensemble, as RLPD's and REDQ's): each
    its own initial weights, all of them on the same batches toward one TD target, the maximum over
    actions of the ensemble's mean value (the mean of the members' probabilities, as acting reads
    it), and CQL's gap term at the ensemble's pick. 1: one Q-network, QT-Opt's. Every member is
    scored in every update (five: about three times one network's time on Insertion from state)."""

    def validate(self) -> None:
        """``UsageError`` naming the first bad setting and what is valid."""
        try:
            cls = encoder_class(self.encoder)
        except ValueError as e:
            raise UsageError(str(e)) from None
        if self.readout_head not in READOUT_HEADS:
            raise UsageError(
                f"unknown readout head {self.readout_head!r}; valid heads are {', '.join(READOUT_HEADS)}"
            )
        if self.state_readout and cls.q_per_view != (self.readout_head == "per_view"):
            raise UsageError(
                "mv_qagg keeps one Q-network per view: its state read-out is --readout-head per_view, "
                f"which is its alone (got --encoder {self.encoder} --readout-head {self.readout_head})"
            )
        if self.dropout_all_views is not None:
            if not issubclass(cls, SensorDropoutEncoder):
                raise UsageError(f"dropout_all_views is a setting of mv_dropout, not of {self.encoder}")
            if not 0.0 <= self.dropout_all_views <= 1.0:
                raise UsageError(
                    f"dropout_all_views is a probability in [0, 1], got {self.dropout_all_views}"
                )
        if self.tower not in TOWERS:
            raise UsageError(f"unknown tower {self.tower!r}; valid towers are {', '.join(TOWERS)}")
        if self.head_merge not in MERGES:
            raise UsageError(f"unknown head merge {self.head_merge!r}; valid merges are {', '.join(MERGES)}")
        if issubclass(cls, StateMLPMovedEncoder) and self.head_merge != "concat":
            raise UsageError(
                f"{self.encoder} feeds the offsets after each move to the head beside the action: it "
                f"needs --head-merge concat (got {self.head_merge})"
            )
        if self.action_features not in ACTION_FEATURES:
            raise UsageError(
                f"unknown action features {self.action_features!r}; valid are {', '.join(ACTION_FEATURES)}"
            )
        for name in ("embed_dim", "channels"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.critics < 1:
            raise UsageError(
                f"critics must be at least 1 (Q-networks trained as one ensemble), got {self.critics}"
            )
        if self.critics > 1 and self.state_readout:
            raise UsageError(
                f"--critics {self.critics} trains an ensemble of whole Q-networks; a pretrained state "
                "read-out is one network's (drop --state-readout, or train seeds and ensemble them with mv-eval --ensemble)"
            )
        if self.head_hidden is not None and self.head_hidden < 1:
            raise UsageError(f"head_hidden must be at least 1 (or unset: embed_dim), got {self.head_hidden}")

    @property
    def uses_depth(self) -> bool:
        return self.encoder in ENCODERS and ENCODERS[self.encoder].uses_depth

    @property
    def q_per_view(self) -> bool:
        """The encoder keeps one Q-network per view (``mv_qagg``)."""
        return self.encoder in ENCODERS and ENCODERS[self.encoder].q_per_view


def build_qnetwork(
    model: ModelConfig,
    num_views: int,
    resolution: int,
    state_dim: int | None = None,
    candidate_half: float | None = None,
) -> QNetwork | QEnsemble:
    """The Q-network ``model`` describes (a :class:`QEnsemble` of ``critics`` of them when above 1), for ``num_views`` views of ``resolution`` pixels.
    ``state_dim``: the size of ``state_mlp``'s state observation, or with ``state_readout`` the size
    of the state its image encoder is read through; ``candidate_half``: the task's block half size
    (the ``*_sorted`` state encoders). ``UsageError`` for a bad ``model``."""
    model.validate()
    m = model
    if m.state_readout:
        if state_dim is None:
            raise ValueError("a state read-out needs the size of the task's state (state_dim)")
        image = make_encoder(
            m.encoder,
            num_views,
            resolution,
            m.embed_dim,
            m.channels,
            tower=m.tower,
            dropout_all_views=m.dropout_all_views,
        )
        enc = StateReadoutEncoder(image, state_dim, m.readout_head)
    else:
        enc = make_encoder(
            m.encoder,
            num_views,
            resolution,
            m.embed_dim,
            m.channels,
            state_dim=state_dim,
            tower=m.tower,
            dropout_all_views=m.dropout_all_views,
            candidate_half=candidate_half,
        )
    net = QNetwork(
        enc,
        hidden=m.head_hidden or m.embed_dim,
        layer_norm=m.layer_norm,
        merge=m.head_merge,
        action_features=m.action_features,
    )
    if m.critics == 1:
        return net
    one = dataclasses.replace(m, critics=1)  # each member drawn afresh from the global RNG
    others = [
        build_qnetwork(one, num_views, resolution, state_dim, candidate_half) for _ in range(m.critics - 1)
    ]
    return QEnsemble([net, *others])
