"""The QT-Opt agent of the paper, split by concept.

- :mod:`.networks`: the Q-network ``Q(f(images), g(gripper), h(action))``;
- :mod:`.model`: which Q-network to build (:class:`ModelConfig`) and :func:`build_qnetwork`;
- :mod:`.encoders`: the vision encoders ``f`` by name (``sv_shoulder`` ... ``mv_qagg``);
- :mod:`.cem`: CEM action selection;
- :mod:`.targets` and :mod:`.losses`: clipped double-Q targets and the cross-entropy loss;
- :mod:`.replay`: demonstrations plus recent online episodes;
- :mod:`.learner`: the update step and its checkpointable state;
- :mod:`.collect`: acting in a vectorised env, exploration and evaluation.
"""

from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.encoders import ENCODERS, make_encoder
from mv_maniskill.agents.learner import Learner, LearnerConfig, set_deterministic
from mv_maniskill.agents.model import ModelConfig, build_qnetwork
from mv_maniskill.agents.networks import QNetwork
from mv_maniskill.agents.replay import EpisodeReplay

__all__ = [
    "CEMConfig",
    "CEMSampler",
    "ENCODERS",
    "EpisodeReplay",
    "Learner",
    "LearnerConfig",
    "ModelConfig",
    "QNetwork",
    "build_qnetwork",
    "make_encoder",
    "set_deterministic",
]
