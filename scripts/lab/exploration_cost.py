"""What exploration costs: the scripted oracle's success with the collector's exploration on top.

    python scripts/lab/exploration_cost.py --episodes 40

Online episodes teach the Q-network only if some of them succeed. This rolls the oracle (100 % on
its own) through ``mv_maniskill.agents.collect.explore`` for several exploration settings and prints
its success rate, so that the defaults of ``ExplorationConfig`` can be chosen from a measurement.
Numbers only, no asserts.
"""

from __future__ import annotations

import argparse

import numpy as np

SETTINGS = [  # (epsilon, noise_std, noise_floor); noise_floor 1.0 = a fixed std of noise_std
    (0.1, 0.1, 1.0),
    (0.0, 0.1, 1.0),
    (0.0, 0.05, 1.0),
    (0.03, 0.0, 0.1),
    (0.1, 0.0, 0.1),
    (0.0, 0.2, 0.1),
    (0.03, 0.2, 0.1),
    (0.05, 0.2, 0.1),
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="MVStackLarge-v1")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=7000)
    args = p.parse_args()

    from mv_maniskill.agents.collect import ExplorationConfig, explore
    from mv_maniskill.envs import make_env
    from mv_maniskill.scripted import make_policy

    env = make_env(args.task, obs_mode="state")
    defaults = ExplorationConfig()
    print(f"{args.task}, oracle + exploration, {args.episodes} episodes per setting")
    print("| epsilon | noise std | noise floor | oracle success |")
    print("|---:|---:|---:|---:|")
    for eps, std, floor in SETTINGS:
        cfg = ExplorationConfig(epsilon=eps, noise_std=std, noise_floor=floor)
        rng = np.random.default_rng(0)
        wins = 0
        policy = make_policy(args.task, "oracle", 1)
        for i in range(args.episodes):
            env.reset(seed=args.seed + i)
            policy.reset()
            info = {}
            for _ in range(1000):
                _, _, term, trunc, info = env.step(explore(policy.act(env), cfg, rng)[0])
                if term or trunc:
                    break
            wins += bool(info.get("success", False))
        tag = (
            " (default)"
            if (eps, std, floor) == (defaults.epsilon, defaults.noise_std, defaults.noise_floor)
            else ""
        )
        print(f"| {eps} | {std} | {floor} | {wins}/{args.episodes}{tag} |", flush=True)
    env.close()


if __name__ == "__main__":
    main()
