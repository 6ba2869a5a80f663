"""``mv-drift``: camera drift beyond training, the calibration-free claim tested directly.

Example::

    mv-drift results/stack_large__mv_towers__readout_2k_ss results/stack_large__mv_dropout__readout_2k_ss \\
        --camera-noise 0 0.01 0.02 0.04 0.08 --bin-noise 1 2 --episodes 100 --out drift

A PATH may be a folder that stands for an ensemble of runs (``mv-eval --ensemble ... --out DIR``
writes its ``ensemble.json``), swept as one agent. Every run is evaluated with all its views (greedy, the same seeds in every cell) under each camera
noise (the std of the per-episode uniform noise on each camera's eye, look-at point and up vector;
training used 0.01) and each scale of the bins' position noise (1 = the paper's ranges). Each cell
is an ``mv-eval`` evaluation in ``OUT/<run>/cam<c>_bin<b>/`` and is reused when run again (so a
killed sweep redoes only what it had not finished). Writes ``drift.csv``, ``drift.md`` and
``drift.png`` (success against camera noise, one line per run and bin scale) into ``--out``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from mv_maniskill.agents.run import read_config_json
from mv_maniskill.data import FolderLock
from mv_maniskill.interface import EVAL_SEED


@dataclass
class DriftConfig:
    """Success of trained runs against camera and bin noise beyond what they were trained with."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    """Run folders written by mv-train (or result folders holding checkpoint.pt and config.json), or
    ensemble folders (ensemble.json, written by mv-eval --ensemble)."""
    camera_noise: tuple[float, ...] = (0.0, 0.01, 0.02, 0.04, 0.08)
    """Camera pose noise stds to evaluate (training: 0.01)."""
    bin_noise: tuple[float, ...] = (1.0, 2.0)
    """Bin position noise scales to evaluate (training: 1.0)."""
    episodes: int = 100
    """Greedy episodes per cell."""
    num_envs: int = 2
    """Parallel environments."""
    seed: int = EVAL_SEED
    """Seed of the evaluation episodes (the same in every cell)."""
    out: Path = Path("drift")
    """Folder for the cells, drift.csv, drift.md and drift.png."""
    progress: bool = True
    """Show progress bars."""


def run(cfg: DriftConfig) -> list[dict]:
    if not cfg.runs:
        raise ValueError("give at least one run folder")
    if any(c < 0 for c in cfg.camera_noise) or any(b < 0 for b in cfg.bin_noise):
        raise ValueError(f"noise must be at least 0, got camera {cfg.camera_noise} and bin {cfg.bin_noise}")
    for r in cfg.runs:  # every run's config.json read before any cell is made
        read_config_json(Path(r) / "config.json")
    with FolderLock(cfg.out):  # one sweep writes the folder (each cell's mv-eval locks its own)
        return _sweep(cfg)


def _sweep(cfg: DriftConfig) -> list[dict]:
    """:func:`run` as the one writer of ``cfg.out``."""
    from mv_maniskill.cli.evaluate import EvalConfig
    from mv_maniskill.cli.evaluate import run as evaluate_run
    from mv_maniskill.data import atomic_write_csv, atomic_write_text

    rows = []
    for run_dir in cfg.runs:
        run_dir = Path(run_dir)
        c = read_config_json(run_dir / "config.json")
        views = "+".join(c["views"])
        for b in cfg.bin_noise:
            for cam in cfg.camera_noise:
                cell = cfg.out / run_dir.name / f"cam{cam:g}_bin{b:g}"
                ecfg = EvalConfig(
                    run=run_dir,
                    episodes=cfg.episodes,
                    subsets=(views,),
                    num_envs=cfg.num_envs,
                    seed=cfg.seed,
                    out=cell,
                    camera_noise=cam,
                    bin_noise=b,
                    progress=cfg.progress,
                )
                (r,) = evaluate_run(ecfg)
                rows.append(
                    dict(
                        run=run_dir.name,
                        encoder=c["encoder"],
                        camera_noise=cam,
                        bin_noise=b,
                        episodes=int(r["episodes"]),
                        success=float(r["success"]),
                        wilson_low=float(r["wilson_low"]),
                        wilson_high=float(r["wilson_high"]),
                    )
                )
    atomic_write_csv(cfg.out / "drift.csv", rows)
    text = markdown(rows, cfg.camera_noise, cfg.bin_noise)
    atomic_write_text(cfg.out / "drift.md", text)
    plot(rows, cfg.out / "drift.png")
    print(text)
    print(f"wrote {cfg.out / 'drift.csv'}, {cfg.out / 'drift.md'} and {cfg.out / 'drift.png'}")
    return rows


def markdown(rows: list[dict], cams: tuple[float, ...], bins: tuple[float, ...]) -> str:
    """One table per bin scale: rows = runs, columns = camera noise, success % (Wilson 95 %)."""
    lines = []
    for b in bins:
        lines += [
            f"bin noise x{b:g}, all views, success % (Wilson 95 %); training: camera noise 0.01, bins x1",
            "",
            "| run | " + " | ".join(f"camera {c:g}" for c in cams) + " |",
            "|---|" + "---:|" * len(cams),
        ]
        for name in dict.fromkeys(r["run"] for r in rows):
            cells = {r["camera_noise"]: r for r in rows if r["run"] == name and r["bin_noise"] == b}
            lines.append(
                f"| {name} | "
                + " | ".join(
                    f"{100 * cells[c]['success']:.1f} ({100 * cells[c]['wilson_low']:.1f}–{100 * cells[c]['wilson_high']:.1f})"
                    for c in cams
                )
                + " |"
            )
        lines.append("")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mv_maniskill.data import atomic_write_figure

    fig, ax = plt.subplots(figsize=(6.5, 4))
    styles = ["-", "--", ":", "-."]
    bins = list(dict.fromkeys(r["bin_noise"] for r in rows))
    for k, name in enumerate(dict.fromkeys(r["run"] for r in rows)):
        for j, b in enumerate(bins):
            mine = sorted(
                (r for r in rows if r["run"] == name and r["bin_noise"] == b), key=lambda r: r["camera_noise"]
            )
            x = np.array([r["camera_noise"] for r in mine])
            y = np.array([100 * r["success"] for r in mine])
            err = np.array(
                [y - [100 * r["wilson_low"] for r in mine], [100 * r["wilson_high"] for r in mine] - y]
            )
            ax.errorbar(x, y, yerr=err, color=f"C{k}", ls=styles[j % 4], marker="o", capsize=2,
                        label=f"{name}, bins x{b:g}")  # fmt: skip
    ax.axvline(0.01, color="grey", lw=0.8, ls=":")
    ax.text(0.011, 95, "training", color="grey", fontsize=7, va="top")
    ax.set_xlabel("camera pose noise std (eye, look-at, up)")
    ax.set_ylabel("success (%), all views")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=6)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=90)


def main(argv: list[str] | None = None) -> int:
    from .common import run_cli

    cfg = tyro.cli(DriftConfig, args=argv)
    return run_cli("mv-drift", lambda: run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
