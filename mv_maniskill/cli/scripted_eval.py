"""``mv-scripted-eval``: success rate of the scripted policies over seeded episodes (no images).

Episode ``i`` of every task and policy resets with seed ``seed + i`` (the same seeds as
``mv-collect``), in ``obs_mode="state"``, rolled out by the agent's collector with the policy beside
each env (:mod:`mv_maniskill.scripted.vector`). Prints one table row per task and policy.

Example::

    mv-scripted-eval --episodes 100 --policies oracle demo
"""

from __future__ import annotations

import math
import time
from contextlib import closing
from dataclasses import dataclass, field
from typing import Literal

import tyro

from mv_maniskill.scripted import DemoConfig


@dataclass
class ScriptedEvalConfig:
    """Measure scripted policies' success rates."""

    tasks: tuple[str, ...] = ()
    """Task ids to evaluate (default: every registered task, mv_maniskill.TASKS)."""
    policies: tuple[Literal["oracle", "demo"], ...] = ("oracle", "demo")
    """Scripted policies to evaluate."""
    episodes: int = 100
    """Seeded episodes per task and policy."""
    seed: int = 0
    """Base seed: episode i resets with seed + i."""
    noise: DemoConfig = field(default_factory=DemoConfig)
    """The demonstrator's errors (for the demo policy)."""
    progress: bool = True
    """Show a progress bar per task and policy."""
    workers: int = 1
    """Env worker processes rolling out episodes side by side (each episode depends on its seed and on
    the episodes its env ran before it: PhysX keeps contact history through a plain reset)."""


def evaluate(cfg: ScriptedEvalConfig) -> list[dict]:
    """One row per (task, policy): episodes, successes, success rate, its standard error, mean length, wall time."""
    from tqdm import tqdm

    import mv_maniskill  # noqa: F401  (registers the tasks)
    from mv_maniskill.scripted import make_policy
    from mv_maniskill.scripted.vector import scripted_episodes

    rows = []
    for task in cfg.tasks:
        for kind in cfg.policies:
            policy = make_policy(task, kind, 1, noise=cfg.noise, seed=cfg.seed)
            t0, wins, steps = time.perf_counter(), 0, 0
            seeds = range(cfg.seed, cfg.seed + cfg.episodes)
            episodes = scripted_episodes(task, policy, seeds, workers=cfg.workers, obs_mode="state")
            bar = tqdm(total=cfg.episodes, desc=f"{task} {kind}", disable=not cfg.progress, leave=False)
            with closing(episodes), bar:
                for ep in episodes:
                    wins += int(ep["success"])
                    steps += len(ep["action"])
                    bar.update(1)
            n = max(cfg.episodes, 1)
            rate = wins / n
            rows.append(
                dict(
                    task=task,
                    policy=kind,
                    episodes=cfg.episodes,
                    successes=wins,
                    success_rate=rate,
                    stderr=math.sqrt(rate * (1 - rate) / n),
                    mean_steps=steps / n,
                    wall_s=time.perf_counter() - t0,
                )
            )
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| task | policy | episodes | success | mean steps | wall s |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['policy']} | {r['episodes']} | {100 * r['success_rate']:.1f} % "
            f"± {100 * r['stderr']:.1f} ({r['successes']}/{r['episodes']}) | {r['mean_steps']:.1f} | {r['wall_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from mv_maniskill.tasks import TASKS, check_task

    from .common import run_cli

    cfg = tyro.cli(ScriptedEvalConfig, args=argv, description=__doc__.split("\n\n")[0])

    def go() -> None:
        for t in cfg.tasks:
            check_task(t)
        cfg.tasks = cfg.tasks or tuple(TASKS)
        cfg.noise.check()
        if cfg.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {cfg.episodes}")
        if cfg.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {cfg.workers}")
        print(format_table(evaluate(cfg)))

    return run_cli("mv-scripted-eval", go)


if __name__ == "__main__":
    raise SystemExit(main())
