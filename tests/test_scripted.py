"""Scripted policies: the oracle solves every task, the demonstrator is the oracle plus seeded errors."""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill import TASKS
from mv_maniskill import interface as itf
from mv_maniskill.scripted import (
    DemoConfig,
    DemoPolicy,
    PickPlaceOracle,
    make_policy,
    policy_settings,
    run_episode,
)

ZERO_NOISE = DemoConfig(
    place_xy_std=0.0,
    pick_xy_std=0.0,
    miss_grasp_prob=0.0,
    drop_prob=0.0,
    early_release_prob=0.0,
    action_noise=0.0,
)


@pytest.fixture(scope="module", params=TASKS)
def task_env(request):
    env = gym.make(request.param, obs_mode="state")
    yield request.param, env
    env.close()


def test_oracle_solves_every_task(task_env):
    """Measured over 100 seeds the oracle solves 100 % of every task (README); 12 seeds here, and
    one miss is allowed, so a broken oracle or success test fails while a rare physics fluke does not."""
    task, env = task_env
    policy = make_policy(task, "oracle")
    eps = [run_episode(env, policy, seed) for seed in range(12)]
    assert sum(e.success for e in eps) >= 11, [e.seed for e in eps if not e.success]
    # the oracle ends episodes itself, with the terminate command, well before the time limit
    assert all(e.terminated[-1] and not e.truncated[-1] for e in eps if e.success)
    assert max(len(e) for e in eps) < gym.spec(task).max_episode_steps


def test_actions_follow_the_paper_interface(task_env):
    task, env = task_env
    policy = make_policy(task, "demo", seed=0)
    env.reset(seed=0)
    policy.reset(seed=0)
    low, high = np.array(itf.ACTION_LOW), np.array(itf.ACTION_HIGH)
    for _ in range(10):
        a = policy.act(env)
        assert a.shape == (1, itf.ACTION_DIM) and a.dtype == np.float32
        assert np.all(a >= low) and np.all(a <= high)
        assert set(np.unique(a[:, itf.OPEN :])) <= {0.0, 1.0}
        assert a[0, itf.OPEN] + a[0, itf.CLOSE] == 1.0  # one gripper command each step
        env.step(a[0])


def test_demo_without_noise_is_the_oracle():
    """Fed the same states, the demonstrator with every error at zero acts exactly as the oracle."""
    env = gym.make("MVInsertion-v1", obs_mode="state")
    oracle = make_policy("MVInsertion-v1", "oracle")
    demo = make_policy("MVInsertion-v1", "demo", noise=ZERO_NOISE, seed=99)
    env.reset(seed=3)
    oracle.reset(seed=3)
    demo.reset(seed=3)
    for _ in range(gym.spec("MVInsertion-v1").max_episode_steps):
        a = oracle.act(env)
        assert np.array_equal(a, demo.act(env))
        _, _, term, trunc, info = env.step(a[0])
        if term or trunc:
            break
    env.close()
    assert term and info["success"]


def test_demo_errors_depend_on_the_episode_seed_only():
    p = DemoPolicy(1, seed=0)
    p.reset(seed=5)
    first = (p.pick_err.copy(), p.place_err.copy(), p.drop_at.copy())
    p.reset(seed=6)
    p.reset(seed=5)
    again = (p.pick_err, p.place_err, p.drop_at)
    assert all(np.array_equal(x, y) for x, y in zip(first, again))
    p.reset(seed=6)
    assert not np.array_equal(first[1], p.place_err)


def test_demo_error_rates_follow_the_config():
    """Over 4000 draws, each error happens at its configured rate (binomial std < 0.8 %, 5 % margin)."""
    cfg = DemoConfig()
    p = DemoPolicy(4000, cfg, seed=0)
    p.reset()
    assert np.mean(p.pick_err[:, 2] > 0) == pytest.approx(cfg.miss_grasp_prob, abs=0.05)
    assert np.mean(np.isfinite(p.drop_at)) == pytest.approx(cfg.drop_prob, abs=0.05)
    assert np.mean(p.place_err[:, 2] > 0) == pytest.approx(cfg.early_release_prob, abs=0.05)
    assert np.std(p.place_err[:, :2]) == pytest.approx(cfg.place_xy_std, rel=0.05)
    lo, hi = cfg.miss_grasp_height
    missed = p.pick_err[p.pick_err[:, 2] > 0, 2]
    assert missed.min() >= lo and missed.max() <= hi


def test_a_rejudged_place_error_is_drawn_after_the_others():
    """The second place error is drawn last, at its configured rate and with the first one's std, so the
    errors drawn before it (and with probability 0 every draw) are those of the same seed without it."""
    plain, again = DemoPolicy(4000, seed=0), DemoPolicy(4000, DemoConfig(place_rejudge_prob=0.5), seed=0)
    plain.reset()
    again.reset()
    for name in ("pick_err", "place_err", "drop_at"):
        assert np.array_equal(getattr(plain, name), getattr(again, name)), name
    assert np.isnan(plain.rejudged_err).all()
    drawn = ~np.isnan(again.rejudged_err[:, 0])
    assert np.isnan(again.rejudged_err[~drawn]).all()
    assert drawn.mean() == pytest.approx(0.5, abs=0.05)
    assert np.std(again.rejudged_err[drawn]) == pytest.approx(DemoConfig().place_xy_std, rel=0.05)
    with pytest.raises(ValueError, match="place_rejudge_prob must be in"):
        DemoPolicy(1, DemoConfig(place_rejudge_prob=1.5))


def test_folder_metadata_names_a_rejudged_error_only_when_there_is_one(tmp_path):
    """A folder recorded before the setting existed names no place_rejudge_prob: at 0 the metadata is
    what it was, so such a folder resumes; at 1.0 it is named, and the two clash."""
    from mv_maniskill.data import EpisodeDir

    plain = policy_settings(DemoPolicy(1))
    assert "place_rejudge_prob" not in plain["noise"] and plain["noise"]["place_xy_std"] == 0.004
    again = policy_settings(DemoPolicy(1, DemoConfig(place_rejudge_prob=1.0)))
    assert again["noise"] == {**plain["noise"], "place_rejudge_prob": 1.0}
    EpisodeDir(tmp_path, {"policy": plain})
    EpisodeDir(tmp_path, {"policy": policy_settings(DemoPolicy(1))})  # resumes
    with pytest.raises(ValueError, match="another configuration"):
        EpisodeDir(tmp_path, {"policy": again})


@pytest.mark.parametrize("first, second, seated", [(0.012, 0.0, True), (0.0, 0.012, False)])
def test_the_rejudged_error_is_the_one_the_block_is_placed_with(first, second, seated):
    """Insertion's seat allows 6.5 mm off the slot centre: a block carried over the slot 12 mm off in x and
    then judged again to 0 mm is seated, and one carried over it exactly and then judged 12 mm off is not."""
    env = gym.make("MVInsertion-v1", obs_mode="state")
    demo = make_policy("MVInsertion-v1", "demo", noise=replace(ZERO_NOISE, place_rejudge_prob=1.0), seed=0)
    env.reset(seed=3)
    demo.reset(seed=3)
    demo.place_err[0, :2] = (first, 0.0)
    demo.rejudged_err[0] = (second, 0.0)
    for _ in range(gym.spec("MVInsertion-v1").max_episode_steps):
        _, _, term, trunc, info = env.step(demo.act(env)[0])
        if term or trunc:
            break
    env.close()
    assert term and bool(info["block_seated"]) is seated and bool(info["success"]) is seated


def test_demo_policy_is_a_modest_demonstrator_on_insertion():
    """Measured over 200 seeds the default demonstrator solves about 20 % of Insertion episodes (README).
    On 30 seeds, a rate of 20 % gives 6 successes with a std of 2.2: 1 to 13 successes is a wide
    (over 3 std) band, which an oracle-level (>= 90 %) or a broken (0 %) demonstrator falls outside."""
    env = gym.make("MVInsertion-v1", obs_mode="state")
    policy = make_policy("MVInsertion-v1", "demo", seed=0)
    wins = sum(run_episode(env, policy, seed).success for seed in range(30))
    env.close()
    assert 1 <= wins <= 13, wins


def test_make_policy_picks_the_kind_and_rejects_bad_input():
    assert type(make_policy("MVStackLarge-v1", "oracle", 2)) is PickPlaceOracle
    assert isinstance(make_policy("MVStackSmall-v1", "demo", 2, seed=1), DemoPolicy)
    assert (
        make_policy("MVInsertion-v1").cfg.tol < make_policy("MVStackLarge-v1").cfg.tol
    )  # tighter for 4.5 mm
    with pytest.raises(ValueError, match="unknown task"):
        make_policy("MVNope-v1")
    with pytest.raises(ValueError, match="unknown policy kind"):
        make_policy("MVInsertion-v1", "expert")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="drop_prob"):
        DemoPolicy(1, DemoConfig(drop_prob=1.5))
    with pytest.raises(ValueError, match="place_xy_std"):
        make_policy("MVInsertion-v1", "demo", noise=DemoConfig(place_xy_std=-0.01))


def test_policies_drive_the_unbatched_numpy_env_too():
    """Through ManiSkill's CPUGymWrapper (numpy, no env dimension) the oracle works the same way."""
    envs = pytest.importorskip("mv_maniskill.envs")
    env = envs.make_env("MVStackSmall-v1", obs_mode="state")
    ep = run_episode(env, make_policy("MVStackSmall-v1", "oracle"), seed=0)
    env.close()
    assert ep.success and ep.terminated[-1]


def test_tasks_hold_nothing_of_the_oracle_and_each_has_a_solution():
    from mv_maniskill import TASKS
    from mv_maniskill.scripted import SOLUTIONS, solution_for
    from mv_maniskill.synthetic import MVSyntheticEnv

    assert len(SOLUTIONS) == len(TASKS)
    for cls in SOLUTIONS:
        assert [n for n in dir(cls) if "oracle" in n.lower()] == []
    with pytest.raises(ValueError, match="no scripted solution for MVSyntheticEnv"):
        solution_for(MVSyntheticEnv())
