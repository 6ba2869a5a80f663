"""The QT-Opt agent of the paper, split by concept.

- :mod:`.networks`: the Q-network ``Q(f(images), g(gripper), h(action))``;
- :mod:`.encoders`: the vision encoders ``f`` by name (``sv_shoulder`` ... ``mv_qagg``);
- :mod:`.cem`: CEM action selection;
- :mod:`.targets` and :mod:`.losses`: clipped double-Q targets and the cross-entropy loss;
- :mod:`.replay`: demonstrations plus recent online episodes;
- :mod:`.learner`: the update step and its checkpointable state;
- :mod:`.collect`: acting in a vectorised env, exploration and evaluation.
"""

from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.encoders import ENCODERS, StateReadoutEncoder, make_encoder
from mv_maniskill.agents.learner import Learner, LearnerConfig, set_deterministic
from mv_maniskill.agents.networks import CHANNELS, EMBED_DIM, QNetwork
from mv_maniskill.agents.replay import EpisodeReplay


def build_qnetwork(
    encoder: str,
    num_views: int,
    resolution: int,
    embed_dim: int = EMBED_DIM,
    channels: int = CHANNELS,
    layer_norm: bool = False,
    state_dim: int | None = None,
    merge: str = "add",
    action_features: str = "raw",
    tower: str = "strided",
    state_readout: bool = False,
    readout_head: str = "linear",
    dropout_all_views: float | None = None,
    head_hidden: int | None = None,
) -> QNetwork:
    """The Q-network with the encoder registered as ``encoder`` (``state_dim`` for ``state_mlp``, and
    with ``state_readout`` the size of the state its image encoder is read through, by a read-out
    :data:`mv_maniskill.agents.encoders.READOUT_HEADS` names ``readout_head``; ``dropout_all_views``: see :func:`make_encoder`; ``head_hidden``: the width of the Q-head's dense
    layers, ``embed_dim`` if None)."""
    if state_readout:
        if state_dim is None:
            raise ValueError("a state read-out needs the size of the task's state (state_dim)")
        image = make_encoder(
            encoder,
            num_views,
            resolution,
            embed_dim,
            channels,
            tower=tower,
            dropout_all_views=dropout_all_views,
        )
        enc = StateReadoutEncoder(image, state_dim, readout_head)
    else:
        enc = make_encoder(
            encoder,
            num_views,
            resolution,
            embed_dim,
            channels,
            state_dim=state_dim,
            tower=tower,
            dropout_all_views=dropout_all_views,
        )
    return QNetwork(
        enc,
        hidden=head_hidden or embed_dim,
        layer_norm=layer_norm,
        merge=merge,
        action_features=action_features,
    )


__all__ = [
    "CEMConfig",
    "CEMSampler",
    "ENCODERS",
    "EpisodeReplay",
    "Learner",
    "LearnerConfig",
    "QNetwork",
    "build_qnetwork",
    "make_encoder",
    "set_deterministic",
]
