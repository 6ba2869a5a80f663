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

    def go() -> None:
        trainer = Trainer(cfg)
        try:
            last = trainer.run()
        finally:
            trainer.close()
        summary = {
            "run_dir": str(trainer.run_dir),
            "env_steps": trainer.env_steps,
            "updates": trainer.learner.updates,
        }
        print(json.dumps({**summary, **last}))

    return run_cli("mv-train", go)


if __name__ == "__main__":
    sys.exit(main())
