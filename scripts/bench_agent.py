"""Benchmark the agent: learner updates/s and CEM action-selection latency, per encoder.

Usage: .venv/bin/python scripts/bench_agent.py [--resolution 64] [--threads 1] [--repeats 5]

Inputs are random uint8 images with 3 views (1 for sv_* encoders); numbers only, no asserts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mv_maniskill.agents import ENCODERS, CEMSampler, Learner, LearnerConfig, build_qnetwork
from mv_maniskill.agents.collect import QPolicy
from mv_maniskill.agents.encoders import SINGLE_VIEW_ENCODERS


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
        "reward": np.full(b, -0.05, np.float32),
        "terminated": rng.random(b) < 0.3,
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
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    print(
        f"resolution {args.resolution}, torch threads {torch.get_num_threads()}, device {args.device}, CEM 64x6x2"
    )
    print(
        f"{'encoder':<12} {'updates/s b32':>14} {'updates/s b128':>15} {'CEM ms 1 env':>13} {'2 envs':>8} {'8 envs':>8}"
    )
    for name in ENCODERS:
        v = 1 if name in SINGLE_VIEW_ENCODERS else 3
        qnet = build_qnetwork(name, v, args.resolution).to(args.device)
        learner = Learner(qnet, LearnerConfig())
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
            f"{name:<12} {ups[0]:>14.1f} {ups[1]:>15.1f} {lat[0]:>13.1f} {lat[1]:>8.1f} {lat[2]:>8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
