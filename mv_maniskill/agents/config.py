"""A training run's settings: :class:`TrainConfig`, and its round trip through ``config.json``.

    cfg = TrainConfig(task="MVStackLarge-v1", encoder="mv_dropout", demo_dir=Path("demos"))
    cfg.validate()                       # one-line UsageError naming the first bad setting
    same = TrainConfig.from_dict(cfg.to_dict())

The settings are grouped in sub-configs, each defined next to what reads it and checking its own
settings (its ``validate``): the Q-network's :class:`~mv_maniskill.agents.model.ModelConfig`
(``cfg.model``), the replay's :class:`~mv_maniskill.agents.replay.ReplayConfig` (``cfg.replay``,
the discount factor with it), the encoder's start :class:`~mv_maniskill.agents.pretrain.PretrainConfig`
(``cfg.pretraining``), the collectors' :class:`~mv_maniskill.agents.distributed.CollectionConfig`
(``cfg.collection``), the phases' :class:`ScheduleConfig` (``cfg.schedule``), and the learner's,
CEM's, exploration's and curriculum's configs. :meth:`TrainConfig.validate` runs their checks and
adds those that concern several of them or the run itself (the task, views, demonstrations).

The first five are named as TrainConfig's own settings (:data:`FLAT_GROUPS`): the flags, the keys
of ``config.json``, ``TrainConfig(embed_dim=16)`` and ``cfg.embed_dim`` are those of the flat
configuration the runs under results/ were written with. ``config.json`` files written by older
versions load with :meth:`TrainConfig.from_dict` (:func:`upgrade_config_dict` moves settings that
have since moved).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypeVar

import tyro

from mv_maniskill import interface
from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.collect import ExplorationConfig
from mv_maniskill.agents.curriculum import CurriculumConfig
from mv_maniskill.agents.distributed import CollectionConfig
from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS, SINGLE_VIEW_ENCODERS, encoder_class
from mv_maniskill.agents.learner import LearnerConfig
from mv_maniskill.agents.model import ModelConfig, build_qnetwork
from mv_maniskill.agents.pretrain import PretrainConfig
from mv_maniskill.agents.replay import ReplayConfig
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir
from mv_maniskill.envs import BACKENDS
from mv_maniskill.synthetic import ENV_ID as SYNTHETIC_TASK
from mv_maniskill.tasks import DEFAULT_RESOLUTION, block_half, check_task, is_simulated


# -- config round trip -----------------------------------------------------------------------------
def _from_json(tp: Any, value: Any) -> Any:
    """``value`` (as ``json.loads`` gave it) as the annotated type ``tp``: nested dataclasses, paths,
    tuples and optionals rebuilt; anything else as it is."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _from_json(args[0], value) if len(args) == 1 else value
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, value)
    if tp is Path:
        return Path(value)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]: each element as X (paths)
            return tuple(_from_json(args[0], v) for v in value)
        return tuple(value)
    return value


def dataclass_from_dict(cls: type, d: dict[str, Any]):
    """An instance of the dataclass ``cls`` from ``d`` (the inverse of ``json.loads(json.dumps(asdict(obj),
    default=str))``). A field ``d`` lacks (added after it was written) takes its default; keys of
    fields that no longer exist are ignored."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {k: _from_json(hints[k], v) for k, v in d.items() if k in names}
    return cls(**kwargs)


def config_dict(cfg) -> dict[str, Any]:
    """A dataclass config as JSON-able dict (paths as strings, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


@dataclass
class ScheduleConfig:
    """How long each phase of a run lasts (:mod:`mv_maniskill.agents.phases`), and when it
    evaluates and checkpoints."""

    total_env_steps: int = 20_000
    """Environment transitions to collect in total (may be raised on resume)."""
    updates_per_step: float = 1.0
    """Gradient updates per collected transition."""
    learning_starts: int = 256
    """Transitions in the replay (demonstrations included) before updates start."""
    offline_updates: int = 0
    """Gradient updates on the demonstration replay alone before the first online step (QT-Opt's
    offline phase); online updates then continue at updates_per_step on top of these."""
    offline_eval_interval: int = 0
    """Updates between greedy evaluations (and checkpoints) during the offline phase, logged as
    ``offline/success``, ``offline/length`` and ``offline/terminated`` against updates; 0: evaluate
    and checkpoint only at its end."""
    eval_interval: int = 2_000
    """Environment transitions between evaluations."""
    eval_episodes: int = 20
    """Greedy episodes per evaluation."""
    checkpoint_interval: int = 2_000
    """Environment transitions between checkpoints."""

    def validate(self) -> None:
        """``UsageError`` naming the first bad setting and what is valid."""
        for name in (
            "total_env_steps",
            "eval_interval",
            "eval_episodes",
            "checkpoint_interval",
            "learning_starts",
        ):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("offline_updates", "offline_eval_interval"):
            if getattr(self, name) < 0:
                raise UsageError(f"{name} must be at least 0, got {getattr(self, name)}")
        # updates_per_step may be fractional (int(updates_per_step * env_steps) updates in all)
        if not (math.isfinite(self.updates_per_step) and self.updates_per_step > 0):
            raise UsageError(
                f"updates_per_step must be a finite number above 0 (fractions allowed), got {self.updates_per_step}"
            )


T = TypeVar("T")
Flat = Annotated[T, tyro.conf.OmitArgPrefixes]
"""A sub-config whose settings are TrainConfig's by their own names (see :data:`FLAT_GROUPS`)."""


@dataclass(init=False)
class TrainConfig:
    """Train a QT-Opt agent (Akinola et al.) from images and the gripper bit."""

    task: str = SYNTHETIC_TASK
    """Task id: MVSynthetic-v0 (built-in synthetic env) or a task of mv_maniskill.envs."""
    views: tuple[str, ...] | None = None
    """Camera names the agent sees; default shoulder for sv_* encoders, all cameras otherwise."""
    resolution: int | None = None
    """Image height and width; default 16 for MVSynthetic-v0, 64 otherwise."""
    model: Flat[ModelConfig] = field(default_factory=ModelConfig)
    """The Q-network (:class:`mv_maniskill.agents.model.ModelConfig`)."""
    collection: Flat[CollectionConfig] = field(default_factory=CollectionConfig)
    """Who collects, in how many envs (:class:`mv_maniskill.agents.distributed.CollectionConfig`)."""
    backend: str = "cpu"
    """Simulation backend passed to mv_maniskill.envs.make_vec_env: cpu or gpu."""
    device: str = "cpu"
    """Torch device of the networks."""
    torch_threads: int = 1
    """Torch CPU threads (0: torch's default). One is fastest for these small networks on a shared CPU:
    on the 2-core test machine the default of 2 threads was 20 to 50 times slower under load."""
    step_penalty: float = interface.DEFAULT_STEP_PENALTY
    """Reward paid every step, by the env and in the replay (demonstration rewards are recomputed with it)."""
    replay: Flat[ReplayConfig] = field(default_factory=ReplayConfig)
    """What the replay keeps, samples and discounts (:class:`mv_maniskill.agents.replay.ReplayConfig`)."""
    schedule: Flat[ScheduleConfig] = field(default_factory=ScheduleConfig)
    """How long each phase runs, and when it evaluates and checkpoints (:class:`ScheduleConfig`)."""
    seed: int = 0
    """Seed of everything (envs, networks, replay sampling, CEM, exploration)."""
    deterministic: bool = False
    """Ask torch for deterministic kernels (slower)."""
    output_dir: Path = Path("runs")
    """Folder that receives the run folder."""
    run_name: str | None = None
    """Run folder name; default {task}__{encoder}__{seed}__{time}."""
    resume: Path | None = None
    """Run folder to resume from its last checkpoint (the other flags must match its config)."""
    demo_dir: Path | None = None
    """Episode folder (mv_maniskill.data format) seeding the replay; for MVSynthetic-v0 scripted demos are recorded when omitted."""
    more_demo_dirs: tuple[Path, ...] = ()
    """Further episode folders loaded into the demonstration replay beside demo_dir, with the same
    checks: e.g. a trained agent's greedy episodes (``mv-collect --policy agent``)."""
    pretraining: Flat[PretrainConfig] = field(default_factory=PretrainConfig)
    """Where the encoder starts (:class:`mv_maniskill.agents.pretrain.PretrainConfig`)."""
    synthetic_demos: int = 300
    """Scripted demonstrations recorded for MVSynthetic-v0 when no demo_dir is given."""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """Optimisation settings."""
    cem: CEMConfig = field(default_factory=CEMConfig)
    """CEM action selection settings (the TD target's maximiser, and acting's unless act_cem_samples)."""
    act_cem_samples: int | None = 64
    """CEM samples when acting (collection, evaluation and mv-eval's default); None: cem.num_samples.
    With CQL's gap term on the state diagnosis, acting with 64 while the targets use 32 gave 89/100
    against 79/100; 64 in the targets too gave 32/100 (a max over more samples biases targets up)."""
    act_cem_iterations: int | None = None
    """CEM iterations when acting; None: cem.iterations."""
    act_cem_min_std: float | None = None
    """Floor on the acting CEM's standard deviation (action units; 0.01 = 1 mm); None: cem.min_std.
    The action CEM returns is one of its samples, so this floor, with enough iterations to reach it,
    bounds how precisely it acts: Insertion's seat leaves 4.5 mm a side, and the default 0.05 is 5 mm.
    From 9 steps before the end of 20 successful Insertion demonstrations, a reverse-curriculum agent
    solved 7 acting with 64 samples x 2 iterations and 0.05, 11 with 64 x 5 and 0.005; from the real
    start, five state seeds as one ensemble 22.0 % of 200 and 46.0 % (the recipe insertion-state's
    acting; docs/results.md, "Acting to a millimetre")."""
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """Exploration while collecting."""
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    """Where online episodes start: the real initial state, or (``--curriculum.reverse``) late in the
    successful demonstrations of demo_dir, moving back as the agent succeeds (RFCL's reverse
    curriculum; :mod:`mv_maniskill.agents.curriculum`). Evaluation always starts at the real state."""
    progress: bool = True
    """Show a progress bar."""
    tensorboard: bool = True
    """Also write the metrics as TensorBoard event files to RUN/tensorboard (``tensorboard --logdir runs``)."""
    recipe: str | None = None
    """The preset of mv_maniskill.recipes these settings started from (mv-train --recipe NAME;
    mv-train --list-recipes lists them), kept in config.json so a run says where it came from; None:
    none. A label, not a setting: a run resumes under any recipe (or none) whose settings match."""

    def __init__(self, **settings: Any) -> None:
        """Settings by name: a sub-config of :data:`FLAT_GROUPS` whole (``model=ModelConfig(...)``)
        and any of its settings by its own name (``embed_dim=16``, applied to a copy of it); the
        others as fields. ``TypeError`` for a name that is no setting."""
        flat: dict[str, dict[str, Any]] = {}
        for name in [k for k in settings if k in GROUP_OF]:
            flat.setdefault(GROUP_OF[name], {})[name] = settings.pop(name)
        for f in dataclasses.fields(self):
            if f.name in settings:
                value = settings.pop(f.name)
            elif f.default_factory is not dataclasses.MISSING:
                value = f.default_factory()
            else:
                value = f.default
            if f.name in FLAT_GROUPS:  # its own copy: the flat setters write into it
                value = dataclasses.replace(value, **flat.get(f.name, {}))
            setattr(self, f.name, value)
        if settings:
            raise TypeError(f"TrainConfig has no setting {', '.join(map(repr, settings))}")
        self.__post_init__()

    def __post_init__(self) -> None:
        if self.views is None:
            self.views = ("shoulder",) if self.model.encoder in SINGLE_VIEW_ENCODERS else interface.CAMERAS
        self.views = tuple(self.views)
        if self.resolution is None:
            self.resolution = DEFAULT_RESOLUTION.get(self.task, 64)

    @property
    def obs_mode(self) -> str:
        if self.model.encoder in PRIVILEGED_ENCODERS:
            return "state"
        return "rgb+depth" if self.uses_depth else "rgb"

    @property
    def pretrains(self) -> bool:
        """Whether the encoder starts pretrained (here, or in the run ``pretrained_from`` names)."""
        return self.pretraining.pretrains

    @property
    def uses_depth(self) -> bool:
        return self.model.uses_depth

    @property
    def q_per_view(self) -> bool:
        """The encoder keeps one Q-network per view (``mv_qagg``)."""
        return self.model.q_per_view

    def validate(self) -> None:
        """Raise ``UsageError`` naming the first bad setting: each sub-config's own (its
        ``validate``), then this run's, and those that concern several sub-configs."""
        for group in (self.model, self.collection, self.replay, self.schedule, self.pretraining):
            group.validate()
        cls = encoder_class(self.encoder)
        try:
            interface.camera_indices(list(self.views))
        except ValueError as e:
            raise UsageError(str(e)) from None
        if not cls.min_views <= len(self.views) <= cls.max_views:
            raise UsageError(
                f"encoder {self.encoder} takes {cls.max_views} view(s), got {len(self.views)}: {', '.join(self.views)}"
            )
        try:
            check_task(self.task, simulated=False)
        except ValueError as e:
            raise UsageError(str(e)) from None
        if self.encoder in PRIVILEGED_ENCODERS and not is_simulated(self.task):
            raise UsageError(
                f"{self.encoder} needs a simulated task with a state observation, not {self.task}"
            )
        if self.critics > 1 and self.pretrains:
            raise UsageError(
                f"--critics {self.critics} trains an ensemble of whole Q-networks from scratch; pretraining "
                "is one network's encoder (train seeds and ensemble them with mv-eval --ensemble instead)"
            )
        if self.demo_dir is not None:
            self.check_episodes("demo_dir", self.demo_dir)
        if self.more_demo_dirs and self.demo_dir is None:
            raise UsageError("more_demo_dirs adds to the demonstrations of demo_dir: pass --demo-dir too")
        for path in self.more_demo_dirs:
            self.check_episodes("more_demo_dirs", path)
        if self.curriculum.reverse:
            if self.demo_dir is None:
                raise UsageError("curriculum.reverse starts episodes inside demonstrations: pass --demo-dir")
            if self.collectors != "local" or self.backend != "cpu":
                raise UsageError(
                    "curriculum.reverse replays demonstrations in this process's CPU envs: "
                    f"needs --collectors local and --backend cpu, got {self.collectors}, {self.backend}"
                )
        if self.pretrain_updates > 0:
            if self.encoder in PRIVILEGED_ENCODERS or not is_simulated(self.task):
                raise UsageError(
                    "pretrain_updates trains an image encoder on a simulated task's state labels"
                )
            if self.demo_dir is None or self.pretrain_state_dir is None:
                raise UsageError(
                    "pretrain_updates needs --demo-dir (images) and --pretrain-state-dir (the same episodes "
                    "recorded with mv-collect --state and the same --seed)"
                )
            self.check_episodes("pretrain_state_dir", self.pretrain_state_dir, obs_mode="state")
        if self.state_readout and not self.pretrains:
            raise UsageError(
                "state_readout reads a pretrained estimate; set pretrain_updates (or pretrained_from) too"
            )
        if self.cache_estimates and not (self.freeze_encoder and self.state_readout):
            raise UsageError(
                "cache_estimates caches a frozen state read-out; set freeze_encoder and state_readout"
            )
        if self.act_cem_samples is not None and self.act_cem_samples < self.cem.num_elites:
            raise UsageError(
                f"act_cem_samples must be at least cem.num_elites={self.cem.num_elites}, got {self.act_cem_samples}"
            )
        if self.act_cem_iterations is not None and not self.act_cem_iterations >= 1:
            raise UsageError(
                f"act_cem_iterations must be at least 1 (or unset), got {self.act_cem_iterations}"
            )
        if self.act_cem_min_std is not None and not 0 < self.act_cem_min_std <= 1:
            raise UsageError(
                f"act_cem_min_std must be in (0, 1] action units (or unset), got {self.act_cem_min_std}"
            )
        if self.backend not in BACKENDS:
            raise UsageError(f"unknown backend {self.backend!r}; valid backends are {', '.join(BACKENDS)}")
        for name in ("seed", "torch_threads", "synthetic_demos"):
            if getattr(self, name) < 0:
                raise UsageError(f"{name} must be at least 0, got {getattr(self, name)}")
        if not (math.isfinite(self.step_penalty) and 0 <= self.step_penalty < 1):
            raise UsageError(
                f"step_penalty must be in [0, 1) (reward paid per step), got {self.step_penalty}"
            )
        if not 8 <= self.resolution <= 1024:
            raise UsageError(f"resolution must be from 8 to 1024 pixels, got {self.resolution}")

    def check_episodes(self, name: str, path: Path, obs_mode: str | None = None) -> None:
        """``UsageError`` unless the episode folder ``path`` (the setting ``name``) holds episodes of
        this run's task, cameras, resolution and observations (``obs_mode``: those it must hold,
        default what the run reads): the difference named in one line."""
        try:
            folder = EpisodeDir(path)
        except (FileNotFoundError, ValueError) as e:
            raise UsageError(f"{name}: {e}; make one with mv-collect") from None
        meta = folder.meta
        where = f"{name}: {path}"
        if meta.get("task") != self.task:
            raise UsageError(
                f"{where} holds episodes of {meta.get('task')!r}; this run's task is {self.task}"
            )
        if not len(folder):
            raise UsageError(f"{where} holds no episode; fill it with mv-collect")
        mode = meta.get("obs_mode")
        if obs_mode is not None:  # labels: that mode exactly
            if mode != obs_mode:
                raise UsageError(
                    f"{where} holds {mode!r} episodes, {obs_mode!r} ones are needed (mv-collect --state)"
                )
            return
        if self.obs_mode == "state" or mode == "state":
            if mode != self.obs_mode:
                raise UsageError(
                    f"{where} holds {mode!r} episodes; encoder {self.encoder} reads {self.obs_mode!r} ones"
                )
            return
        if self.uses_depth and mode != "rgb+depth":
            raise UsageError(
                f"{where} holds {mode!r} episodes; {self.encoder} reads depth, so its "
                "demonstrations need it too (mv-collect without --no-depth)"
            )
        cameras = meta.get("cameras", list(interface.CAMERAS))
        missing = [v for v in self.views if v not in cameras]
        if missing:
            raise UsageError(
                f"{where} holds the cameras {', '.join(cameras)}, not this run's view(s) {', '.join(missing)}"
            )
        if meta.get("resolution", self.resolution) != self.resolution:
            raise UsageError(
                f"{where} holds {meta['resolution']} px images; this run's resolution is {self.resolution}"
            )

    def act_cem(self) -> CEMSampler:
        """The maximiser the agent acts with: ``cem`` with ``act_cem_samples``, ``act_cem_iterations``
        and ``act_cem_min_std`` where they are set."""
        act = {
            "num_samples": self.act_cem_samples,
            "iterations": self.act_cem_iterations,
            "min_std": self.act_cem_min_std,
        }
        return CEMSampler(dataclasses.replace(self.cem, **{k: v for k, v in act.items() if v is not None}))

    def build_qnetwork(self, state_dim: int | None = None):
        """The Q-network this configuration describes (``state_dim`` for ``state_mlp`` and for
        ``state_readout``), on ``device``."""
        half = block_half(self.task)
        return build_qnetwork(self.model, len(self.views), self.resolution, state_dim, half).to(self.device)

    def to_dict(self) -> dict[str, Any]:
        """Every setting as JSON-able data, as ``config.json`` holds it: the settings of
        :data:`FLAT_GROUPS` by their own names (``embed_dim``, not ``model.embed_dim``, as the
        flags), the other sub-configs nested (``learner.lr``)."""
        nested = config_dict(self)
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in FLAT_GROUPS:
                out.update(nested[f.name])
            else:
                out[f.name] = nested[f.name]
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config ``to_dict`` wrote (``config.json``, a checkpoint's ``config``), field for field;
        settings a run predates take :data:`LEGACY_SETTINGS`, else their default, and settings that have
        moved since it was written are read where they were (:func:`upgrade_config_dict`)."""
        d = upgrade_config_dict(d)
        d.update({k: v for k, v in LEGACY_SETTINGS.items() if k not in d})
        nested = {k: v for k, v in d.items() if k not in GROUP_OF}
        for name, group in GROUP_OF.items():
            if name in d:
                nested.setdefault(group, {})[name] = d[name]
        return dataclass_from_dict(cls, nested)


FLAT_GROUPS: dict[str, type] = {
    "model": ModelConfig,
    "collection": CollectionConfig,
    "replay": ReplayConfig,
    "schedule": ScheduleConfig,
    "pretraining": PretrainConfig,
}
"""TrainConfig's sub-configs whose settings are named as if they were its own: ``--embed-dim`` (not
``--model.embed-dim``), ``embed_dim`` in config.json, ``TrainConfig(embed_dim=16)`` and
``cfg.embed_dim`` (the same as ``cfg.model.embed_dim``). Each is defined, with its checks, next to
what reads it. LearnerConfig, CEMConfig, ExplorationConfig and CurriculumConfig keep their prefix."""

GROUP_OF: dict[str, str] = {f.name: g for g, c in FLAT_GROUPS.items() for f in dataclasses.fields(c)}
"""The sub-config of :data:`FLAT_GROUPS` each of their settings is in, by the setting's name."""

_clash = set(GROUP_OF) & {f.name for f in dataclasses.fields(TrainConfig)}
assert len(GROUP_OF) == sum(len(dataclasses.fields(c)) for c in FLAT_GROUPS.values()) and not _clash, _clash


def _setting(group: str, name: str) -> property:
    """``cfg.<name>``, read and written in ``cfg.<group>``."""
    return property(
        lambda self: getattr(getattr(self, group), name),
        lambda self, value: setattr(getattr(self, group), name, value),
        doc=f"``{group}.{name}``",
    )


for _name, _group in GROUP_OF.items():
    setattr(TrainConfig, _name, _setting(_group, _name))


LEGACY_SETTINGS: dict[str, Any] = {
    "act_cem_samples": None,  # runs from before it act with their cem
    "layer_norm": False,  # runs from before LayerNorm existed have none
    "action_features": "raw",  # runs from before canonical features
}
"""What runs written before a setting existed did, where that is not the setting's default now."""


MOVED_SETTINGS: dict[str, str] = {
    "learner.gamma": "gamma",  # the replay computes the discounted returns, not the learner
}
"""Settings that have moved, by dotted name: where a ``config.json`` written before the move holds
them, and where they are now."""


def upgrade_config_dict(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` (a ``config.json`` or a checkpoint's config) with the settings of
    :data:`MOVED_SETTINGS` where they are now; ``d`` itself is left as it is. What resuming compares
    and :meth:`TrainConfig.from_dict` reads, so runs written before a move resume and load."""
    out = json.loads(json.dumps(d))
    for old, new in MOVED_SETTINGS.items():
        *old_path, old_key = old.split(".")
        parent = out
        for k in old_path:
            parent = parent.get(k) if isinstance(parent, dict) else None
        if not isinstance(parent, dict) or old_key not in parent:
            continue
        value = parent.pop(old_key)
        *new_path, new_key = new.split(".")
        target = out
        for k in new_path:
            target = target.setdefault(k, {})
        target.setdefault(new_key, value)
    return out
