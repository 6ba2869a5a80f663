"""Copy what is worth keeping of a run folder into ``results/<name>/``: a slim checkpoint (config,
counters and the online Q-network's weights only, which ``mv-eval`` reads), ``config.json``,
``metrics.csv``, ``learning_curve.png`` and the command that made it. Never the episode files.
``--share ENSEMBLE`` stores the weights an ensemble's members hold identically (their frozen towers
and read-out) once, in the ensemble's folder, and leaves each member only its own.

Usage: .venv/bin/python scripts/export_run.py RUN_DIR results/NAME --command "mv-train ..."
       .venv/bin/python scripts/export_run.py --share results/NAME_ensemble5
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

from mv_maniskill.agents.run import UsageError, ensemble_members, plain_state, read_checkpoint, share_weights
from mv_maniskill.cli.common import run_cli
from mv_maniskill.data import atomic_write_bytes, atomic_write_text


def export(run: Path, out: Path, command: str) -> None:
    ckpt = read_checkpoint(run / "checkpoint.pt")  # weights_only: no code of the file runs
    slim = {
        "config": ckpt["config"],
        "env_steps": ckpt["env_steps"],
        "episodes_written": ckpt["episodes_written"],
        "wall_s": ckpt.get("wall_s", 0.0),
        "learner": {"q": ckpt["learner"]["q"], "updates": ckpt["learner"]["updates"]},
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "checkpoint.pt", lambda f: torch.save(plain_state(slim), f))
    for name in ("config.json", "metrics.csv", "learning_curve.png", "eval_subsets.csv", "eval_subsets.png"):
        if (run / name).exists():
            shutil.copyfile(run / name, out / name)
    if command:
        atomic_write_text(out / "command.txt", command.strip() + "\n")
    size = sum(f.stat().st_size for f in out.iterdir()) / 2**20
    print(
        f"wrote {out} ({size:.1f} MiB): {ckpt['env_steps']} env steps, {ckpt['learner']['updates']} updates"
    )


def share(ensemble: Path) -> None:
    members = ensemble_members(ensemble)
    if members is None:
        raise UsageError(
            f"{ensemble} holds no ensemble.json; pass an ensemble folder written by mv-eval --ensemble"
        )
    paths = [(m / "checkpoint.pt").resolve() for m in members]
    shared, size = share_weights(paths, ensemble)
    own = sum(p.stat().st_size for p in paths)
    print(
        f"wrote {shared} ({size / 2**20:.1f} MiB); the {len(paths)} members hold {own / 2**20:.1f} MiB of their own"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, nargs="?")
    p.add_argument("out", type=Path, nargs="?")
    p.add_argument("--command", default="", help="the command that produced the run, recorded verbatim")
    p.add_argument("--share", type=Path, metavar="ENSEMBLE", help="share the members' common weights once")
    args = p.parse_args(argv)

    def run() -> None:
        if args.share is not None:
            if args.run is not None:
                raise UsageError("--share takes an ensemble folder and no RUN_DIR or OUT")
            share(args.share)
        elif args.run is None or args.out is None:
            raise UsageError("pass RUN_DIR and results/NAME, or --share ENSEMBLE")
        else:
            export(args.run, args.out, args.command)

    return run_cli("export_run.py", run)


if __name__ == "__main__":
    sys.exit(main())
