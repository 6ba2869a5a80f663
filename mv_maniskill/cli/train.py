"""mv-train: train the paper's QT-Opt agent with a chosen encoder on a task.

Example::

    mv-train --task MVSynthetic-v0 --encoder mv_dropout --total-env-steps 20000
    mv-train --resume runs/MVSynthetic-v0__mv_dropout__0__20261212-230000 --task ... (same flags)

Argument parsing and printing only; the run folder and the training loop are
:mod:`mv_maniskill.agents.trainer` (its docstring describes the files a run writes).
"""

from __future__ import annotations

import json
import sys

import tyro

from mv_maniskill.agents.trainer import TrainConfig, Trainer


def main(argv: list[str] | None = None) -> int:
    """Console entry point ``mv-train``."""
    from mv_maniskill.cli.common import run_cli

    cfg = tyro.cli(TrainConfig, args=argv)
    made: list[Trainer] = []  # the trainer, once its run folder exists

    def go() -> None:
        trainer = Trainer(cfg)
        made.append(trainer)
        try:
            last = trainer.run()
        except BaseException:
            trainer.close(discard=True)  # a run stopped before its first checkpoint leaves nothing
            raise
        trainer.close()
        summary = {
            "run_dir": str(trainer.run_dir),
            "env_steps": trainer.env_steps,
            "updates": trainer.learner.updates,
        }
        print(json.dumps({**summary, **last}))

    def interrupted() -> str:
        if not made or made[0].discarded:
            return "interrupted before the first checkpoint, so nothing was kept; start again with the same command"
        if not made[0].folder.has_checkpoint():
            return f"interrupted before the first checkpoint; start {made[0].run_dir} again with the same command"
        return (
            f"interrupted; resume from the last checkpoint with --resume {made[0].run_dir} (the same flags)"
        )

    return run_cli("mv-train", go, interrupted=interrupted)


if __name__ == "__main__":
    sys.exit(main())
