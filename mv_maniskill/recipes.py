"""Named training presets: each a complete :class:`~mv_maniskill.agents.trainer.TrainConfig`, the
settings that learned a task, so that they live in one place instead of long command lines.

    mv-train --list-recipes
    mv-train --recipe stack-large-state --demo-dir demos/sl_state
    mv-train --recipe stack-large-state --demo-dir demos/sl_state --learner.lr 3e-4 --seed 1

    from mv_maniskill import recipes
    cfg = recipes.build("stack-large-state", demo_dir=Path("demos/sl_state"))

``TrainConfig``'s own defaults (``mv-train`` without ``--recipe``) are tuned for the synthetic check
task, not for the simulated tasks. A recipe pins every setting its source command gave, including
those that equal today's defaults, so that a later change of a default does not change what it
trains (tests/test_recipes.py checks the settings it leaves to the defaults against the
``config.json`` of the run it comes from). Flags given with ``--recipe`` override single settings of
the preset. A run's ``config.json`` records the recipe it started from (``recipe``).

Paths are the user's: a recipe that needs demonstrations names the flag that gives them (a
:class:`Need`) and says how to record them, and stops with a one-line ``UsageError`` until it is
given. Settings a recipe leaves unset that ``TrainConfig`` derives (the views from the encoder, the
resolution from the task) are derived again from the settings the command ends with, so
``--recipe stack-large-image --encoder sv_shoulder`` sees the shoulder camera only, as
``--encoder sv_shoulder`` alone does.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from mv_maniskill.agents.cem import CEMConfig
from mv_maniskill.agents.learner import LearnerConfig
from mv_maniskill.agents.trainer import TrainConfig
from mv_maniskill.cli.common import UsageError
from mv_maniskill.synthetic import ENV_ID as SYNTHETIC_TASK

DERIVED = ("views", "resolution")
"""TrainConfig settings that ``__post_init__`` derives when unset (from the encoder and the task)."""


@dataclass(frozen=True)
class Need:
    """A setting a recipe cannot choose for the user (a path on their machine)."""

    field: str
    """The TrainConfig field, e.g. ``demo_dir`` (flag ``--demo-dir``)."""
    what: str
    """What to pass and how to make it; ``{task}`` becomes the run's task."""
    when: Callable[[TrainConfig], bool] | None = None
    """Needed only for the settings this says yes to; None: always."""

    @property
    def flag(self) -> str:
        return "--" + self.field.replace("_", "-")


@dataclass(frozen=True)
class Recipe:
    """One named preset: the settings that differ from or pin TrainConfig's, the paths it needs."""

    name: str
    description: str
    """One line: the task, what the agent reads, and where the settings come from."""
    settings: Mapping[str, Any]
    """TrainConfig keyword arguments (nested settings as LearnerConfig / CEMConfig instances)."""
    needs: tuple[Need, ...] = ()
    replaces: str = ""
    """The command line (or script) whose settings this recipe is, with its paths as placeholders."""
    source: str | None = None
    """The results folder of a run made with these settings, if one is kept."""

    def preset(self) -> TrainConfig:
        """The preset as ``mv-train``'s defaults: the settings, ``recipe`` set to this name, the
        derived settings left unset (derived again once the command's flags are applied)."""
        cfg = TrainConfig(**copy.deepcopy(dict(self.settings)), recipe=self.name)
        for name in DERIVED:
            if name not in self.settings:
                setattr(cfg, name, None)
        return cfg

    def resolve(self, cfg: TrainConfig) -> TrainConfig:
        """``cfg`` (the preset with the command's flags applied) made whole: a recipe that pretrains
        and is given ``--pretrained-from`` starts from that run's pretrained encoder instead, so its
        own pretraining settings are dropped (unless the command set them: then TrainConfig refuses
        the pair); then ``UsageError`` naming the first :class:`Need` still unset."""
        own = self.settings
        if cfg.pretrained_from is not None and own.get("pretrain_updates", 0) > 0:
            drop: dict[str, Any] = {}
            if cfg.pretrain_updates == own["pretrain_updates"]:
                drop["pretrain_updates"] = 0
                if cfg.pretrain_keypoints == own.get("pretrain_keypoints", 0.0):
                    drop["pretrain_keypoints"] = 0.0
            cfg = dataclasses.replace(cfg, **drop)
        for need in self.needs:
            if getattr(cfg, need.field) is None and (need.when is None or need.when(cfg)):
                raise UsageError(f"recipe {self.name} needs {need.flag}: {need.what.format(task=cfg.task)}")
        return cfg

    def config(self, **overrides: Any) -> TrainConfig:
        """The complete TrainConfig of this recipe with ``overrides`` (TrainConfig keyword arguments)
        applied, resolved (:meth:`resolve`). Not yet validated: :meth:`TrainConfig.validate` reads the
        paths (the Trainer validates before it starts)."""
        cfg = self.preset()
        kwargs = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)}
        kwargs.update(overrides)
        return self.resolve(TrainConfig(**kwargs))


# -- the recipes -------------------------------------------------------------------------------------
def _pretrains(cfg: TrainConfig) -> bool:
    return cfg.pretrain_updates > 0


STATE_ENSEMBLES: dict[str, dict[str, Any]] = {
    # demonstrations that correct over the slot (the demonstrator judges its place target again as it
    # starts to descend): ten seeds 56.5 -> 65.5 % on Insertion at an unchanged demonstrator rate;
    # twenty 75.0 % of 200 unused episodes, 71.5 % on two other sets where ten scored 65.5 / 68.5 %
    "MVInsertion-v1": dict(q_seeds=20, demo_rejudge=(1.0,)),
    # five seeds on the plain demonstrations and five on the same episodes rejudged, one ensemble:
    # 85.5 % of 200 unused episodes; the plain five 72.0 %, the rejudged five 79.5 %
    "MVStackSmall-v1": dict(q_seeds=10, demo_rejudge=(0.0, 1.0)),
}
"""What ``mv-recipe --state`` trains for a task where it differs from five seeds on one folder of
plain demonstrations: ``q_seeds`` runs, and one folder of the same episodes per ``demo_rejudge``
value (``mv-collect --noise.place-rejudge-prob``), run qK learning from folder K mod their number
(docs/results.md, "A demonstrator that corrects over the slot", "Two demonstrators in one ensemble")."""


def state_ensemble(task: str) -> dict[str, Any]:
    """``q_seeds`` and ``demo_rejudge`` of ``mv-recipe --state`` on ``task`` (:data:`STATE_ENSEMBLES`)."""
    return {"q_seeds": 5, "demo_rejudge": (0.0,), **STATE_ENSEMBLES.get(task, {})}


def state_demos(task: str) -> Need:
    """The state recipe's --demo-dir, and how to record it for ``task``."""
    p = state_ensemble(task)["demo_rejudge"][0]  # one run learns from the first folder
    rejudge = f" --noise.place-rejudge-prob {p}" if p else ""
    return Need(
        "demo_dir",
        f"a folder of state demonstrations, e.g. mv-collect --task {{task}} --state --episodes 1000{rejudge} --out DIR",
    )


IMAGE_DEMOS = Need(
    "demo_dir",
    "a folder of image demonstrations, e.g. mv-collect --task {task} --episodes 300 --no-depth --out DIR "
    "(keep depth for sv_rgbd)",
)
STATE_LABELS = Need(
    "pretrain_state_dir",
    "the --demo-dir episodes recorded again as state labels (mv-collect --task {task} --state with the "
    "same --episodes and --seed), or --pretrained-from RUN to start from a run that pretrained",
    when=_pretrains,
)

STATE_SETTINGS: dict[str, Any] = dict(
    encoder="state_mlp",
    offline_updates=5000,
    total_env_steps=2,
    num_envs=2,
    eval_interval=100_000,
    eval_episodes=2,
    embed_dim=256,
    head_merge="concat",
    learner=LearnerConfig(n_step=3, lr=1e-4, cql_weight=1.0),
    act_cem_samples=64,  # what the runs' reported evaluations acted with (mv-eval --cem-samples 64)
)
"""The state diagnosis (privileged object positions): 1,000 state demonstrations and the offline
phase alone; the run's own evaluation is two episodes (its score is mv-eval's)."""

STATE_TASK_SETTINGS: dict[str, dict[str, Any]] = {
    "MVStackLarge-v1": {},
    # the blocks to choose from in one order, and the offsets between things (docs/results.md,
    # "The blocks in one order": 44.5 % against state_mlp's 15.0 % on Stacking II)
    "MVStackSmall-v1": dict(encoder="state_mlp_rel_sorted"),
    # the same encoder with a cheaper learner, the settings it was measured with on Insertion
    # (7-19 % of 100 at five training seeds, 12.2 % pooled, against 1 and 8 % for state_mlp with them
    # and 3 % for state_mlp with the learner above); acting to a millimetre (CEM 64 x 5, std floor
    # 0.005: the seat leaves 4.5 mm a side): five seeds as one ensemble 46.0 % of 200 against 22.0 %
    # acting 64 x 2 with the default 5 mm floor (docs/results.md, "Acting to a millimetre")
    "MVInsertion-v1": dict(
        encoder="state_mlp_rel_sorted",
        num_envs=1,
        head_hidden=128,
        cem=CEMConfig(num_samples=16, iterations=2),
        act_cem_iterations=5,
        act_cem_min_std=0.005,
    ),
}
"""Each task's state settings beside :data:`STATE_SETTINGS`."""

STATE_COMMAND = (
    "mv-collect --task {task} --out DIR --episodes 1000 --state; "
    "mv-train --task {task} --encoder {encoder} --demo-dir DIR --offline-updates 5000 --total-env-steps 2 "
    "--num-envs {num_envs} --eval-interval 100000 --eval-episodes 2 --learner.n-step 3 --embed-dim 256 "
    "--learner.lr 1e-4 --head-merge concat --learner.cql-weight 1.0{extra}"
)
STATE_COMMAND_EXTRA = {
    "MVInsertion-v1": " --head-hidden 128 --cem.num-samples 16 --cem.iterations 2 --act-cem-iterations 5 "
    "--act-cem-min-std 0.005"
}
"""The flags of :data:`STATE_TASK_SETTINGS` that :data:`STATE_COMMAND` does not name."""


def state_command(task: str) -> str:
    """The command line whose settings the state recipe of ``task`` is."""
    settings = {**STATE_SETTINGS, **STATE_TASK_SETTINGS[task]}
    return STATE_COMMAND.format(
        task=task,
        encoder=settings["encoder"],
        num_envs=settings["num_envs"],
        extra=STATE_COMMAND_EXTRA.get(task, ""),
    )


IMAGE_SETTINGS: dict[str, Any] = dict(
    encoder="mv_dropout",
    readout_head="view_mlp",
    dropout_all_views=0.5,
    tower="deep_spatial_softmax",
    state_readout=True,
    freeze_encoder=True,
    pretrain_updates=16_000,
    pretrain_keypoints=1.0,
    offline_updates=5000,
    total_env_steps=2,
    num_envs=2,
    eval_episodes=20,
    offline_eval_interval=2500,
    embed_dim=256,
    head_merge="concat",
    layer_norm=True,
    action_features="canonical",
    demo_fraction=0.5,
    learner=LearnerConfig(n_step=3, lr=1e-4, mc_bound=True, cql_weight=1.0, precision="bfloat16"),
    cem=CEMConfig(num_samples=32, num_elites=4, iterations=3),
    replay_episodes=1000,
    checkpoint_interval=1000,
    cache_estimates=True,
    act_cem_samples=64,
)
"""The image recipe of mv-recipe (its run q0): 300 image demonstrations and the same episodes
as state labels; mv_dropout's deep spatial-softmax towers pretrained with keypoints to a per-view
MLP state read-out, frozen, then the offline phase on the cached estimates."""

IMAGE_COMMAND = (
    "mv-collect --task {task} --out DIR --episodes 300 --no-depth; "
    "mv-collect --task {task} --out DIR2 --episodes 300 --state; "
    "mv-train --task {task} --encoder mv_dropout --readout-head view_mlp --dropout-all-views 0.5 "
    "--tower deep_spatial_softmax --demo-dir DIR --state-readout --freeze-encoder --offline-updates 5000 "
    "--total-env-steps 2 --num-envs 2 --eval-episodes 20 --offline-eval-interval 2500 --learner.n-step 3 "
    "--embed-dim 256 --learner.lr 1e-4 --head-merge concat --layer-norm --action-features canonical "
    "--demo-fraction 0.5 --learner.mc-bound --learner.cql-weight 1.0 --cem.num-samples 32 "
    "--cem.num-elites 4 --cem.iterations 3 --learner.precision bfloat16 --replay-episodes 1000 "
    "--checkpoint-interval 1000 --cache-estimates --pretrain-state-dir DIR2 --pretrain-updates 16000 "
    "--pretrain-keypoints 1.0 (mv-recipe's run q0)"
)

TINY_SETTINGS: dict[str, Any] = dict(
    num_envs=2,
    embed_dim=16,
    channels=8,
    synthetic_demos=20,
    eval_episodes=4,
    torch_threads=1,
    learner=LearnerConfig(batch_size=16),
    learning_starts=32,
    cem=CEMConfig(num_samples=16, num_elites=4),
    total_env_steps=200,
)
"""The tests' tiny synthetic run (tests/test_agent_train_cli.py's flags): small networks, a few
hundred steps, seconds on one core; a smoke test of the whole loop, it learns little."""

TASK_NAMES = {
    "MVStackLarge-v1": ("stack-large", "Stacking I"),
    "MVStackSmall-v1": ("stack-small", "Stacking II"),
    "MVInsertion-v1": ("insertion", "Insertion"),
}
"""The simulated tasks with recipes: their recipe-name prefix and the paper's name."""

STATE_SOURCES = {
    "MVStackLarge-v1": "results/stack_large__state_mlp__offline_cql1",
    "MVStackSmall-v1": "results/stack_small__state_mlp_rel_sorted__offline",
    "MVInsertion-v1": "results/insertion__state_mlp_rel_sorted__recipe_q0",
}
IMAGE_SOURCES = {
    "MVStackLarge-v1": "results/stack_large__mv_dropout__recipe300_q0",
    "MVStackSmall-v1": "results/stack_small__mv_dropout__recipe300_q0",
    "MVInsertion-v1": "results/insertion__mv_dropout__recipe300_q0",
}


def _task_recipes() -> list[Recipe]:
    out = []
    for task, (prefix, paper) in TASK_NAMES.items():
        state = {"task": task, **STATE_SETTINGS, **STATE_TASK_SETTINGS[task]}
        out.append(
            Recipe(
                f"{prefix}-state",
                f"{paper} ({task}) from privileged object positions ({state['encoder']}, a diagnosis "
                "of the RL recipe): the offline phase on 1,000 state demonstrations",
                state,
                (state_demos(task),),
                state_command(task),
                STATE_SOURCES[task],
            )
        )
        out.append(
            Recipe(
                f"{prefix}-image",
                f"{paper} ({task}) from the three cameras' images (mv_dropout): pretrained to a frozen "
                "state read-out, then the offline phase (mv-recipe's run q0)",
                {"task": task, **IMAGE_SETTINGS},
                (IMAGE_DEMOS, STATE_LABELS),
                IMAGE_COMMAND.format(task=task),
                IMAGE_SOURCES[task],
            )
        )
    return out


RECIPES: dict[str, Recipe] = {
    r.name: r
    for r in [
        Recipe(
            "synthetic-test",
            f"{SYNTHETIC_TASK}, the synthetic check task: mv-train's defaults, which are tuned for it",
            {"task": SYNTHETIC_TASK},
            replaces=f"mv-train --task {SYNTHETIC_TASK}",
        ),
        Recipe(
            "synthetic-tiny",
            f"{SYNTHETIC_TASK} with the tests' tiny networks and budget: a smoke test of the loop in seconds",
            {"task": SYNTHETIC_TASK, **TINY_SETTINGS},
            replaces="mv-train with the TINY flags of tests/test_agent_train_cli.py and --total-env-steps 200",
        ),
        *_task_recipes(),
    ]
}
"""Every recipe by name (the order of ``mv-train --list-recipes``)."""


def get(name: str) -> Recipe:
    """The recipe ``name``; ``UsageError`` naming the valid ones otherwise."""
    try:
        return RECIPES[name]
    except KeyError:
        raise UsageError(f"unknown recipe {name!r}; valid recipes are {', '.join(RECIPES)}") from None


def build(name: str, **overrides: Any) -> TrainConfig:
    """The TrainConfig of recipe ``name`` with ``overrides`` applied (:meth:`Recipe.config`)."""
    return get(name).config(**overrides)


def for_task(task: str) -> list[Recipe]:
    """The recipes made for ``task``."""
    return [r for r in RECIPES.values() if r.settings.get("task") == task]


def listing() -> str:
    """``mv-train --list-recipes``: one line per recipe, its name, description and needed flags."""
    width = max(map(len, RECIPES))
    lines = []
    for r in RECIPES.values():
        needs = f" [needs {', '.join(n.flag for n in r.needs)}]" if r.needs else ""
        lines.append(f"{r.name:<{width}}  {r.description}{needs}")
    return "\n".join(lines)


def hint(task: str, encoder: str) -> str | None:
    """The warning of a run of ``task`` without a recipe: which recipes exist for it (the one for
    ``encoder``'s kind of input first); None for the synthetic task, which the defaults are tuned for."""
    from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS
    from mv_maniskill.tasks import ALL_TASKS

    if task == SYNTHETIC_TASK or task not in ALL_TASKS:
        return None  # an unknown task is refused with its own error
    default = "the settings not given as flags are mv-train's defaults, tuned for " + SYNTHETIC_TASK
    found = for_task(task)
    if not found:
        return f"no --recipe given: {default}; no recipe exists for {task} (mv-train --list-recipes)"
    state = encoder in PRIVILEGED_ENCODERS  # the recipes for what the encoder reads come first
    found.sort(key=lambda r: (r.settings.get("encoder") in PRIVILEGED_ENCODERS) != state)
    names = " or ".join(f"--recipe {r.name}" for r in found)
    return f"no --recipe given: {default}; for {task} use {names} (mv-train --list-recipes)"
