"""Copy what is worth keeping of a run folder into ``results/<name>/``: a slim checkpoint (config,
counters and the online Q-network's weights only, which ``mv-eval`` reads), ``config.json``,
``metrics.csv``, ``learning_curve.png`` and the command that made it. Never the episode files.

Usage: .venv/bin/python scripts/export_run.py RUN_DIR results/NAME --command "mv-train ..."
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import torch

from mv_maniskill.agents.run import plain_state, read_checkpoint
from mv_maniskill.data import atomic_write_bytes, atomic_write_text


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--command", default="", help="the command that produced the run, recorded verbatim")
    args = p.parse_args()
    ckpt = read_checkpoint(args.run / "checkpoint.pt")  # weights_only: no code of the file runs
    slim = {
        "config": ckpt["config"],
        "env_steps": ckpt["env_steps"],
        "episodes_written": ckpt["episodes_written"],
        "wall_s": ckpt.get("wall_s", 0.0),
        "learner": {"q": ckpt["learner"]["q"], "updates": ckpt["learner"]["updates"]},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "checkpoint.pt", lambda f: torch.save(plain_state(slim), f))
    for name in ("config.json", "metrics.csv", "learning_curve.png", "eval_subsets.csv", "eval_subsets.png"):
        if (args.run / name).exists():
            shutil.copyfile(args.run / name, args.out / name)
    if args.command:
        atomic_write_text(args.out / "command.txt", args.command.strip() + "\n")
    size = sum(f.stat().st_size for f in args.out.iterdir()) / 2**20
    print(
        f"wrote {args.out} ({size:.1f} MiB): {ckpt['env_steps']} env steps, {ckpt['learner']['updates']} updates"
    )


if __name__ == "__main__":
    main()
