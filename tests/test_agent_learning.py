"""QT-Opt learns MVSynthetic-v0 with several views where one view cannot.

In MVSynthetic-v0 a single view never shows one coordinate of the target (27 lattice places, 3 per
axis), so no single-view policy can succeed in more than 1/3 of episodes; with all views every
episode can be solved. The default test trains mv_dropout briefly and asks for more than a single
view can reach; the slow test trains every encoder and compares (numbers printed, run with -s).
"""

import time

import pytest
import torch

from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.collect import QPolicy, evaluate
from mv_maniskill.agents.trainer import TrainConfig, Trainer

SINGLE_VIEW_CEILING = 1 / 3


def train(tmp_path, encoder: str, steps: int, seed: int = 0) -> Trainer:
    cfg = TrainConfig(
        task="MVSynthetic-v0",
        encoder=encoder,
        total_env_steps=steps,
        seed=seed,
        output_dir=tmp_path,
        run_name=f"{encoder}-{seed}",
        synthetic_demos=300,
        eval_interval=steps,
        eval_episodes=10,
        checkpoint_interval=steps,
        torch_threads=1,
        embed_dim=32,
        channels=16,
        progress=False,
    )
    trainer = Trainer(cfg)
    trainer.run()
    return trainer


def success(trainer: Trainer, episodes: int = 100, view_mask=None) -> float:
    policy = QPolicy(trainer.qnet, CEMSampler(trainer.cfg.cem), torch.Generator().manual_seed(0), view_mask)
    out = evaluate(trainer.envs, policy, trainer.view_idx, episodes, trainer.cfg.uses_depth, seed=12345)
    return out["eval/success"]


@pytest.mark.heavy
def test_mv_dropout_beats_the_single_view_ceiling(tmp_path):
    t = time.time()
    trainer = train(tmp_path, "mv_dropout", 2500)
    rate = success(trainer)
    print(f"mv_dropout: success {rate:.2f} over 100 episodes after 2500 env steps, {time.time() - t:.0f} s")
    assert rate > SINGLE_VIEW_CEILING + 0.1  # a 1/3 policy passes this with 100 episodes ~2% of the time


@pytest.mark.slow
def test_every_encoder_learning_table(tmp_path):
    rates, rows = {}, []
    for enc in ("sv_shoulder", "sv_rgbd", "mv_towers", "mv_siamese", "mv_dropout", "mv_qagg"):
        t = time.time()
        trainer = train(tmp_path, enc, 4000)
        rates[enc] = success(trainer, 200)
        extra = ""
        if enc in ("mv_towers", "mv_dropout"):
            subsets = {"shoulder": [1, 0, 0], "shoulder+left": [1, 1, 0]}
            extra = ", ".join(f"{k} {success(trainer, 200, m):.2f}" for k, m in subsets.items())
        rows.append(
            f"{enc:<12} success {rates[enc]:.2f} (200 eval episodes), {trainer.episodes_written} training episodes, "
            f"{time.time() - t:.0f} s {extra}"
        )
        print(rows[-1], flush=True)
    print("\n".join(rows))
    assert rates["sv_shoulder"] <= SINGLE_VIEW_CEILING + 0.1
    assert rates["mv_dropout"] > rates["sv_shoulder"] + 0.15
