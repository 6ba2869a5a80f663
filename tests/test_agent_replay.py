"""Replay: demo seed loading, the ring of online episodes, sampling within episodes, restore."""

import numpy as np
import pytest

from mv_maniskill.agents.replay import EpisodeReplay, check_memory
from mv_maniskill.data import EpisodeDir


def episode(t: int, tag: int, v: int = 3, res: int = 4) -> dict[str, np.ndarray]:
    """An episode whose frame k has every pixel = tag * 10 + k, and action[k, 0] = tag * 10 + k."""
    frames = np.arange(t + 1, dtype=np.uint8) + tag * 10
    rgb = np.broadcast_to(frames[:, None, None, None, None], (t + 1, v, res, res, 3)).copy()
    action = np.zeros((t, 6), np.float32)
    action[:, 0] = frames[:-1]
    term = np.zeros(t, bool)
    term[-1] = True
    return {
        "rgb": rgb,
        "gripper": np.zeros((t + 1, 1), np.float32),
        "action": action,
        "reward": np.full(t, -0.05, np.float32),
        "terminated": term,
        "truncated": np.zeros(t, bool),
        "success": np.array(False),
        "seed": np.array(tag),
    }


def test_sampling_never_crosses_episode_boundaries(tmp_path):
    demos = EpisodeDir(tmp_path / "demos", {"cameras": ["shoulder", "left", "right"]})
    for i in range(3):
        demos.write(i, episode(2 + i, tag=i))
    replay = EpisodeReplay(capacity=2, frame_shape=(2, 4, 4), max_episode_steps=10, seed=0)
    assert replay.add_demos(demos, ["right", "shoulder"]) == 3
    for tag in (3, 4, 5):  # ring keeps the last two
        ep = episode(3, tag)
        ep["rgb"] = ep["rgb"][:, :2]
        replay.add(ep)
    assert len(replay) == 2 + 3 + 4 + 3 + 3
    b = replay.sample(4000)
    s, s2 = b["obs"]["rgb"][:, 0, 0, 0, 0].astype(int), b["next_obs"]["rgb"][:, 0, 0, 0, 0].astype(int)
    np.testing.assert_array_equal(s2, s + 1)  # next frame of the same episode
    np.testing.assert_array_equal(b["action"][:, 0], s)  # action of that frame
    tags = set((s // 10).tolist())
    assert tags == {0, 1, 2, 4, 5}  # episode 3 fell out of the ring, demos stay
    # terminated only on the last step of each episode
    last = {0: 1, 1: 2, 2: 3, 4: 2, 5: 2}
    np.testing.assert_array_equal(b["terminated"], s % 10 == np.array([last[t] for t in s // 10]))
    # the episode's action at the next frame, zeros where that frame is its last (no action follows)
    final = s % 10 == np.array([last[t] for t in s // 10])
    assert final.any() and (~final).any()
    np.testing.assert_array_equal(b["next_action"][~final, 0], s2[~final])
    np.testing.assert_array_equal(b["next_action"][final], 0)


def test_a_bootstrap_of_the_demonstrations_draws_as_many_with_replacement_by_the_seed(tmp_path):
    demos = EpisodeDir(tmp_path / "demos", {"cameras": ["shoulder", "left", "right"]})
    for i in range(20):
        demos.write(i, episode(2, tag=i))

    def loaded(bootstrap) -> list[int]:
        replay = EpisodeReplay(capacity=2, frame_shape=(3, 4, 4), max_episode_steps=10, seed=0)
        assert replay.add_demos(demos, ["shoulder", "left", "right"], bootstrap) == 20
        assert len(replay) == 20 * 2
        return [int(e["rgb"][0, 0, 0, 0, 0]) // 10 for e in replay.demos]  # each episode's tag

    assert loaded(None) == list(range(20))  # without: every episode once
    a, b, c = (loaded(np.random.default_rng([s, 11])) for s in (0, 0, 1))
    assert a == b and a != c  # the draw is the seed's
    # with replacement: of 20 draws from 20, the expected number of distinct ones is 20 (1 - (19/20)^20) = 12.8
    for draw in (a, c):
        assert draw == sorted(draw) and 8 <= len(set(draw)) < 20


def test_restore_online_rebuilds_ring_and_sampling(tmp_path):
    folder = EpisodeDir(tmp_path / "episodes", {"cameras": ["shoulder", "left", "right"]})
    a = EpisodeReplay(capacity=3, frame_shape=(3, 4, 4), max_episode_steps=10, seed=7)
    for tag in range(5):
        ep = episode(2, tag)
        a.add(ep)
        folder.write(tag, ep)
    state = a.state_dict()
    b = EpisodeReplay(capacity=3, frame_shape=(3, 4, 4), max_episode_steps=10, seed=99)
    b.restore_online(folder, 5, ["shoulder", "left", "right"])
    b.load_state_dict(state)
    x, y = a.sample(64), b.sample(64)
    np.testing.assert_array_equal(x["obs"]["rgb"], y["obs"]["rgb"])
    np.testing.assert_array_equal(x["action"], y["action"])
    with pytest.raises(ValueError, match="holds 5 of the 6 episodes"):
        b.restore_online(folder, 6, ["shoulder", "left", "right"])


def test_memory_check_and_shape_errors():
    with pytest.raises(MemoryError, match="GiB of memory is available"):
        check_memory(1 << 60, "a huge replay")
    with pytest.raises(MemoryError, match="store fewer episodes"):
        EpisodeReplay(capacity=10**9, frame_shape=(3, 64, 64), max_episode_steps=100)
    replay = EpisodeReplay(capacity=2, frame_shape=(3, 8, 8), max_episode_steps=10)
    with pytest.raises(ValueError, match="the replay stores"):
        replay.add(episode(2, 0))
    with pytest.raises(ValueError, match="empty"):
        replay.sample(1)


def test_a_run_with_demo_bootstrap_holds_its_seed_s_draw_of_the_demonstrations(tmp_path):
    from mv_maniskill import recipes
    from mv_maniskill.agents.trainer import BOOTSTRAP_STREAM, Trainer
    from mv_maniskill.synthetic import record_demos

    folder = record_demos(tmp_path / "demos", 8, seed=1)
    base = dict(encoder="mv_dropout", progress=False, tensorboard=False, output_dir=tmp_path)

    def held(seed: int, bootstrap: bool) -> list[int]:
        cfg = recipes.build(
            "synthetic-tiny", **base, demo_dir=tmp_path / "demos", seed=seed, demo_bootstrap=bootstrap,
            run_name=f"s{seed}_{bootstrap}", total_env_steps=40,
        )  # fmt: skip
        trainer = Trainer(cfg)
        try:
            eps = [folder.read(i)["action"] for i in folder.indices()]
            return [
                next(i for i, a in enumerate(eps) if np.array_equal(a, d["action"]))
                for d in trainer.replay.demos
            ]
        finally:
            trainer.close()

    assert held(0, False) == list(range(8))
    want = sorted(np.random.default_rng([3, BOOTSTRAP_STREAM]).choice(8, size=8, replace=True).tolist())
    assert held(3, True) == want and len(set(want)) < 8
