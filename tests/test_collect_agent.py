"""``mv-collect --policy agent``: a trained agent's greedy episodes recorded as an episode folder, each
the agent acting alone from its seed (the shipped Insertion state agent in the real simulator), and
``mv-train --more-demo-dirs`` loading such a folder beside the demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill.cli import collect
from mv_maniskill.data import EpisodeDir

AGENT = "results/insertion__state_mlp_rel_sorted__recipe_q0"
TASK = "MVInsertion-v1"


def _cfg(out, episodes: int, workers: int = 1, **kw) -> collect.CollectConfig:
    base = dict(task=TASK, out=out, episodes=episodes, state=True, progress=False, workers=workers)
    return collect.CollectConfig(**{**base, "policy": "agent", "agent": AGENT, "seed": 10_000, **kw})


def _alone(seed: int, base_seed: int) -> dict[str, np.ndarray]:
    """The agent's greedy episode from ``seed`` in a fresh env of its own, its CEM generator seeded
    at every step as EpisodeSeededQPolicy says: what the folder's episode must be."""
    from mv_maniskill.agents.collect import EpisodeSeededQPolicy, select_views
    from mv_maniskill.agents.run import load_agent
    from mv_maniskill.cli.evaluate import acting_cem
    from mv_maniskill.envs import make_env

    cfg, qnet, _, _, _ = load_agent(AGENT)
    policy = EpisodeSeededQPolicy(qnet, acting_cem(cfg), base_seed)
    env = make_env(TASK, **collect.env_kwargs(_cfg("unused", 1)))
    obs, _ = env.reset(seed=seed)
    actions, success, t = [], False, 0
    while True:
        policy.generator.manual_seed(policy.draw_seed(seed, t))
        a, _ = policy.act(select_views(obs[None], [], False))
        obs, reward, term, trunc, info = env.step(a[0])
        actions.append(a[0])
        t += 1
        if term or trunc:
            success = bool(info["success"])
            break
    env.close()
    return {"action": np.stack(actions), "success": success}


@pytest.mark.heavy
def test_agent_episodes_are_the_agent_alone_from_their_seed_with_any_workers_and_resumed(tmp_path):
    out = tmp_path / "agent"
    first = collect.collect(_cfg(out, 2, workers=2))  # two envs side by side
    assert first["written"] == 2
    more = collect.collect(_cfg(out, 3))  # extended in another process's way: one env
    assert more["written"] == 1 and more["held"] == 3
    folder = EpisodeDir(out)
    assert folder.meta["policy"]["kind"] == "agent" and folder.meta["policy"]["cem"]["min_std"] == 0.005
    assert folder.meta["obs_mode"] == "state"
    for i in range(3):
        ep = folder.read(i)
        assert int(ep["seed"]) == 10_000 + i
        alone = _alone(10_000 + i, 10_000)
        assert np.array_equal(ep["action"], alone["action"]), f"episode {i} is not the agent alone"
        assert bool(ep["success"]) == alone["success"]
        assert len(ep["state"]) == len(ep["action"]) + 1
    # the draws differ with the base seed: another --seed base is another collection, not these
    policy_seeds = {collect.agent_policy(_cfg(out, 1, seed=s))[0].draw_seed(10_000, 0) for s in (0, 10_000)}
    assert len(policy_seeds) == 2


def test_agent_collection_refuses_what_the_agent_cannot_act_in(tmp_path):
    with pytest.raises(ValueError, match=r"reads state observations \(--state\)"):
        collect.validate(_cfg(tmp_path / "a", 1, state=False))
    with pytest.raises(ValueError, match="reads task MVInsertion-v1"):
        collect.validate(_cfg(tmp_path / "a", 1, task="MVStackLarge-v1"))
    with pytest.raises(ValueError, match="--policy agent and --agent RUN go together"):
        collect.validate(_cfg(tmp_path / "a", 1, agent=None))
    with pytest.raises(ValueError, match="go together"):
        collect.validate(_cfg(tmp_path / "a", 1, policy="demo"))
    with pytest.raises(ValueError, match="is not a run folder of mv-train"):
        collect.validate(_cfg(tmp_path / "a", 1, agent=tmp_path))
    assert not (tmp_path / "a").exists()


def test_a_folder_of_one_agent_is_not_extended_by_another(tmp_path):
    out = tmp_path / "agent"
    collect.collect(_cfg(out, 1))
    other = "results/insertion__state_mlp_rel_sorted__recipe_q1"
    with pytest.raises(ValueError, match="holds episodes of another configuration"):
        collect.collect(_cfg(out, 2, agent=other))
    with pytest.raises(ValueError, match="holds episodes of another configuration"):
        collect.collect(_cfg(out, 2, policy="demo", agent=None))
    assert EpisodeDir(out).indices() == [0]


def test_more_demo_dirs_join_the_demonstrations(tmp_path):
    from mv_maniskill import recipes
    from mv_maniskill.agents.trainer import Trainer
    from mv_maniskill.cli.common import UsageError
    from mv_maniskill.synthetic import record_demos

    record_demos(tmp_path / "a", 6, seed=1)
    record_demos(tmp_path / "b", 4, seed=2)
    base = dict(
        encoder="mv_dropout", progress=False, tensorboard=False, output_dir=tmp_path, total_env_steps=40
    )
    cfg = recipes.build("synthetic-tiny", **base, demo_dir=tmp_path / "a", more_demo_dirs=(tmp_path / "b",))
    trainer = Trainer(cfg)
    try:
        held = trainer.replay.demos
        assert len(held) == 10
        b0 = EpisodeDir(tmp_path / "b").read(0)
        assert np.array_equal(held[6]["action"], b0["action"])  # b's episodes after a's, in order
    finally:
        trainer.close()
    with pytest.raises(UsageError, match="pass --demo-dir too"):
        recipes.build("synthetic-tiny", **base, more_demo_dirs=(tmp_path / "b",)).validate()
    with pytest.raises(UsageError, match="more_demo_dirs: .* is not an episode folder"):
        recipes.build(
            "synthetic-tiny", **base, demo_dir=tmp_path / "a", more_demo_dirs=(tmp_path / "none",)
        ).validate()
