"""Where a cached-estimate update spends its time: the share taken by the TD targets.

    python scripts/bench/bench_targets.py [--updates 200] [--batch-size 64]

The image recipe's Q-network (deep spatial-softmax towers, state read-out of 16 numbers, embed
256, concat head, LayerNorm) with its read-out frozen learns from cached estimates (random ones
here: the cost does not depend on their values), 3-step returns, the Monte-Carlo bound and CQL's
gap term, distinct-command CEM 32 x 4 x 3, one torch thread. Prints updates/s and the share of the
update spent in ``compute_targets`` (CEM over the target network and both target Q-values): what
QT-Opt's Bellman-updater workers would take off the learner.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import mv_maniskill.agents.learner as learner_module
from mv_maniskill.agents import CEMSampler, Learner, LearnerConfig, ModelConfig, build_qnetwork
from mv_maniskill.agents.cem import CEMConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--batch-size", type=int, default=64)
    args = p.parse_args()
    torch.set_num_threads(1)
    q = build_qnetwork(ModelConfig(encoder="mv_towers", embed_dim=256, channels=32, layer_norm=True, head_merge="concat", action_features="canonical", tower="deep_spatial_softmax", state_readout=True), 3, 64, state_dim=16)  # fmt: skip
    cfg = LearnerConfig(batch_size=args.batch_size, n_step=3, mc_bound=True, cql_weight=1.0, lr=1e-4)
    learner = Learner(q, cfg, CEMSampler(CEMConfig(num_samples=32, num_elites=4, iterations=3)), seed=0)
    learner.freeze([q.encoder.image_encoder, q.encoder.readout])
    rng = np.random.default_rng(0)
    b = args.batch_size

    def obs():
        return {
            "estimate": rng.normal(size=(b, 16)).astype(np.float32),
            "gripper": rng.integers(0, 2, (b, 1)).astype(np.float32),
        }

    def batch():
        return {
            "obs": obs(),
            "next_obs": obs(),
            "action": rng.uniform(0, 1, (b, 6)).astype(np.float32),
            "reward": np.full(b, -0.005, np.float32),
            "discount": np.full(b, 0.98**3, np.float32),
            "mc_return": rng.uniform(0, 0.5, b).astype(np.float32),
        }

    spent = [0.0]
    original = learner_module.compute_targets

    def timed(*a, **k):
        t = time.perf_counter()
        out = original(*a, **k)
        spent[0] += time.perf_counter() - t
        return out

    learner_module.compute_targets = timed
    for _ in range(20):
        learner.update(batch())
    spent[0] = 0.0
    t = time.perf_counter()
    for _ in range(args.updates):
        learner.update(batch())
    wall = time.perf_counter() - t
    print(
        f"cached-estimate update, batch {b}: {args.updates / wall:.1f} updates/s; "
        f"TD targets {spent[0] / wall:.0%} of the update"
    )


if __name__ == "__main__":
    main()
