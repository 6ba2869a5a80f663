"""The reverse curriculum: its schedule worked by hand, and its starts replayed in the real simulation
(the state a start's prefix leaves is the recorded demonstration's state at that step)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from mv_maniskill import interface
from mv_maniskill.agents.collect import Collector
from mv_maniskill.agents.curriculum import CurriculumConfig, ReverseCurriculum
from mv_maniskill.data import EpisodeDir
from mv_maniskill.envs import FRESH_SCENE, make_vec_env
from mv_maniskill.scripted import make_policy
from mv_maniskill.scripted.vector import scripted_episodes

TASK = "MVInsertion-v1"


def test_schedule_by_hand():
    # two demonstrations of 5 and 7 actions; advance by 2 once 2 curriculum episodes in a row succeed
    acts = [np.arange(5 * 6, dtype=np.float32).reshape(5, 6), np.zeros((7, 6), np.float32)]
    cur = ReverseCurriculum(
        [10, 11],
        acts,
        CurriculumConfig(step_back=2, window=2, threshold=0.5, initial_fraction=0.0),
        fresh_seed=100,
    )
    starts = [cur.next_start() for _ in range(20)]
    assert {s.demo for s in starts} == {0, 1}
    for s in starts:  # the agent takes over before the last action
        assert len(s.prefix) == len(acts[s.demo]) - 1 and s.seed == [10, 11][s.demo]
    first = next(s for s in starts if s.demo == 0)
    np.testing.assert_array_equal(first.prefix, acts[0][:4])
    cur.report(first, True)
    assert cur.back == 1  # one episode of a window of two
    cur.report(first, False)
    assert cur.back == 3  # [1, 0]: 0.5 reaches the threshold 0.5, so the start moves 2 steps back
    assert {len(cur.next_start().prefix) for _ in range(20)} == {5 - 3, 7 - 3}


def test_advances_and_ends():
    acts = [np.zeros((5, 6), np.float32), np.zeros((7, 6), np.float32)]
    cfg = CurriculumConfig(step_back=2, window=2, threshold=1.0, initial_fraction=0.0)
    cur = ReverseCurriculum([10, 11], acts, cfg, fresh_seed=100)
    s = cur.next_start()
    cur.report(s, True)
    cur.report(s, False)  # window [1, 0]: 0.5 < 1.0
    assert cur.back == 1
    cur.report(s, True)  # window [0, 1]
    assert cur.back == 1
    cur.report(s, True)  # window [1, 1]: advance, and the window starts over
    assert (cur.back, cur.advances, cur.results) == (3, 1, [])
    assert cur.stats()["curriculum/back_share"] == pytest.approx(3 / 7)
    starts = [cur.next_start() for _ in range(20)]
    assert {len(x.prefix) for x in starts} == {5 - 3, 7 - 3}
    for _ in range(2):  # back 3 -> 5 -> 7: every demonstration from its beginning
        cur.report(s, True)
        cur.report(s, True)
    assert cur.back == 7 and cur.done
    fresh = [cur.next_start() for _ in range(3)]  # the real task: new seeds, no prefix
    assert [x.seed for x in fresh] == [101, 102, 103]
    assert all(len(x.prefix) == 0 and x.demo == -1 for x in fresh)
    cur.report(fresh[0], False)  # fresh starts are not judged
    assert cur.results == []


def test_initial_fraction_and_state_dict():
    acts = [np.zeros((5, 6), np.float32)]
    cur = ReverseCurriculum([10], acts, CurriculumConfig(initial_fraction=0.25), rng_seed=3, fresh_seed=50)
    starts = [cur.next_start() for _ in range(2000)]
    share = np.mean([s.demo == -1 for s in starts])
    assert 0.22 < share < 0.28  # 0.25 +- 3 sigma of 2000 draws (0.029)
    fresh = [s.seed for s in starts if s.demo == -1]
    assert fresh == list(range(51, 51 + len(fresh)))
    state = cur.state_dict()
    a = [cur.next_start() for _ in range(10)]
    cur2 = ReverseCurriculum([10], acts, CurriculumConfig(initial_fraction=0.25), rng_seed=99, fresh_seed=50)
    cur2.load_state_dict(state)
    b = [cur2.next_start() for _ in range(10)]
    assert [(x.seed, len(x.prefix)) for x in a] == [(x.seed, len(x.prefix)) for x in b]


@pytest.mark.parametrize(
    "bad", [dict(step_back=0), dict(window=0), dict(threshold=float("nan")), dict(initial_fraction=1.5)]
)
def test_config_ranges(bad):
    with pytest.raises(ValueError, match="curriculum"):
        CurriculumConfig(**bad)


class _Terminate:
    """Always the terminate command (ends the episode on its first step)."""

    def act(self, obs):
        a = np.zeros((len(obs["gripper"]), interface.ACTION_DIM), np.float32)
        a[:, interface.TERMINATE] = 1.0
        return a, np.zeros(len(a), np.float32)


@pytest.fixture(scope="module")
def oracle_demos(tmp_path_factory):
    """Two oracle episodes of Insertion in state mode (the oracle seats the block in both), each in a
    fresh scene as mv-collect records them (a reused scene carries contact state into the next episode)."""
    root = tmp_path_factory.mktemp("demos")
    folder = EpisodeDir(
        root, {"task": TASK, "cameras": list(interface.CAMERAS), "resolution": 64, "obs_mode": "state"}
    )
    for i, ep in enumerate(
        scripted_episodes(TASK, make_policy(TASK, "oracle"), [7, 8], obs_mode="state", **FRESH_SCENE)
    ):
        folder.write(i, ep)
    return root


def test_replayed_start_is_the_recorded_state(oracle_demos):
    folder = EpisodeDir(oracle_demos)
    demos = {int(e["seed"]): e for e in folder}
    assert all(bool(e["success"]) for e in demos.values())
    cfg = CurriculumConfig(step_back=20, window=2, threshold=1.0, initial_fraction=0.0)
    cur = ReverseCurriculum.from_folder(oracle_demos, cfg)
    assert sorted(cur.seeds) == [7, 8]
    envs = make_vec_env(
        TASK, 1, obs_mode="state", autoreset_mode=gym.vector.AutoresetMode.DISABLED, **FRESH_SCENE
    )  # one env: the episodes finish in the order their starts were drawn
    try:
        col = Collector(envs, _Terminate(), [], starts=cur)
        episodes = []
        while len(episodes) < 6:
            episodes += [ep for _, ep in col.step()]
    finally:
        envs.close()
    # the first two episodes begin one step before the demonstration's terminate (back 1): the oracle
    # has seated and released the block there, so terminating succeeds; two successes (the window)
    # move the start 20 steps back, before the grasp, where terminating fails
    for k, ep in enumerate(episodes):
        demo = demos[int(ep["seed"])]
        back = 1 if k < 2 else 21
        np.testing.assert_allclose(ep["state"][0], demo["state"][len(demo["action"]) - back], atol=1e-5)
        assert bool(ep["success"]) == (k < 2) and len(ep["action"]) == 1
    assert (cur.back, cur.advances) == (21, 1)
    # every step not recorded was a prefix step: T - 1 for each of the first two, T - 21 for the others
    lengths = [len(demos[int(ep["seed"])]["action"]) for ep in episodes]
    assert col.replayed == sum(t - 1 for t in lengths[:2]) + sum(t - 21 for t in lengths[2:])
    assert col.transitions == len(episodes)


def _train_args(tmp_path, demos) -> list[str]:
    return [
        "--task", TASK, "--encoder", "state_mlp", "--demo-dir", str(demos), "--num-envs", "1",
        "--embed-dim", "16", "--learner.batch-size", "16", "--learning-starts", "32",
        "--cem.num-samples", "8", "--cem.num-elites", "2", "--act-cem-samples", "8",
        "--eval-episodes", "1", "--eval-interval", "40", "--checkpoint-interval", "40",
        "--torch-threads", "1", "--no-progress", "--no-tensorboard", "--curriculum.reverse",
        "--curriculum.initial-fraction", "0",
        "--output-dir", str(tmp_path), "--run-name", "cur",
    ]  # fmt: skip


def test_reverse_curriculum_needs_demonstrations(tmp_path, capsys):
    from mv_maniskill.cli.train import main

    args = [a for a in _train_args(tmp_path, "x") if a not in ("--demo-dir", "x")]
    assert main(args + ["--total-env-steps", "10"]) == 2
    assert (
        "curriculum.reverse starts episodes inside demonstrations: pass --demo-dir" in capsys.readouterr().err
    )
    assert not (tmp_path / "cur").exists()


@pytest.mark.heavy
def test_training_run_keeps_and_resumes_its_curriculum(tmp_path, oracle_demos, capsys):
    from mv_maniskill.agents.run import read_checkpoint
    from mv_maniskill.cli.train import main

    args = _train_args(tmp_path, oracle_demos)
    assert main(args + ["--total-env-steps", "40"]) == 0
    ck = read_checkpoint(tmp_path / "cur" / "checkpoint.pt")
    cur = ck["curriculum"]
    assert cur["back"] >= 1 and cur["fresh"] > 1_000_000  # fresh seeds far from the demonstrations'
    header, *rows = (tmp_path / "cur" / "metrics.csv").read_text().splitlines()
    assert any(",curriculum/back," in r for r in rows) and any(",collect/replayed_steps," in r for r in rows)
    # online episodes start inside the demonstrations: the first (back 1) is a single agent step long
    first = EpisodeDir(tmp_path / "cur" / "episodes").read(0)
    assert int(first["seed"]) in (7, 8) and len(first["action"]) <= 60 - 25
    assert ck["collector"]["replayed"] > 0  # every start so far had a prefix (initial_fraction 0)
    assert main(args + ["--total-env-steps", "80", "--resume", str(tmp_path / "cur")]) == 0
    again = read_checkpoint(tmp_path / "cur" / "checkpoint.pt")
    assert again["env_steps"] >= 80 and again["curriculum"]["advances"] >= cur["advances"]
    # the replayed steps are counted over the whole run, not from the resume
    assert again["collector"]["replayed"] >= ck["collector"]["replayed"] + 1
