"""Where do a trained agent's greedy episodes fail? Milestones of the pick-and-place, per episode.

    python scripts/greedy_diagnosis.py --run results/stack_large__state_mlp__cem32 --episodes 20

Rolls greedy CEM episodes of a run's checkpoint in one CPU env and reads the simulator (privileged,
for diagnosis only) at every step: the tool, the block the task moves and its place target (the task's
scripted solution, ``mv_maniskill.scripted.solutions``). Prints how many episodes reached each milestone in order (tool over the
block, closed low around it, block lifted, block carried over the target, released near it,
terminated, success), the first step of each, and a step-by-step trace of the first ``--trace``
episodes. Milestones use the same tolerances for every task (see ``MILESTONES``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mv_maniskill.interface import EVAL_SEED

MILESTONES = (
    ("over_block", "tool within 2 cm of the block in x-y"),
    ("closed_at_block", "gripper closed with the tool within 3 cm of the block's centre"),
    ("lifted", "block 4 cm above where it started"),
    ("over_target", "lifted block within 2 cm of the place target in x-y"),
    ("released_near", "gripper opened with the block within 2 cm of the target in x-y, 3 cm in z"),
    ("terminated", "terminate command"),
    ("success", "task solved at the end of the episode"),
)


def run_episode(env, policy, select, seed: int) -> dict:
    from mv_maniskill.interface import TERMINATE
    from mv_maniskill.scripted import solution_for

    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    sol = solution_for(env)  # the block the task moves and its target, as the oracle reads them
    sol.begin(u, np.ones(u.num_envs, bool))
    start = sol.held(u)[0].cpu().numpy().copy()
    first: dict[str, int] = {}
    trace = []
    closed_prev = False
    for t in range(1000):
        tcp = u.agent.tcp_pos[0].cpu().numpy()
        block = sol.held(u)[0].cpu().numpy()
        target = sol.place(u)[0].cpu().numpy()
        a, q = policy.act(select(obs))
        a, q = a[0], float(q[0])
        closed = bool(u.gripper_closed()[0])
        lifted = block[2] - start[2] > 0.04
        hits = {
            "over_block": np.linalg.norm(tcp[:2] - block[:2]) < 0.02,
            "closed_at_block": closed and np.linalg.norm(tcp - block) < 0.03,
            "lifted": lifted,
            "over_target": lifted and np.linalg.norm(block[:2] - target[:2]) < 0.02,
            "released_near": closed_prev
            and not closed
            and np.linalg.norm(block[:2] - target[:2]) < 0.02
            and abs(block[2] - target[2]) < 0.03,
        }
        for k, v in hits.items():
            if v and k not in first:
                first[k] = t
        closed_prev = closed
        trace.append((t, tcp, block, target, a, q, closed))
        obs, reward, term, trunc, info = env.step(a)
        if a[TERMINATE] > 0.5 and "terminated" not in first:
            first["terminated"] = t
        if term or trunc:
            if bool(info.get("success", False)):
                first["success"] = t
            break
    return {"first": first, "trace": trace, "length": t + 1}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--run", type=Path, required=True, help="run folder (or results/ folder) with checkpoint.pt"
    )
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument(
        "--seed",
        type=int,
        default=EVAL_SEED,
        help="first episode seed (default: mv-eval's, interface.EVAL_SEED)",
    )
    p.add_argument("--trace", type=int, default=2, help="episodes to print step by step")
    p.add_argument(
        "--cem-samples", type=int, default=None, help="acting CEM samples (default: the run's, as mv-eval)"
    )
    args = p.parse_args()

    from mv_maniskill.agents.collect import QPolicy, select_views
    from mv_maniskill.agents.run import load_run
    from mv_maniskill.cli.evaluate import acting_cem
    from mv_maniskill.envs import make_env

    cfg, qnet, _, env_steps = load_run(args.run)
    env = make_env(
        cfg.task,
        obs_mode=cfg.obs_mode,
        cameras=cfg.views,
        resolution=cfg.resolution,
        step_penalty=cfg.step_penalty,
    )
    policy = QPolicy(qnet, acting_cem(cfg, args.cem_samples), torch.Generator().manual_seed(0))

    def select(obs):
        batched = {k: v[None] for k, v in obs.items()} if isinstance(obs, dict) else obs[None]
        return select_views(batched, list(range(len(cfg.views))), cfg.uses_depth)

    eps = [run_episode(env, policy, select, args.seed + i) for i in range(args.episodes)]
    env.close()
    n = len(eps)
    print(
        f"\n{cfg.task}, encoder {cfg.encoder}, {env_steps} env steps, {n} greedy episodes from seed {args.seed}, "
        f"CEM {policy.cem.config.num_samples} samples\n"
    )
    print("| milestone | episodes | first step (median) | meaning |")
    print("|---|---:|---:|---|")
    for key, meaning in MILESTONES:
        steps = [e["first"][key] for e in eps if key in e["first"]]
        med = f"{np.median(steps):.0f}" if steps else "-"
        print(f"| {key} | {len(steps)}/{n} | {med} | {meaning} |")
    print(f"\nmean length {np.mean([e['length'] for e in eps]):.1f} steps")
    np.set_printoptions(precision=3, suppress=True)
    for e in eps[: args.trace]:
        print(f"\nepisode trace ({e['length']} steps, milestones {e['first']})")
        print("step | tool xyz | block xyz | target xyz | action dx dy dz open close term | Q | closed")
        for t, tcp, block, target, a, q, closed in e["trace"]:
            print(f"{t:3d} | {tcp} | {block} | {target} | {a} | {q:.3f} | {int(closed)}")


if __name__ == "__main__":
    main()
