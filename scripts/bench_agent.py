"""Benchmark the agent: learner updates/s and CEM action-selection latency, per encoder.

Usage: .venv/bin/python scripts/bench_agent.py [--resolution 64] [--threads 1] [--repeats 5]
                                               [--precision float32 bfloat16] [--encoders mv_dropout]
                                               [--towers strided spatial_softmax] [--embed-dim 64]
                                               [--head-merge add] [--cql-weight 0]

Inputs are random uint8 images with 3 views (1 for sv_* encoders); the learner runs with its default
recipe (n-step/MC-bound targets, conservative term, random shifts, enumerating CEM). The towers
already get channels-last input (the NHWC images are permuted, not copied, to NCHW). Numbers only,
no asserts.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import torch

from mv_maniskill.agents import ENCODERS, CEMSampler, Learner, LearnerConfig, build_qnetwork
from mv_maniskill.agents.collect import QPolicy
from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS, SINGLE_VIEW_ENCODERS
from mv_maniskill.agents.networks import TOWERS


def fake_obs(n: int, v: int, res: int, depth: bool, rng: np.random.Generator) -> dict[str, np.ndarray]:
    obs = {
        "rgb": rng.integers(0, 256, (n, v, res, res, 3), dtype=np.uint8),
        "gripper": rng.integers(0, 2, (n, 1)).astype(np.float32),
    }
    if depth:
        obs["depth"] = rng.integers(300, 3000, (n, v, res, res, 1), dtype=np.uint16)
    return obs


def fake_batch(b: int, v: int, res: int, depth: bool, rng: np.random.Generator) -> dict:
    return {
        "obs": fake_obs(b, v, res, depth, rng),
        "next_obs": fake_obs(b, v, res, depth, rng),
        "action": rng.uniform(0, 1, (b, 6)).astype(np.float32),
        "reward": np.full(b, -0.005, np.float32),
        "discount": np.where(rng.random(b) < 0.3, 0.0, 0.98).astype(np.float32),
        "mc_return": rng.uniform(0, 0.5, b).astype(np.float32),
    }


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--encoders", nargs="+", default=None, help="default: every image encoder")
    p.add_argument("--towers", nargs="+", default=["strided"], choices=list(TOWERS))
    p.add_argument("--embed-dim", type=int, default=64)
    p.add_argument("--head-merge", default="add", choices=["add", "concat"])
    p.add_argument("--cql-weight", type=float, default=0.0)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    c = CEMSampler().config
    print(
        f"resolution {args.resolution}, torch threads {torch.get_num_threads()}, device {args.device}, "
        f"CEM {c.binary} {c.num_samples}x{c.num_elites}x{c.iterations}, embed {args.embed_dim}, "
        f"head {args.head_merge}, cql weight {args.cql_weight}"
    )
    print(
        f"{'encoder':<12} {'tower':<15} {'precision':<9} {'updates/s b32':>14} {'updates/s b128':>15} {'CEM ms 1 env':>13} {'2 envs':>8} {'8 envs':>8}"
    )
    names = args.encoders or [n for n in ENCODERS if n not in PRIVILEGED_ENCODERS]
    for name, tower, precision in itertools.product(names, args.towers, args.precision):
        v = 1 if name in SINGLE_VIEW_ENCODERS else 3
        torch.manual_seed(0)
        qnet = build_qnetwork(
            name,
            v,
            args.resolution,
            embed_dim=args.embed_dim,
            layer_norm=True,
            merge=args.head_merge,
            action_features="canonical",
            tower=tower,
        ).to(args.device)
        learner = Learner(qnet, LearnerConfig(precision=precision, cql_weight=args.cql_weight))
        ups = []
        for b in (32, 128):
            batch = fake_batch(b, v, args.resolution, qnet.uses_depth, rng)
            ups.append(1 / timed(lambda batch=batch, learner=learner: learner.update(batch), args.repeats))
        policy = QPolicy(qnet, CEMSampler(), torch.Generator().manual_seed(0))
        lat = []
        for n in (1, 2, 8):
            obs = fake_obs(n, v, args.resolution, qnet.uses_depth, rng)
            lat.append(1000 * timed(lambda obs=obs, policy=policy: policy.act(obs), args.repeats))
        print(
            f"{name:<12} {tower:<15} {learner.precision:<9} {ups[0]:>14.1f} {ups[1]:>15.1f} {lat[0]:>13.1f} {lat[1]:>8.1f} {lat[2]:>8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
