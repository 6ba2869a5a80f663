"""How precisely must an image encoder localise? A privileged-state agent acting on noisy positions.

Evaluates a ``state_mlp`` run (trained on the true state) while Gaussian noise of std ``sigma`` (m)
is added to every 3-D position of its state observation (tool and blocks; the offsets from the tool
are recomputed from the noisy positions, so the state stays consistent), either drawn afresh every
step (``--mode step``: frame-to-frame jitter) or once per episode (``--mode episode``: a fixed bias,
as a camera-specific error would be). Prints the greedy success per ``sigma`` with its Wilson 95 %
interval. The error an image encoder reaches (``scripts/lab/state_probe.py``) can be read against it.

    python scripts/lab/state_noise_probe.py --run results/stack_large__state_mlp__offline_cql1 --sigmas 0 0.01 0.02
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import mv_maniskill  # noqa: F401  (registers the tasks)
from mv_maniskill.agents.collect import QPolicy, select_views
from mv_maniskill.agents.pretrain import state_positions
from mv_maniskill.agents.run import load_run
from mv_maniskill.cli.evaluate import acting_cem, wilson_interval


def noisy(state: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``state`` (1, D) with ``noise`` (P, 3) added to its P positions and the tool offsets recomputed."""
    pos = state_positions(state)[0] + noise
    return np.concatenate([state[0, :1], pos.reshape(-1), (pos[1:] - pos[0]).reshape(-1)])[None]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a state_mlp run folder")
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.03])
    p.add_argument("--mode", choices=["step", "episode"], default="episode")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=6_000_000, help="first reset seed (one per episode)")
    p.add_argument("--cem-samples", type=int, default=64)
    args = p.parse_args()
    torch.set_num_threads(1)
    tcfg, qnet, _, _ = load_run(__import__("pathlib").Path(args.run))
    if tcfg.encoder != "state_mlp":
        raise SystemExit(f"error: {args.run} is a {tcfg.encoder} run; this probe needs a state_mlp run")
    cem = acting_cem(tcfg, args.cem_samples)
    env = gym.make(tcfg.task, obs_mode="state")
    print(
        f"{tcfg.task}, {args.run}, noise per {args.mode}, {args.episodes} episodes per sigma, CEM {args.cem_samples}"
    )
    print("| sigma (mm) | success | Wilson 95 % | mean length |")
    print("|---:|---:|---:|---:|")
    for sigma in args.sigmas:
        rng = np.random.default_rng(args.seed)
        policy = QPolicy(qnet, cem, torch.Generator().manual_seed(0))
        wins, lengths, t0 = 0, [], time.perf_counter()
        for k in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + k)
            state = select_views(obs, [], False)["state"]
            n_pos = state_positions(state).shape[1]
            bias = rng.normal(0, sigma, (n_pos, 3))
            steps, done = 0, False
            while not done:
                noise = bias if args.mode == "episode" else rng.normal(0, sigma, (n_pos, 3))
                s = noisy(state, noise).astype(np.float32)
                action, _ = policy.act({"state": s, "gripper": s[:, :1].copy()})
                obs, _, term, trunc, info = env.step(torch.as_tensor(action))
                state = select_views(obs, [], False)["state"]
                steps, done = steps + 1, bool(term) or bool(trunc)
            wins += int(bool(info["success"]))
            lengths.append(steps)
        lo, hi = wilson_interval(wins, args.episodes)
        print(
            f"| {1000 * sigma:.0f} | {100 * wins / args.episodes:.1f} % | {100 * lo:.1f}-{100 * hi:.1f} | "
            f"{np.mean(lengths):.1f} |  ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    env.close()


if __name__ == "__main__":
    main()
