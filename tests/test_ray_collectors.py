"""Ray collector actors (mv_maniskill.agents.distributed) on one machine with a local Ray of 2 CPUs.

The same rollout code as local collection runs inside each actor, so one Ray collector with the
local collector's seeds and weights collects the very same episodes; two collectors feed a short
training run, and a collector killed mid-run is restarted by Ray without losing a written episode.
"""

import sys
import threading
import time

import numpy as np
import pytest
import torch

from mv_maniskill.agents.collect import Collector, QPolicy
from mv_maniskill.agents.distributed import RayCollectors, RayUnavailable, check_address, import_ray
from mv_maniskill.agents.run import read_checkpoint
from mv_maniskill.agents.trainer import TrainConfig, Trainer
from mv_maniskill.cli.train import main as train_main
from mv_maniskill.data import EpisodeDir, validate_episode
from mv_maniskill.envs import make_envs

pytestmark = pytest.mark.heavy  # a local Ray cluster: not in the fast tier

ray = pytest.importorskip("ray")

TASK = "MVSynthetic-v0"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, log_to_driver=False, include_dashboard=False)
    yield ray
    ray.shutdown()


def small_cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(
        task=TASK,
        encoder="mv_towers",
        num_envs=1,
        embed_dim=16,
        channels=8,
        torch_threads=1,
        output_dir=tmp_path,
        synthetic_demos=20,
        learning_starts=64,
        eval_episodes=2,
        progress=False,
        tensorboard=False,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_missing_ray_and_a_dead_address_are_one_line_errors(tmp_path, monkeypatch, capsys):
    t = time.time()
    with pytest.raises(RayUnavailable, match="no Ray cluster answers at 127.0.0.1:1"):
        check_address("127.0.0.1:1")
    assert time.time() - t < 10  # ray.init itself retries a dead address for minutes
    with pytest.raises(RayUnavailable, match="host:port"):
        check_address("nowhere")
    args = ["--task", TASK, "--collectors", "ray", "--output-dir", str(tmp_path), "--no-progress"]
    assert train_main([*args, "--ray-address", "127.0.0.1:1", "--run-name", "dead"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no Ray cluster answers at 127.0.0.1:1" in err and len(err.splitlines()) == 1
    monkeypatch.setitem(sys.modules, "ray", None)  # what an install without the extra sees
    with pytest.raises(RayUnavailable, match=r"pip install -e '\.\[ray\]'"):
        import_ray()


def test_one_ray_collector_collects_what_the_local_collector_collects(local_ray, tmp_path):
    cfg = small_cfg(tmp_path)
    torch.manual_seed(0)
    qnet = cfg.build_qnetwork(None).eval()
    envs = make_envs(cfg, 1)
    local = Collector(
        envs,
        QPolicy(qnet, cfg.act_cem(), torch.Generator().manual_seed(11)),
        [0, 1, 2],
        explore_config=cfg.exploration,
        seed=5,
    )
    mine: list[dict] = []
    while len(mine) < 6:
        mine += [ep for _, ep in local.step()]
    envs.close()
    pool = RayCollectors(cfg, qnet, None, 1, seed=5, policy_seed=11)
    theirs: list[dict] = []
    while len(theirs) < 6:
        theirs += [ep for _, ep in pool.step()]
    pool.close()
    for a, b in zip(mine[:6], theirs[:6]):
        validate_episode(b)
        for key in ("rgb", "action", "reward", "gripper", "terminated", "truncated"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert a["success"] == b["success"]


def test_two_ray_collectors_train_and_a_killed_one_loses_no_written_episode(local_ray, tmp_path):
    ray2 = dict(
        collectors="ray",
        num_collectors=2,
        eval_interval=160,
        checkpoint_interval=40,
        weights_every=3,
        run_name="ray2",
    )
    cfg = small_cfg(tmp_path, total_env_steps=160, **ray2)
    trainer = Trainer(cfg)
    pool = trainer.collector
    killed: list[int] = []

    def kill_one_mid_run():
        while trainer.episodes_written < 4:
            time.sleep(0.05)
        pid = ray.get(pool.actors[0].pid.remote())
        ray.kill(pool.actors[0], no_restart=False)  # the process dies mid-episode; Ray restarts it
        killed.append(pid)

    thread = threading.Thread(target=kill_one_mid_run, daemon=True)
    thread.start()
    try:
        trainer.run()
    finally:
        thread.join(timeout=60)
        trainer.close()
    assert killed and pool.restarts[0] >= 1 and pool.restarts[1] == 0
    assert trainer.env_steps >= 160 and trainer.learner.updates > 0
    folder = EpisodeDir(trainer.run_dir / "episodes")
    assert len(folder.indices()) == trainer.episodes_written > 4
    for i in folder.indices():  # every written episode whole, in the one format
        validate_episode(folder.read(i))
    ckpt = read_checkpoint(trainer.run_dir / "checkpoint.pt")
    assert len(ckpt["collector"]["collectors"]) == 2 and ckpt["episodes_written"] == trainer.episodes_written
    # the run resumes on Ray collectors from its checkpoint and goes on writing episodes after it
    more = small_cfg(tmp_path, total_env_steps=220, resume=trainer.run_dir, **ray2)
    again = Trainer(more)
    assert (
        again.episodes_written == ckpt["episodes_written"]
        and again.learner.updates == ckpt["learner"]["updates"]
    )
    try:
        again.run()
    finally:
        again.close()
    assert again.env_steps >= 220 and again.episodes_written > ckpt["episodes_written"]
    assert len(EpisodeDir(again.run_dir / "episodes").indices()) == again.episodes_written
