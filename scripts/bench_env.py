"""Env stepping speed on CPU: MVStackLarge-v1 vs stock ManiSkill StackCube-v1, one and two processes.

Prints a table of steps/s (zero-displacement actions; a single env is not reset, the two-worker
vector env auto-resets), timed by ``mv_maniskill.envs.steps_per_second``. Run on an
otherwise idle machine:

    .venv/bin/python scripts/bench_env.py
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("LP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


def _make_stock(resolution: int):
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    env = gym.make(
        "StackCube-v1",
        obs_mode="rgbd",
        num_envs=1,
        sim_backend="physx_cpu",
        render_backend="cpu",
        sensor_configs=dict(width=resolution, height=resolution),
    )
    return CPUGymWrapper(env)


def _make_mv(resolution: int):
    from mv_maniskill.envs import make_env

    return make_env("MVStackLarge-v1", obs_mode="rgb+depth", resolution=resolution, single_thread=True)


def _make(name: str, resolution: int):
    import torch

    torch.set_num_threads(1)
    return _make_mv(resolution) if name == "mv" else _make_stock(resolution)


def _steps_per_s(env, steps: int, warmup: int = 10) -> float:
    """Env transitions per second over ``steps`` zero actions after ``warmup`` untimed ones; closes ``env``."""
    from mv_maniskill.envs import steps_per_second

    zeros = np.zeros(env.action_space.shape, np.float32)
    try:
        return steps_per_second(env, steps, actions=lambda rng: zeros, warmup=warmup, reset_on_end=False)
    finally:
        env.close()


def bench_single(name: str, resolution: int, steps: int) -> float:
    return _steps_per_s(_make(name, resolution), steps)


def bench_vector(name: str, resolution: int, steps: int, workers: int) -> float:
    from functools import partial

    fns = [partial(_make, name, resolution) for _ in range(workers)]
    return _steps_per_s(gym.vector.AsyncVectorEnv(fns, context="forkserver"), steps)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--resolutions", type=int, nargs="+", default=[64, 128])
    p.add_argument("--stock-steps", type=int, default=60, help="steps for the (slow) stock env")
    args = p.parse_args()
    rows = []
    for r in args.resolutions:
        for name, label, n in (
            ("mv", "MVStackLarge-v1 (3 cams, rgb+depth)", args.steps),
            ("stock", "StackCube-v1 (stock, rgbd)", args.stock_steps),
        ):
            one = bench_single(name, r, n)
            two = bench_vector(name, r, n // 2 if name == "stock" else n, 2)
            rows.append((label, f"{r}x{r}", one, two))
            print(f"{label:38s} {r:4d}px  1 proc {one:7.1f} steps/s   2 procs {two:7.1f} steps/s", flush=True)
    print("\n| env | resolution | 1 process (steps/s) | 2 worker processes (steps/s total) |")
    print("|---|---|---|---|")
    for label, res, one, two in rows:
        print(f"| {label} | {res} | {one:.0f} | {two:.0f} |")


if __name__ == "__main__":
    main()
