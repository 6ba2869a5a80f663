"""``mv-demo``: render the three camera views of each task to PNG and time a random policy.

Example::

    mv-demo --out outputs/demo --resolution 128 --steps 300
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

from ..interface import CAMERAS


@dataclass
class ViewsConfig:
    """Render each task's camera views and measure random-policy stepping speed."""

    tasks: tuple[str, ...] = ()
    """Tasks to show (default: every registered task)."""
    out: Path = Path("outputs/demo")
    """Folder for the PNG files."""
    resolution: int = 128
    """Camera width = height for the pictures."""
    steps: int = 300
    """Random-policy steps to time per task (at the 64x64 training resolution, rgb+depth)."""
    seed: int = 0
    """Reset seed of the pictured episode."""
    cameras: tuple[str, ...] = field(default_factory=lambda: CAMERAS)
    """Cameras to render."""


def _views_row(obs: dict) -> np.ndarray:
    rgb = obs["rgb"]
    d = obs["depth"][..., 0].astype(np.float32)
    lo, hi = np.percentile(d, 1), np.percentile(d, 99)
    dimg = (255 * np.clip((d - lo) / max(hi - lo, 1.0), 0, 1)).astype(np.uint8)
    top = np.concatenate(list(rgb), axis=1)
    bottom = np.concatenate([np.repeat(x[..., None], 3, axis=-1) for x in dimg], axis=1)
    return np.concatenate([top, bottom], axis=0)


def run(cfg: ViewsConfig) -> dict[str, float]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..envs import check_task, make_env, steps_per_second
    from ..tasks import TASKS

    tasks = cfg.tasks or TASKS
    for t in tasks:
        check_task(t)
    if cfg.steps < 0:
        raise ValueError(f"steps must be >= 0, got {cfg.steps}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    rows, speeds = [], {}
    for task in tasks:
        env = make_env(task, obs_mode="rgb+depth", resolution=cfg.resolution, cameras=cfg.cameras)
        obs, _ = env.reset(seed=cfg.seed)
        rows.append(_views_row(obs))
        env.close()
        env = make_env(task, obs_mode="rgb+depth", cameras=cfg.cameras)
        speeds[task] = steps_per_second(env, cfg.steps, seed=cfg.seed, desc=f"{task} random policy")
        env.close()
        print(
            f"{task}: {speeds[task]:.0f} steps/s (random policy, 3x64x64 rgb+depth, one process, incl. resets)"
        )
    fig, axes = plt.subplots(len(rows), 1, figsize=(2.2 * len(cfg.cameras), 4.6 * len(rows)), squeeze=False)
    for ax, img, task in zip(axes[:, 0], rows, tasks):
        ax.imshow(img)
        ax.set_title(f"{task}: {', '.join(cfg.cameras)} (top: RGB, bottom: depth)", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    path = cfg.out / "views.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")
    return speeds


def main(argv: list[str] | None = None) -> int:
    from .common import run_cli

    cfg = tyro.cli(ViewsConfig, args=argv)
    return run_cli("mv-demo", lambda: run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
