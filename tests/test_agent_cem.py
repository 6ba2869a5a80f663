"""CEM on known objectives."""

import pytest
import torch

from mv_maniskill.agents.cem import CEMConfig, CEMSampler

CENTER = torch.tensor([0.3, -0.5, 0.7])
BITS = torch.tensor([1.0, 0.0, 1.0])


def quadratic(actions: torch.Tensor) -> torch.Tensor:
    """Concave: maximum 0 at displacement CENTER and binaries BITS."""
    return -((actions[..., :3] - CENTER) ** 2).sum(-1) - ((actions[..., 3:] - BITS) ** 2).sum(-1)


def test_cem_finds_quadratic_maximum():
    cem = CEMSampler(CEMConfig(num_samples=64, num_elites=6, iterations=6, binary="enumerate"))
    a, s = cem.select(quadratic, 16, torch.Generator().manual_seed(0))
    assert a.shape == (16, 6) and s.shape == (16,)
    assert (a[:, 3:] == BITS).all()
    assert (a[:, :3] - CENTER).abs().max() < 0.05
    torch.testing.assert_close(s, quadratic(a))


MOVE_BITS = torch.tensor([0.0, 1.0, 0.0])


def move_quadratic(actions: torch.Tensor) -> torch.Tensor:
    """Concave: maximum 0 at displacement CENTER with "close" and no terminate."""
    return -((actions[..., :3] - CENTER) ** 2).sum(-1) - ((actions[..., 3:] - MOVE_BITS) ** 2).sum(-1)


def test_cem_defaults_get_close_and_stay_in_bounds():
    cem = CEMSampler()
    assert (cem.config.num_samples, cem.config.num_elites, cem.config.iterations) == (32, 4, 3)
    assert cem.config.binary == "distinct"
    a, _ = cem.select(move_quadratic, 64, torch.Generator().manual_seed(1))
    assert (a[:, 3:] == MOVE_BITS).all()
    # 32 samples per searched combination x 3 iterations: close on average, rarely far (measured:
    # mean error 0.057, 95th percentile 0.15 of 192 coordinates)
    err = (a[:, :3] - CENTER).abs()
    assert err.mean() < 0.1 and err.quantile(0.95) < 0.25
    # QT-Opt's own setting (binaries as coins, 64 samples, 6 elites, 2 iterations)
    qtopt = CEMSampler(CEMConfig(num_samples=64, num_elites=6, iterations=2, binary="sample"))
    a, _ = qtopt.select(quadratic, 64, torch.Generator().manual_seed(1))
    err = (a[:, :3] - CENTER).abs()
    assert err.mean() < 0.15 and err.max() < 0.6
    assert ((a[:, 3:] == 0) | (a[:, 3:] == 1)).all()
    # an optimum outside the bounds ends on the bound
    a, _ = cem.select(lambda x: x[..., 0] * 10, 8, torch.Generator().manual_seed(2))
    assert (a[:, :3] <= 1).all() and (a[:, :3] >= -1).all() and (a[:, 0] > 0.9).all()


@pytest.mark.parametrize(
    "binary,per_call", [("distinct", [2 * 32 + 2, 64, 64]), ("enumerate", [8 * 32] * 3), ("sample", [32] * 3)]
)
def test_cem_one_score_call_per_iteration_batched(binary, per_call):
    calls = []

    def score(actions):
        calls.append(actions.shape)
        return quadratic(actions)

    CEMSampler(CEMConfig(num_samples=32, num_elites=4, iterations=3, binary=binary)).select(
        score, 5, torch.Generator().manual_seed(0)
    )
    assert calls == [torch.Size([5, n, 6]) for n in per_call]


def test_distinct_cem_covers_every_outcome_of_the_env():
    # a terminating optimum is found at zero displacement (the env ignores it), an open-and-move
    # optimum by its own CEM; "keep the gripper" is one of open and close in any state
    term_best = CEMSampler().select(quadratic, 8, torch.Generator().manual_seed(0))[0]
    assert (term_best[:, 3:] == BITS).all() and (term_best[:, :3] == 0).all()
    open_move = lambda a: move_quadratic(a[..., [0, 1, 2, 4, 3, 5]])  # noqa: E731
    a, _ = CEMSampler().select(open_move, 8, torch.Generator().manual_seed(0))
    assert (a[:, 3:] == torch.tensor([1.0, 0.0, 0.0])).all()
    assert (a[:, :3] - CENTER).abs().max() < 0.3


def test_cem_seeded():
    cem = CEMSampler()
    a1, _ = cem.select(quadratic, 4, torch.Generator().manual_seed(3))
    a2, _ = cem.select(quadratic, 4, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a1, a2)


def sharp_q(actions: torch.Tensor) -> torch.Tensor:
    """A hand-built Q whose argmax is known: bits (0, 1, 0) (close) score 3 above every other bit
    combination, and the displacement has a sharp peak (width 0.2, a cm at max_step 5 cm) at CENTER."""
    bits_ok = (actions[..., 3:] == torch.tensor([0.0, 1.0, 0.0])).all(-1).float()
    peak = torch.exp(-((actions[..., :3] - CENTER) ** 2).sum(-1) / (2 * 0.2**2))
    return 3.0 * bits_ok + peak


def test_enumerating_maximiser_finds_the_dominant_bits_and_the_sharp_peak():
    # Binaries as coins (16 samples) miss the dominant combination in some states (4 % of 256, measured);
    # enumerating scores every combination every iteration and never does.
    a, s = CEMSampler().select(sharp_q, 256, torch.Generator().manual_seed(0))
    assert (a[:, 3:] == torch.tensor([0.0, 1.0, 0.0])).all()
    assert (a[:, :3] - CENTER).norm(dim=1).median() < 0.2
    coins, _ = CEMSampler(CEMConfig(num_samples=16, binary="sample")).select(
        sharp_q, 256, torch.Generator().manual_seed(0)
    )
    assert not (coins[:, 3:] == torch.tensor([0.0, 1.0, 0.0])).all()
    assert sharp_q(coins).mean() < s.mean() - 0.2


def needle(actions: torch.Tensor) -> torch.Tensor:
    """1 within 5 mm (0.005) of NEEDLE with "close", 0 elsewhere: no sample of 32 x 3 finds it."""
    d = (actions[..., :3] - NEEDLE).abs().max(-1).values
    return ((d < 0.005) & (actions[..., 4] == 1) & (actions[..., 5] == 0)).float()


NEEDLE = torch.tensor([0.123, -0.456, 0.789])


@pytest.mark.parametrize("binary", ["distinct", "enumerate", "sample"])
def test_a_proposal_wins_where_it_scores_best_and_loses_where_it_does_not(binary):
    cem = CEMSampler(CEMConfig(binary=binary))
    g = torch.Generator().manual_seed(0)
    a, s = cem.select(needle, 8, g)
    assert (s == 0).all()  # the search alone never lands within 5 mm of the needle
    good = torch.cat([NEEDLE, torch.tensor([0.0, 1.0, 0.0])]).expand(8, 1, 6).clone()
    good[1:, 0, 4] = 0.0  # only the first state's proposal closes the gripper: only it scores
    a, s = cem.select(needle, 8, torch.Generator().manual_seed(0), proposals=good)
    assert s[0] == 1 and torch.equal(a[0], good[0, 0])
    assert (s[1:] == 0).all() and not (a[1:] == good[1:, 0]).all(-1).any()
    # against a smooth objective, a poor proposal never replaces a better search result
    far = torch.tensor([-1.0, 1.0, -1.0, 0.0, 1.0, 0.0]).expand(8, 1, 6)
    a1, s1 = cem.select(move_quadratic, 8, torch.Generator().manual_seed(2), proposals=far)
    assert (s1 > move_quadratic(far[:, 0])).all()


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(min_std=0.0), "min_std must be in \\(0, 1\\]"),
        (dict(min_std=float("nan")), "min_std must be in"),
        (dict(min_prob=0.5), "min_prob must be in \\[0, 0.5\\)"),
        (dict(min_prob=float("nan")), "min_prob must be in"),
    ],
)
def test_cem_floors_out_of_range_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        CEMConfig(**bad)
