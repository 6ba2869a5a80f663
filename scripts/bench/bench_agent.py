"""Benchmark the agent: learner updates/s and CEM action-selection latency, per encoder and setting.

Usage: .venv/bin/python scripts/bench/bench_agent.py [--resolution 64] [--threads 1] [--repeats 5]
          [--precision float32 bfloat16] [--encoders mv_dropout state_mlp] [--towers strided]
          [--embed-dim 64] [--head-hidden 0 128] [--head-merge add] [--cql-weight 0] [--n-step 1]
          [--cem 32x3 16x2] [--propose-data off on] [--batch 32 128] [--rounds 3] [--profile]

The state agent's settings (embed 256, concat head, canonical actions, CQL 1.0, 3-step returns):
  scripts/bench/bench_agent.py --encoders state_mlp --embed-dim 256 --head-merge concat --cql-weight 1
                         --n-step 3 --batch 64 --cem 32x3 16x2 --profile

Inputs are random: uint8 images with 3 views (1 for sv_* encoders), or a ``--state-dim`` privileged
state for ``state_mlp``. ``--cem SxI`` is the learner's maximiser (S samples per searched command, I
iterations; the TD targets' and the CQL pick's CEM), ``--head-hidden`` the Q-head's width (it scores
every CEM sample). Every row runs in this one process, the
rows timed in turn over ``--rounds`` rounds (medians), so rows compare on one machine under the same
load. ``--profile`` adds, per row, the milliseconds per update of each part
:data:`mv_maniskill.agents.learner.PROFILE_PARTS` labels (``torch.profiler``; the parts' total
is below the update's wall time by the profiler's untracked glue). Numbers only, no asserts.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import statistics
import time

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from mv_maniskill.agents import ENCODERS, CEMSampler, Learner, LearnerConfig, ModelConfig, build_qnetwork
from mv_maniskill.agents.cem import CEMConfig
from mv_maniskill.agents.collect import QPolicy
from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS, SINGLE_VIEW_ENCODERS
from mv_maniskill.agents.learner import PROFILE_PARTS
from mv_maniskill.agents.networks import TOWERS


def fake_obs(
    n: int, v: int, res: int, depth: bool, rng: np.random.Generator, state_dim: int | None = None
) -> dict[str, np.ndarray]:
    obs: dict[str, np.ndarray] = {"gripper": rng.integers(0, 2, (n, 1)).astype(np.float32)}
    if state_dim is not None:
        obs["state"] = rng.normal(0, 0.3, (n, state_dim)).astype(np.float32)
        return obs
    obs["rgb"] = rng.integers(0, 256, (n, v, res, res, 3), dtype=np.uint8)
    if depth:
        obs["depth"] = rng.integers(300, 3000, (n, v, res, res, 1), dtype=np.uint16)
    return obs


def fake_batch(
    b: int, v: int, res: int, depth: bool, rng: np.random.Generator, state_dim: int | None = None
) -> dict:
    return {
        "obs": fake_obs(b, v, res, depth, rng, state_dim),
        "next_obs": fake_obs(b, v, res, depth, rng, state_dim),
        "action": rng.uniform(0, 1, (b, 6)).astype(np.float32),
        "next_action": rng.uniform(0, 1, (b, 6)).astype(np.float32),
        "reward": np.full(b, -0.005, np.float32),
        "discount": np.where(rng.random(b) < 0.3, 0.0, 0.98).astype(np.float32),
        "mc_return": rng.uniform(0, 0.5, b).astype(np.float32),
    }


def timed(fn, repeats: int) -> float:
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def part_ms(fn, repeats: int) -> dict[str, float]:
    """Milliseconds per call of each labelled part of the learner's update."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            fn()
    totals = {e.key: e.cpu_time_total / 1000 / repeats for e in prof.key_averages() if e.key in PROFILE_PARTS}
    return {k: totals.get(k, 0.0) for k in PROFILE_PARTS}


def parse_cem(text: str) -> tuple[int, int]:
    samples, _, iterations = text.partition("x")
    return int(samples), int(iterations)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--repeats", type=int, default=5, help="calls per timing")
    p.add_argument("--rounds", type=int, default=3, help="timings per row (median), rows in turn")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--encoders", nargs="+", default=None, help="default: every image encoder")
    p.add_argument("--towers", nargs="+", default=["strided"], choices=list(TOWERS))
    p.add_argument("--embed-dim", type=int, default=64)
    p.add_argument("--head-hidden", type=int, nargs="+", default=[0], help="head width (0: embed dim)")
    p.add_argument("--head-merge", default="add", choices=["add", "concat"])
    p.add_argument("--cql-weight", type=float, default=0.0)
    p.add_argument("--n-step", type=int, default=1)
    p.add_argument("--state-dim", type=int, default=16, help="state size for state_mlp (Stacking I's)")
    p.add_argument("--cem", nargs="+", default=["32x3"], help="learner CEM settings, SAMPLESxITERATIONS")
    p.add_argument(
        "--propose-data", nargs="+", default=["off"], choices=["off", "on"], help="the learner's propose_data"
    )
    p.add_argument("--batch", nargs="+", type=int, default=[32, 128])
    p.add_argument("--profile", action="store_true", help="also print ms per update of each part")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"resolution {args.resolution}, torch threads {torch.get_num_threads()}, device {args.device}, "
        f"embed {args.embed_dim}, head {args.head_merge}, cql weight {args.cql_weight}, n-step {args.n_step}"
    )
    batch_cols = " ".join(f"{'updates/s b' + str(b):>15}" for b in args.batch)
    print(
        f"{'encoder':<12} {'tower':<15} {'precision':<9} {'hidden':>6} {'cem':>5} {'propose':>7} {batch_cols} "
        f"{'act ms 1 env':>8} {'2 envs':>8} {'8 envs':>8}"
    )
    names = args.encoders or [n for n in ENCODERS if n not in PRIVILEGED_ENCODERS]
    rows = []
    for name, tower, precision, hidden, cem, propose in itertools.product(
        names, args.towers, args.precision, args.head_hidden, args.cem, args.propose_data
    ):
        v = 1 if name in SINGLE_VIEW_ENCODERS else 3
        state_dim = args.state_dim if name in PRIVILEGED_ENCODERS else None
        samples, iterations = parse_cem(cem)
        cem_cfg = CEMConfig(num_samples=samples, iterations=iterations)
        rng = np.random.default_rng(0)  # every row sees the same inputs
        torch.manual_seed(0)
        qnet = build_qnetwork(
            ModelConfig(
                encoder=name,
                embed_dim=args.embed_dim,
                layer_norm=True,
                head_merge=args.head_merge,
                action_features="canonical",
                tower=tower,
                head_hidden=hidden or None,
            ),
            v,
            args.resolution,
            state_dim=state_dim,
        ).to(args.device)
        cfg = LearnerConfig(
            precision=precision,
            cql_weight=args.cql_weight,
            n_step=args.n_step,
            propose_data=propose == "on",
        )
        learner = Learner(qnet, cfg, CEMSampler(cem_cfg))
        policy = QPolicy(qnet, CEMSampler(cem_cfg), torch.Generator().manual_seed(0))
        batches = [fake_batch(b, v, args.resolution, qnet.uses_depth, rng, state_dim) for b in args.batch]
        obs = [fake_obs(n, v, args.resolution, qnet.uses_depth, rng, state_dim) for n in (1, 2, 8)]
        jobs = [functools.partial(learner.update, b) for b in batches]
        jobs += [functools.partial(policy.act, o) for o in obs]
        for job in jobs:
            job()  # warm-up
        label = f"{name:<12} {tower:<15} {learner.precision:<9} {hidden or args.embed_dim:>6} {cem:>5} {propose:>7}"
        rows.append((label, jobs, [[] for _ in jobs]))
    # rounds over all rows in turn, so that load from elsewhere on the machine hits every row alike
    for _ in range(args.rounds):
        for _, jobs, times in rows:
            for job, t in zip(jobs, times):
                t.append(timed(job, args.repeats))
    for label, jobs, times in rows:
        med = [statistics.median(t) for t in times]
        nb = len(args.batch)
        ups_cols = " ".join(f"{1 / m:>15.1f}" for m in med[:nb])
        lat_cols = " ".join(f"{1000 * m:>8.1f}" for m in med[nb:])
        print(f"{label} {ups_cols} {lat_cols}", flush=True)
        if args.profile:
            parts = part_ms(jobs[0], args.repeats)
            print(
                f"{'':<12} ms/update at batch {args.batch[0]}: "
                + ", ".join(f"{k.split('/')[1]} {ms:.1f}" for k, ms in parts.items()),
                flush=True,
            )


if __name__ == "__main__":
    main()
