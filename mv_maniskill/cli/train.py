"""mv-train: train the paper's QT-Opt agent with a chosen encoder on a task.

Example::

    mv-train --list-recipes
    mv-train --recipe stack-large-state --demo-dir demos/sl_state
    mv-train --recipe stack-large-state --demo-dir demos/sl_state --learner.lr 3e-4   (one setting changed)
    mv-train --task MVSynthetic-v0 --encoder mv_dropout --total-env-steps 20000
    mv-train --resume runs/MVSynthetic-v0__mv_dropout__0__20261212-230000 --task ... (same flags)

``--recipe NAME`` starts from a preset of :mod:`mv_maniskill.recipes` (the settings that learned a
task), the other flags overriding single settings of it; without one the settings are
``TrainConfig``'s defaults, tuned for the synthetic task, and a run of another task says on stderr
which recipe exists for it. Argument parsing and printing only; the run folder and the training
loop are :mod:`mv_maniskill.agents.trainer` (its docstring describes the files a run writes).
"""

from __future__ import annotations

import json
import sys

import tyro

from mv_maniskill import recipes
from mv_maniskill.agents.trainer import TrainConfig, Trainer
from mv_maniskill.cli.common import UsageError, run_cli

DESCRIPTION = (
    f"{TrainConfig.__doc__} Start from a named preset with --recipe NAME (mv-train --list-recipes "
    "lists them), the other flags overriding single settings of it; without one, the defaults below "
    "are tuned for the synthetic task MVSynthetic-v0."
)


RENAMED_FLAGS = {"--learner.gamma": "--gamma"}
"""Flags of settings that have moved (see :data:`mv_maniskill.agents.config.MOVED_SETTINGS`), and
their names now: a command line written before the move means the same."""


def renamed(argv: list[str]) -> list[str]:
    """``argv`` with the flags of :data:`RENAMED_FLAGS` (also as ``--flag=value``) under their new names."""
    out = []
    for arg in argv:
        name, eq, value = arg.partition("=")
        out.append(RENAMED_FLAGS.get(name, name) + eq + value)
    return out


def split_recipe(argv: list[str]) -> tuple[str | None, bool, list[str]]:
    """``(the name after --recipe, whether --list-recipes was given, the other arguments)``;
    ``UsageError`` for a ``--recipe`` without a name or given twice."""
    name, listing, rest = None, False, []
    it = iter(argv)
    for arg in it:
        if arg in ("--list-recipes", "--list_recipes"):
            listing = True
            continue
        if arg == "--recipe" or arg.startswith("--recipe="):
            value = arg.partition("=")[2] if "=" in arg else next(it, None)
            if not value or value.startswith("--"):
                raise UsageError(f"--recipe needs a name; valid recipes are {', '.join(recipes.RECIPES)}")
            if name is not None:
                raise UsageError(f"--recipe given twice ({name}, {value}); give one")
            name = value
            continue
        rest.append(arg)
    return name, listing, rest


def parse(argv: list[str]) -> TrainConfig:
    """The TrainConfig of an mv-train command line (``--recipe`` resolved, nothing validated or
    read from disk); tyro's own errors and ``--help`` exit as tyro does."""
    name, _, rest = split_recipe(renamed(argv))
    if name is None:
        return tyro.cli(TrainConfig, args=rest, description=DESCRIPTION)
    recipe = recipes.get(name)
    cfg = tyro.cli(TrainConfig, args=rest, default=recipe.preset(), description=DESCRIPTION)
    return recipe.resolve(cfg)


def main(argv: list[str] | None = None) -> int:
    """Console entry point ``mv-train``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parsed: list[TrainConfig] = []

    def read_args() -> None:
        if split_recipe(argv)[1]:
            print(recipes.listing())
            return
        parsed.append(parse(argv))

    code = run_cli("mv-train", read_args)
    if code or not parsed:
        return code
    cfg = parsed[0]
    warning = recipes.hint(cfg.task, cfg.encoder) if cfg.recipe is None and cfg.resume is None else None
    if warning:
        print(f"mv-train: warning: {warning}", file=sys.stderr)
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
