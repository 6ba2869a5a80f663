"""CEM on known objectives."""

import torch

from mv_maniskill.agents.cem import CEMConfig, CEMSampler

CENTER = torch.tensor([0.3, -0.5, 0.7])
BITS = torch.tensor([1.0, 0.0, 1.0])


def quadratic(actions: torch.Tensor) -> torch.Tensor:
    """Concave: maximum 0 at displacement CENTER and binaries BITS."""
    return -((actions[..., :3] - CENTER) ** 2).sum(-1) - ((actions[..., 3:] - BITS) ** 2).sum(-1)


def test_cem_finds_quadratic_maximum():
    cem = CEMSampler(CEMConfig(num_samples=64, num_elites=6, iterations=6))
    a, s = cem.select(quadratic, 16, torch.Generator().manual_seed(0))
    assert a.shape == (16, 6) and s.shape == (16,)
    assert (a[:, 3:] == BITS).all()
    assert (a[:, :3] - CENTER).abs().max() < 0.05
    torch.testing.assert_close(s, quadratic(a))


def test_cem_defaults_get_close_and_stay_in_bounds():
    cem = CEMSampler()
    assert (cem.config.num_samples, cem.config.num_elites, cem.config.iterations) == (64, 6, 2)
    a, _ = cem.select(quadratic, 64, torch.Generator().manual_seed(1))
    # 64 samples x 2 iterations is coarse: close on average, never far
    err = (a[:, :3] - CENTER).abs()
    assert err.mean() < 0.15 and err.max() < 0.6
    assert ((a[:, 3:] == 0) | (a[:, 3:] == 1)).all()
    # an optimum outside the bounds ends on the bound
    a, _ = cem.select(lambda x: x[..., 0] * 10, 8, torch.Generator().manual_seed(2))
    assert (a[:, :3] <= 1).all() and (a[:, :3] >= -1).all() and (a[:, 0] > 0.9).all()


def test_cem_one_score_call_per_iteration_batched():
    calls = []

    def score(actions):
        calls.append(actions.shape)
        return quadratic(actions)

    CEMSampler(CEMConfig(num_samples=32, num_elites=4, iterations=3)).select(
        score, 5, torch.Generator().manual_seed(0)
    )
    assert calls == [torch.Size([5, 32, 6])] * 3


def test_cem_seeded():
    cem = CEMSampler()
    a1, _ = cem.select(quadratic, 4, torch.Generator().manual_seed(3))
    a2, _ = cem.select(quadratic, 4, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a1, a2)
