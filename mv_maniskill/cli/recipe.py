"""``mv-recipe``: the staged image recipe as one timed, resumable job, from demonstrations to an
ensemble of Q-learning seeds evaluated on camera subsets (``--state``: the task's state recipe the same way).

Example::

    mv-recipe --out runs/recipe_sl_300                                   (Stacking I, mv_dropout)
    mv-recipe --encoder mv_towers --demos-from runs/recipe_sl_300 --out runs/recipe_sl_300_mv_towers
    mv-recipe --task MVInsertion-v1 --out runs/recipe_ins_300
    mv-recipe --offline-updates 2500 --pretrained-from runs/recipe_sl_300/q0 --out runs/recipe_sl_300_u2500
    mv-recipe --print-args 1                                             (run q1's mv-train arguments)
    mv-recipe --state --task MVStackSmall-v1 --out runs/recipe_ss_state   (privileged state, the task's 10 seeds)

The stages, each a row of ``OUT/stages.csv`` (``stage,seconds,status``, rewritten atomically):

1. ``collect``: record ``--demos`` demonstrations of the task as images (``OUT/demos_rgb``) and the
   same episodes as state labels (``OUT/demos_state``); with ``--demos-from DIR`` DIR's are used
   (the same episodes for every encoder), the row then holds DIR's recording time (status
   ``reused``); for ``sv_rgbd``, which reads depth, the image episodes are recorded again with
   depth, the same seeds (``OUT/demos_rgbd``), and that time is its collect stage;
2. ``pretrain_q0``: run q0 pretrains the towers and their state read-out on them
   (``--pretrain-updates`` steps), then Q-learns on the frozen read-out (offline, cached estimates);
   with ``--pretrained-from RUN`` every seed, q0 included, Q-learns on RUN's frozen read-out instead;
3. ``more_seeds``: runs q1 .. q{N-1} Q-learn on q0's frozen read-out, two at a time;
4. ``evaluate_{SEED}_{SUBSETS}``: the seeds act as one ensemble (``mv-eval --ensemble``) on
   ``--eval-episodes`` greedy episodes from ``--eval-seed`` (``--subsets all``: every camera subset).

The row ``training`` (status ``total``) sums stages 1-3. Every run is ``mv-train --recipe
stack-large-image`` with the flags that vary here (its log is ``OUT/qK.log``, appended to when it
resumes); run qK gets seed ``--seed-base + K`` (``--state`` with F folders: K div F). Single-view encoders get twice the pretraining and Q-learning updates, as in
the paper, unless ``--pretrain-updates`` / ``--offline-updates`` are given. The same command run
again skips the stages ``stages.csv`` records as done and resumes the others: a collection fills
its folder up, a run with a checkpoint resumes from it (a pretraining from its last report). A
failed stage's row says ``failed`` and the command names its log. ``OUT/recipe.json`` holds the
training settings: a command with other ones is refused for that folder, except for the evaluation
settings (another ``--eval-seed`` or ``--subsets`` is a new evaluation stage, its own row). One job
writes an output folder at a time.

``--state`` runs the task's state recipe (``mv-train --recipe {insertion,stack-small,stack-large}-state``:
privileged object positions, a diagnosis of the RL recipe, never a paper result) through the same
stages: ``collect`` records ``--demos`` (default 1,000) state demonstrations (``OUT/demos_state``;
with several ``--demo-rejudge`` values the same episodes once per value, ``OUT/demos_state_1``, ...),
``seeds`` trains the runs q0 .. q{N-1} alike, two at a time (no pretraining; run qK on folder K mod
their number), and the evaluation acts with the recipe's CEM (default 200 episodes from seed
4,000,000, the state figures' scenes). The seeds and folders default to the task's
(``mv_maniskill.recipes.STATE_ENSEMBLES``).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

RECIPE = "stack-large-image"
"""The mv_maniskill.recipes preset every run starts from."""
TRAINING_STAGES = ("collect", "pretrain_q0", "more_seeds")
"""The stages the ``training`` row of stages.csv sums."""
STATE_TRAINING_STAGES = ("collect", "seeds")
"""The same for ``--state``, whose seeds share no pretraining."""
STAGE_FIELDS = ["stage", "seconds", "status"]
SEEDS_AT_ONCE = 2
"""Q-learning runs of the more_seeds stage that run side by side."""


@dataclass
class RecipeConfig:
    """Run the staged image recipe: demonstrations and their state labels, pretraining with Q-seed 0,
    more Q-seeds on its frozen read-out, and the seeds' evaluation as one ensemble."""

    task: str = "MVStackLarge-v1"
    """Task id, one of mv_maniskill.TASKS."""
    state: bool = False
    """Run the task's state recipe (privileged object positions, a diagnosis, never a paper result)
    instead of the image recipe: state demonstrations only, every seed trained alike."""
    demos: int | None = None
    """Demonstrations to record (images, and the same episodes as state labels); default 300, with
    --state 1,000 (state only)."""
    encoder: str | None = None
    """Encoder of every run: sv_shoulder, sv_rgbd, mv_towers, mv_siamese, mv_dropout (the default) or
    mv_qagg; with --state a state_mlp* encoder, default the state recipe's."""
    pretrain_updates: int | None = None
    """Pretraining steps of run q0 (default 16,000; 32,000 for the single-view encoders)."""
    q_seeds: int | None = None
    """Q-learning runs q0 .. q{N-1}, evaluated as one ensemble; default 5, with --state the task's
    (mv_maniskill.recipes.STATE_ENSEMBLES)."""
    offline_updates: int | None = None
    """Offline Q-learning updates of every run (default 5,000; 10,000 for the single-view encoders)."""
    seed_base: int = 0
    """Run qK gets --seed SEED_BASE+K (with --state and F demonstration folders SEED_BASE + K div F):
    another value makes another training seed of the same recipe (other initial weights and batches
    for the pretraining and every Q-learning seed)."""
    train_eval_episodes: int | None = None
    """Greedy episodes of each Q-learning run's own evaluations (mv-train --eval-episodes); default
    20, with --state the state recipe's (2: its score is the ensemble's evaluation)."""
    eval_episodes: int | None = None
    """Greedy episodes per camera subset of the ensemble's evaluation; default 100, with --state 200."""
    eval_seed: int | None = None
    """Seed of the ensemble's first evaluation episode (episodes no run trained on); default
    11,000,000, with --state 4,000,000."""
    subsets: tuple[str, ...] | None = None
    """Camera subsets of the ensemble's evaluation, each as camera names joined by '+', or all (every
    subset of the encoder's views); default all the encoder's views together."""
    pretrained_from: str | None = None
    """A pretrained run whose frozen read-out every seed, q0 included, Q-learns on (no pretraining)."""
    demo_rejudge: tuple[float, ...] | None = None
    """Chance per demonstration that the demonstrator judges the target again as it starts to descend
    (mv-collect --noise.place-rejudge-prob: a fresh place error, so its data hold sideways corrections
    over the target at an unchanged success rate); default with --state the task's
    (mv_maniskill.recipes.STATE_ENSEMBLES), 0 for the image recipe. With --state several values
    record one folder of the same episodes for each (demos_state, demos_state_1, ...) and run qK learns
    from folder K mod their number. Not with --demos-from (the demonstrations are that folder's)."""
    demos_from: str | None = None
    """An earlier mv-recipe output folder whose demonstrations (demos_rgb, demos_state) are used
    instead of recording new ones; its collect time is counted as this job's."""
    out: str | None = None
    """Output folder (default runs/recipe_TASK_DEMOS)."""
    print_args: int | None = None
    """Print run qK's mv-train arguments, one a line, and exit without running anything."""

    # -- what the settings imply ------------------------------------------------------------------
    @property
    def state_recipe(self) -> str:
        """The mv_maniskill.recipes preset of --state's runs (the task's state recipe)."""
        from mv_maniskill import recipes

        if self.task not in recipes.TASK_NAMES:
            raise ValueError(
                f"--state needs a task with a state recipe, one of {', '.join(recipes.TASK_NAMES)}; got {self.task}"
            )
        return f"{recipes.TASK_NAMES[self.task][0]}-state"

    def state_preset(self):
        """The state recipe's TrainConfig (its encoder, evaluation and offline updates are --state's defaults)."""
        from mv_maniskill import recipes

        return recipes.get(self.state_recipe).preset()

    @property
    def model(self) -> str:
        """The encoder of every run."""
        if self.encoder is not None:
            return self.encoder
        return self.state_preset().encoder if self.state else "mv_dropout"

    @property
    def num_seeds(self) -> int:
        """The Q-learning runs (--q-seeds, or its default)."""
        from mv_maniskill.recipes import state_ensemble

        if self.q_seeds is not None:
            return self.q_seeds
        return state_ensemble(self.task)["q_seeds"] if self.state else 5

    @property
    def num_demos(self) -> int:
        return self.demos if self.demos is not None else (1000 if self.state else 300)

    @property
    def rejudges(self) -> tuple[float, ...]:
        """The place_rejudge_prob of each demonstration folder ((0,) with --demos-from: this job records none)."""
        from mv_maniskill.recipes import state_ensemble

        if self.demo_rejudge is not None:
            return tuple(self.demo_rejudge)
        return state_ensemble(self.task)["demo_rejudge"] if self.state and not self.demos_from else (0.0,)

    @property
    def state_demo_dirs(self) -> list[str]:
        """The state demonstration folders, one per --demo-rejudge value (the first from --demos-from)."""
        more = [f"{self.output}/demos_state_{k}" for k in range(1, len(self.rejudges))]
        return [f"{self.demo_source}/demos_state", *more]

    @property
    def train_eval(self) -> int:
        if self.train_eval_episodes is not None:
            return self.train_eval_episodes
        return self.state_preset().eval_episodes if self.state else 20

    @property
    def episodes(self) -> int:
        """Greedy episodes of the ensemble's evaluation (per camera subset)."""
        return self.eval_episodes if self.eval_episodes is not None else (200 if self.state else 100)

    @property
    def first_eval_seed(self) -> int:
        return self.eval_seed if self.eval_seed is not None else (4_000_000 if self.state else 11_000_000)

    @property
    def single_view(self) -> bool:
        return self.model.startswith("sv_")

    @property
    def training_stages(self) -> tuple[str, ...]:
        return STATE_TRAINING_STAGES if self.state else TRAINING_STAGES

    @property
    def pretrain(self) -> int:
        """q0's pretraining steps: the paper gives its single-view models twice the updates (none with --state)."""
        if self.state:
            return 0
        return self.pretrain_updates if self.pretrain_updates is not None else 16000 * (1 + self.single_view)

    @property
    def offline(self) -> int:
        if self.offline_updates is not None:
            return self.offline_updates
        return self.state_preset().offline_updates if self.state else 5000 * (1 + self.single_view)

    @property
    def output(self) -> str:
        if self.out is not None:
            return self.out
        return f"runs/recipe_{self.task}_{'state_' * self.state}{self.num_demos}"

    @property
    def demo_source(self) -> str:
        """The folder holding demos_rgb and demos_state."""
        return self.demos_from if self.demos_from else self.output

    @property
    def demo_images(self) -> str:
        """The demonstrations every run learns from: images (sv_rgbd's, with depth, are its own), or
        with --state the first folder of state episodes (run qK's: :meth:`run_demos`)."""
        if self.state:
            return self.state_demo_dirs[0]
        if self.model == "sv_rgbd":
            return f"{self.output}/demos_rgbd"
        return f"{self.demo_source}/demos_rgb"

    def run_demos(self, k: int) -> str:
        """The demonstrations run qK learns from: with --state folder K mod their number."""
        if self.state:
            dirs = self.state_demo_dirs
            return dirs[k % len(dirs)]
        return self.demo_images

    def run_seed(self, k: int) -> int:
        """Run qK's training seed: SEED_BASE + K, with several demonstration folders SEED_BASE + K div
        their number, so each folder's runs are its seeds 0, 1, ... (the ensemble of one job per folder)."""
        folders = len(self.rejudges) if self.state else 1
        return self.seed_base + k // folders

    @property
    def eval_subsets(self) -> tuple[str, ...]:
        """The evaluation's subsets as given to mv-eval (``("all",)``: every subset)."""
        if self.state:
            return ("state",)
        if self.subsets:
            return tuple(self.subsets)
        return ("shoulder",) if self.single_view else ("shoulder+left+right",)

    @property
    def evaluate_stage(self) -> str:
        return f"evaluate_{self.first_eval_seed}_{'_'.join(self.eval_subsets)}"

    def training_settings(self) -> dict:
        """What the training stages' outputs depend on (recipe.json of the output folder)."""
        out = {
            "task": self.task,
            "demos": self.num_demos,
            "encoder": self.model,
            "pretrain_updates": self.pretrain,
            "q_seeds": self.num_seeds,
            "offline_updates": self.offline,
            "seed_base": self.seed_base,
            "train_eval_episodes": self.train_eval,
            "pretrained_from": self.pretrained_from,
            "demos_from": self.demos_from,
        }
        rejudges = self.rejudges
        if rejudges != (0.0,):  # named only when set, so a folder from before the setting still resumes
            out["demo_rejudge"] = rejudges[0] if len(rejudges) == 1 else list(rejudges)
        return {**out, "state": True} if self.state else out  # an image folder's file is as it was


def encoder_args(encoder: str) -> list[str]:
    """How the encoder's settings differ from the recipe's (mv_dropout's)."""
    if encoder == "mv_dropout":
        return []
    if encoder == "mv_qagg":  # one read-out and one Q-network per view
        return ["--dropout-all-views", "None", "--readout-head", "per_view"]
    return ["--dropout-all-views", "None"]  # the share of samples keeping all views is mv_dropout's alone


def qlearn_args(cfg: RecipeConfig, k: int) -> list[str]:
    """The mv-train arguments of run qK (without ``--resume``)."""
    out = cfg.output
    if cfg.state:  # every seed alike: the state recipe on the state demonstrations
        return [
            "--recipe", cfg.state_recipe, "--task", cfg.task, "--encoder", cfg.model, "--demo-dir",
            cfg.run_demos(k), "--offline-updates", str(cfg.offline), "--eval-episodes", str(cfg.train_eval),
            "--no-progress", "--seed", str(cfg.run_seed(k)), "--output-dir", out, "--run-name", f"q{k}",
        ]  # fmt: skip
    if k == 0 and not cfg.pretrained_from:  # q0 pretrains the read-out the others start from
        start = [
            "--pretrain-state-dir",
            f"{cfg.demo_source}/demos_state",
            "--pretrain-updates",
            str(cfg.pretrain),
        ]
    else:
        start = ["--pretrained-from", cfg.pretrained_from or f"{out}/q0"]
    return [
        "--recipe", RECIPE, "--task", cfg.task, "--encoder", cfg.model, *encoder_args(cfg.model),
        "--demo-dir", cfg.demo_images, *start, "--offline-updates", str(cfg.offline),
        "--eval-episodes", str(cfg.train_eval), "--no-progress", "--seed", str(cfg.run_seed(k)),
        "--output-dir", out, "--run-name", f"q{k}",
    ]  # fmt: skip


def collect_args(cfg: RecipeConfig) -> list[list[str]]:
    """The mv-collect argument lists of the collect stage (none when --demos-from's are used as they are)."""
    out, n = cfg.output, str(cfg.num_demos)

    def rejudged(p: float) -> list[str]:
        return ["--task", cfg.task] + (["--noise.place-rejudge-prob", str(p)] if p else [])

    def state_labels(p: float, folder: str) -> list[str]:
        return [*rejudged(p), "--out", folder, "--episodes", n, "--state", "--no-progress"]

    if cfg.state:  # one folder per --demo-rejudge value
        return [] if cfg.demos_from else [state_labels(*a) for a in zip(cfg.rejudges, cfg.state_demo_dirs)]
    common = rejudged(cfg.rejudges[0])
    state = state_labels(cfg.rejudges[0], f"{out}/demos_state")
    if cfg.model == "sv_rgbd":
        rgbd = [*common, "--out", cfg.demo_images, "--episodes", n, "--cameras", "shoulder"]
        return [[*rgbd, "--no-progress"]] + ([] if cfg.demos_from else [state])
    if cfg.demos_from:
        return []
    rgb = [*common, "--out", f"{out}/demos_rgb", "--episodes", n, "--no-depth", "--no-progress"]
    return [rgb, state]


def evaluate_args(cfg: RecipeConfig) -> list[str]:
    """The mv-eval arguments of the evaluation stage: run q0 with the other seeds as one ensemble."""
    out = cfg.output
    members = [f"{out}/q{k}" for k in range(1, cfg.num_seeds)]
    args = ["--run", f"{out}/q0"]
    if members:
        args += ["--ensemble", *members]
    args += ["--episodes", str(cfg.episodes), "--seed", str(cfg.first_eval_seed)]
    if cfg.eval_subsets not in (("all",), ("state",)):
        args += ["--subsets", *cfg.eval_subsets]
    return args + ["--out", f"{out}/eval_ensemble", "--no-progress"]


# -- checks ---------------------------------------------------------------------------------------
def validate(cfg: RecipeConfig) -> None:
    """``ValueError`` with one line for settings that cannot work (names and counts only; nothing read)."""
    from mv_maniskill import interface
    from mv_maniskill.agents.encoders import ENCODERS, PRIVILEGED_ENCODERS
    from mv_maniskill.cli.evaluate import parse_subsets
    from mv_maniskill.tasks import check_task

    check_task(cfg.task)
    if cfg.state:
        cfg.state_recipe  # noqa: B018  (a task without a state recipe is refused here)
        states = sorted(PRIVILEGED_ENCODERS)
        if cfg.model not in states:
            raise ValueError(
                f"--state trains on object positions: --encoder must be a state encoder, one of "
                f"{', '.join(states)}; got {cfg.model!r}"
            )
        for flag, value in (("--pretrain-updates", cfg.pretrain_updates), ("--pretrained-from", cfg.pretrained_from),
                            ("--subsets", cfg.subsets)):  # fmt: skip
            if value is not None:
                raise ValueError(
                    f"{flag} is for the image recipe; --state has no pretraining and no camera subsets"
                )
    else:
        images = [e for e in ENCODERS if e not in PRIVILEGED_ENCODERS]
        if cfg.model not in images:
            raise ValueError(
                f"unknown image encoder {cfg.model!r}; valid encoders are {', '.join(images)} "
                "(state encoders with --state)"
            )
    counts = {
        "--demos": (cfg.num_demos, 1),
        "--q-seeds": (cfg.num_seeds, 1),
        "--pretrain-updates": (cfg.pretrain, 0 if cfg.state else 1),
        "--offline-updates": (cfg.offline, 0),
        "--seed-base": (cfg.seed_base, 0),
        "--train-eval-episodes": (cfg.train_eval, 1),
        "--eval-episodes": (cfg.episodes, 1),
        "--eval-seed": (cfg.first_eval_seed, 0),
    }
    for flag, (value, least) in counts.items():
        if value < least:
            raise ValueError(f"{flag} must be >= {least}, got {value}")
    if cfg.demo_rejudge is not None:
        if cfg.demos_from:
            raise ValueError(
                "--demo-rejudge records demonstrations; with --demos-from they are that folder's"
            )
        values = " ".join(str(p) for p in cfg.demo_rejudge)
        if not cfg.demo_rejudge:
            raise ValueError("--demo-rejudge needs at least one chance in [0, 1]")
        if not all(0.0 <= p <= 1.0 for p in cfg.demo_rejudge):  # NaN fails too
            raise ValueError(f"each --demo-rejudge value must be a chance in [0, 1], got {values}")
        if len(cfg.demo_rejudge) > 1 and not cfg.state:
            raise ValueError(
                f"--demo-rejudge {values}: one folder per value is for --state; the image recipe records one"
            )
    if len(cfg.rejudges) > cfg.num_seeds:
        values = " ".join(str(p) for p in cfg.rejudges)
        raise ValueError(
            f"--demo-rejudge {values} records {len(cfg.rejudges)} demonstration folders but --q-seeds "
            f"{cfg.num_seeds} trains fewer runs; give at least one run per folder, or fewer values"
        )
    if cfg.print_args is not None and not 0 <= cfg.print_args < cfg.num_seeds:
        raise ValueError(
            f"--print-args must name a run from 0 to {cfg.num_seeds - 1} (--q-seeds), got {cfg.print_args}"
        )
    views = ("shoulder",) if cfg.single_view else interface.CAMERAS
    if cfg.state:
        pass
    elif "all" in cfg.eval_subsets:
        if len(cfg.eval_subsets) > 1:
            raise ValueError(f"--subsets all stands alone (every subset), got {' '.join(cfg.eval_subsets)}")
    else:
        parse_subsets(cfg.eval_subsets, views)
    for flag, value in (
        ("--out", cfg.out),
        ("--demos-from", cfg.demos_from),
        ("--pretrained-from", cfg.pretrained_from),
    ):
        if value is not None and not value:
            raise ValueError(f"{flag} needs a folder, got an empty string")


def check_inputs(cfg: RecipeConfig) -> None:
    """``FileNotFoundError`` / ``ValueError`` with one line for input folders that are not there."""
    if cfg.demos_from:
        src = Path(cfg.demos_from)
        if not src.is_dir():
            raise FileNotFoundError(
                f"--demos-from {src}: no such folder; give an earlier mv-recipe --out folder"
            )
        if cfg.state:
            needed = ["demos_state", "stages.csv"]
        else:
            needed = ["demos_state"] + ([] if cfg.model == "sv_rgbd" else ["demos_rgb", "stages.csv"])
        missing = [n for n in needed if not (src / n).exists()]
        if missing:
            raise FileNotFoundError(
                f"--demos-from {src} lacks {', '.join(missing)}; give an mv-recipe --out folder whose "
                f"collect stage is done (it holds {', '.join(needed)})"
            )
    if cfg.pretrained_from and not (Path(cfg.pretrained_from) / "checkpoint.pt").exists():
        raise FileNotFoundError(
            f"--pretrained-from {cfg.pretrained_from} holds no checkpoint.pt; give a run folder written by mv-train"
        )


def check_settings(cfg: RecipeConfig) -> None:
    """Write ``OUT/recipe.json`` (the training settings), or ``ValueError`` when the folder's differ:
    a stage done there would be skipped under settings it was not made with. A folder without one
    (an older job's) takes this command's."""
    import json

    from mv_maniskill.data import atomic_write_text, read_json

    path = Path(cfg.output) / "recipe.json"
    now = cfg.training_settings()
    if path.exists():
        saved = read_json(path, "mv-recipe settings file (recipe.json)")
        diff = [f"{k} {saved.get(k)} there, {v} here" for k, v in now.items() if saved.get(k) != v]
        if diff:
            raise ValueError(
                f"{cfg.output} was started with other settings ({'; '.join(diff)}); give the same "
                "settings to resume it, or another --out (the evaluation settings may differ)"
            )
    atomic_write_text(path, json.dumps(now, indent=2) + "\n")


# -- stages.csv -----------------------------------------------------------------------------------
class Stages:
    """The rows of ``OUT/stages.csv``: ``stage, seconds, status`` (done, reused, failed, total),
    one per stage in the order they run, rewritten atomically after every change. A file written before the status column
    existed holds finished stages only: its rows read as done (``training`` as total). ``training``:
    the stages the ``training`` row sums."""

    def __init__(self, folder: str | os.PathLike, training: tuple[str, ...] = TRAINING_STAGES):
        from mv_maniskill.data import read_csv

        self.training = training
        self.path = Path(folder) / "stages.csv"
        self.rows: dict[str, dict[str, str]] = {}
        if self.path.exists():
            for r in read_csv(self.path, ("stage", "seconds"), "stage table (stages.csv)"):
                status = r.get("status") or ("total" if r["stage"] == "training" else "done")
                self.rows[r["stage"]] = {"stage": r["stage"], "seconds": r["seconds"], "status": status}
        self.write()

    def done(self, stage: str) -> bool:
        row = self.rows.get(stage)
        return row is not None and row["status"] in ("done", "reused")

    def seconds(self, stage: str) -> int:
        return int(float(self.rows[stage]["seconds"]))

    def set(self, stage: str, seconds: int, status: str) -> None:
        self.rows[stage] = {"stage": stage, "seconds": str(seconds), "status": status}
        self.write()

    def total(self) -> None:
        """The ``training`` row, once every training stage is done."""
        if all(self.done(s) for s in self.training):
            self.set("training", sum(self.seconds(s) for s in self.training), "total")

    def write(self) -> None:
        from mv_maniskill.data import atomic_write_csv

        first = [*self.training, "training"]  # then the evaluations, as they were added
        order = [s for s in first if s in self.rows] + [s for s in self.rows if s not in first]
        atomic_write_csv(self.path, [self.rows[s] for s in order], STAGE_FIELDS)


def collect_seconds(folder: str) -> int:
    """The collect stage's seconds in another mv-recipe folder's stages.csv."""
    from mv_maniskill.data import read_csv

    path = Path(folder) / "stages.csv"
    for r in read_csv(path, ("stage", "seconds"), "stage table (stages.csv)"):
        if r["stage"] == "collect":
            return int(float(r["seconds"]))
    raise ValueError(f"{path} has no collect row; its demonstrations were not recorded by mv-recipe")


# -- running --------------------------------------------------------------------------------------
class StageFailed(Exception):
    """A command of a stage exited with an error (the message names it and its log)."""


def _command(module: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", f"mv_maniskill.cli.{module}", *args]


def _child_env() -> dict[str, str]:
    """The environment of the stages' commands: they import the same mv_maniskill as this one."""
    import mv_maniskill

    root = str(Path(mv_maniskill.__file__).resolve().parents[1])
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": root + (os.pathsep + path if path else "")}


def _stop(procs: list[subprocess.Popen]) -> None:
    """End the commands still running: a moment to stop on their own (a Ctrl-C reaches them too),
    then SIGTERM, then SIGKILL; a run killed so resumes from its last checkpoint."""
    for sig, grace in ((None, 10.0), (signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        live = [p for p in procs if p.poll() is None]
        if not live:
            return
        for p in live:
            if sig is not None:
                p.send_signal(sig)
        end = time.monotonic() + grace
        while time.monotonic() < end and any(p.poll() is None for p in live):
            time.sleep(0.1)


def run_commands(jobs: list[tuple[str, list[str], Path | None]], at_once: int) -> None:
    """Run ``(name, argv, log)`` jobs, ``at_once`` side by side (a log of None: this terminal), each
    batch to its end; ``StageFailed`` naming every failed one once its batch has ended."""
    for i in range(0, len(jobs), at_once):
        batch, procs = jobs[i : i + at_once], []
        t0 = time.monotonic()
        try:
            for _, argv, log in batch:
                if log is None:
                    procs.append(subprocess.Popen(argv, env=_child_env()))
                    continue
                with open(log, "ab") as f:
                    procs.append(subprocess.Popen(argv, env=_child_env(), stdout=f, stderr=subprocess.STDOUT))
            running = dict(enumerate(procs))
            while running:  # each run's line as it ends
                for j, p in list(running.items()):
                    if p.poll() is None:
                        continue
                    del running[j]
                    name, _, log = batch[j]
                    if p.returncode == 0 and log is not None:
                        print(f"[mv-recipe]   {name} done in {round(time.monotonic() - t0)} s", flush=True)
                time.sleep(0.2)
        except BaseException:
            _stop(procs)
            raise
        failed = [(name, log, p.returncode) for (name, _, log), p in zip(batch, procs) if p.returncode]
        if failed:
            raise StageFailed(
                "; ".join(
                    f"{n} exited with code {c}" + (f" (its log: {lg})" if lg else "") for n, lg, c in failed
                )
            )


def qlearn_job(cfg: RecipeConfig, k: int) -> tuple[str, list[str], Path]:
    """Run qK's mv-train command, resumed from its checkpoint if it has one; its log OUT/qK.log."""
    run = Path(cfg.output) / f"q{k}"
    args = qlearn_args(cfg, k)
    if (run / "checkpoint.pt").exists():
        args += ["--resume", str(run)]
    return f"mv-train q{k}", _command("train", args), Path(cfg.output) / f"q{k}.log"


def run_recipe(cfg: RecipeConfig) -> Stages:
    """Run every stage not done yet (see the module docstring); returns the stage table."""
    from mv_maniskill.data import FolderLock

    out = Path(cfg.output)
    check_inputs(cfg)
    with FolderLock(out):  # one job per output folder
        check_settings(cfg)
        stages = Stages(out, cfg.training_stages)
        collect = (
            "collect",
            lambda: [("mv-collect", _command("collect", a), None) for a in collect_args(cfg)],
            1,
        )
        evaluate = (
            cfg.evaluate_stage,
            lambda: [("mv-eval", _command("evaluate", evaluate_args(cfg)), None)],
            1,
        )
        if cfg.state:  # no pretraining: every seed alike, two at a time
            seeds = ("seeds", lambda: [qlearn_job(cfg, k) for k in range(cfg.num_seeds)], SEEDS_AT_ONCE)
            plan = [collect, seeds, evaluate]
        else:
            plan = [
                collect,
                ("pretrain_q0", lambda: [qlearn_job(cfg, 0)], 1),
                ("more_seeds", lambda: [qlearn_job(cfg, k) for k in range(1, cfg.num_seeds)], SEEDS_AT_ONCE),
                evaluate,
            ]
        for n, (stage, jobs, at_once) in enumerate(plan, start=1):
            head = f"[mv-recipe] {n}/{len(plan)} {stage}"
            if stages.done(stage):
                print(f"{head}: done before ({stages.rows[stage]['seconds']} s), skipped", flush=True)
            elif stage == "collect" and cfg.demos_from and (cfg.state or cfg.model != "sv_rgbd"):
                seconds = collect_seconds(cfg.demos_from)
                stages.set(stage, seconds, "reused")
                print(
                    f"{head}: the demonstrations of {cfg.demos_from} ({seconds} s to record there)",
                    flush=True,
                )
            else:
                todo = jobs()
                names = ", ".join(dict.fromkeys(name for name, _, _ in todo)) or "nothing to run"
                print(f"{head}: running ({names})", flush=True)
                t0 = time.monotonic()
                try:
                    run_commands(todo, at_once)
                except StageFailed as e:
                    stages.set(stage, round(time.monotonic() - t0), "failed")
                    raise StageFailed(f"stage {stage} failed: {e}") from None
                stages.set(stage, round(time.monotonic() - t0), "done")
                print(f"{head}: done in {stages.rows[stage]['seconds']} s", flush=True)
            if stage == cfg.training_stages[-1]:
                stages.total()
        return stages


def main(argv: list[str] | None = None) -> int:
    """Console entry point ``mv-recipe``."""
    from mv_maniskill.cli.common import run_cli

    cfg = tyro.cli(RecipeConfig, args=argv, description=__doc__.split("\n\n")[0])
    failed: list[str] = []

    def go() -> None:
        validate(cfg)
        if cfg.print_args is not None:
            print("\n".join(qlearn_args(cfg, cfg.print_args)))
            return
        try:  # a kill is a Ctrl-C here (run_cli), which stops the stages' commands too
            stages = run_recipe(cfg)
        except StageFailed as e:
            failed.append(str(e))
            return
        print(stages.path.read_text(), end="")

    code = run_cli(
        "mv-recipe",
        go,
        interrupted=f"interrupted; the same command resumes it (stages done: {cfg.output}/stages.csv)",
    )
    if failed:
        print(f"mv-recipe: error: {failed[0]}; the same command resumes it", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    raise SystemExit(main())
