"""TD targets and the loss on a tiny linear Q whose numbers are worked out by hand."""

import math

import torch
from torch import nn

from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.losses import q_loss
from mv_maniskill.agents.networks import State
from mv_maniskill.agents.targets import compute_targets, td_targets


class LinearQ(nn.Module):
    """logit = w . a + c * gripper: a tiny Q whose value is known in closed form."""

    def __init__(self, w, c):
        super().__init__()
        self.w = torch.tensor(w)
        self.c = c

    def encode(self, obs, view_mask=None):
        g = obs["gripper"].float()
        return State(torch.zeros(len(g), 1, 1), torch.ones(len(g), 1, dtype=torch.bool), g)

    def score(self, state, actions):
        return actions @ self.w + self.c * state.gripper


def test_td_target_by_hand():
    # r = -0.05, gamma = 0.9, Q1' = 0.8, Q2' = 0.6 -> min 0.6; not terminated (discount 0.9):
    #   target = -0.05 + 0.9 * 0.6 = 0.49
    # terminated (discount 0) with r = 0.95: target = 0.95 (no bootstrap)
    # r = -0.05 and Q' = 0.0 -> -0.05, clipped to 0
    # r = 1.0 and Q' = 0.5, not terminated (time-limit truncation bootstraps) -> 1.45, clipped to 1
    r = torch.tensor([-0.05, 0.95, -0.05, 1.0])
    discount = torch.tensor([0.9, 0.0, 0.9, 0.9])
    q1 = torch.tensor([0.8, 0.9, 0.0, 0.5])
    q2 = torch.tensor([0.6, 0.9, 0.3, 0.7])
    out = td_targets(r, discount, q1, q2)
    torch.testing.assert_close(out, torch.tensor([0.49, 0.95, 0.0, 1.0]))


def test_compute_targets_tiny_linear_q():
    # Both target nets: logit = w . a + c * gripper. With w = (0, 0, 0, 0, 0, 2) only terminate matters,
    # so CEM must pick terminate = 1 (logit 2 + c*g); the continuous part does not matter.
    # Target 1: c = 0   -> Q1' = sigmoid(2)       = 0.880797
    # Target 2: c = -1, gripper = 1 -> Q2' = sigmoid(1) = 0.731059  -> min = 0.731059
    # r = -0.05, gamma = 0.9, not terminated: target = -0.05 + 0.9 * 0.731059 = 0.607953
    w = [0.0, 0.0, 0.0, 0.0, 0.0, 2.0]
    t1, t2 = LinearQ(w, 0.0), LinearQ(w, -1.0)
    obs = {"rgb": torch.zeros(1, 1, 2, 2, 3, dtype=torch.uint8), "gripper": torch.ones(1, 1)}
    target, a = compute_targets(
        t1,
        t2,
        CEMSampler(CEMConfig()),
        obs,
        torch.tensor([-0.05]),
        torch.tensor([0.9]),
        torch.Generator().manual_seed(0),
    )
    assert a[0, 5] == 1.0
    expected = -0.05 + 0.9 * (1 / (1 + math.exp(-1.0)))
    assert abs(expected - 0.607953) < 1e-6
    torch.testing.assert_close(target, torch.tensor([expected]))


def test_cross_entropy_loss_by_hand():
    # logit 0 -> p = 0.5; target 0.49: loss = -(0.49 ln 0.5 + 0.51 ln 0.5) = ln 2 = 0.693147
    # logit ln 3 -> p = 0.75; target 1: loss = -ln 0.75 = 0.287682; mean = 0.490415
    # a target of 1.2 is clipped to 1.0 first
    logits = torch.tensor([0.0, math.log(3.0)])
    loss = q_loss(logits, torch.tensor([0.49, 1.2]))
    torch.testing.assert_close(loss, torch.tensor((math.log(2) - math.log(0.75)) / 2))
