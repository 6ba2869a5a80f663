"""The Q-learning loss: cross-entropy between ``sigmoid(logit)`` and a TD target in ``[0, 1]``."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def q_loss(logits: Tensor, targets: Tensor) -> Tensor:
    """Mean binary cross-entropy of ``sigmoid(logits)`` against ``targets`` (clipped to [0, 1])."""
    return F.binary_cross_entropy_with_logits(logits, targets.clamp(0.0, 1.0))
