"""A training run's settings: :class:`TrainConfig`, and its round trip through ``config.json``.

    cfg = TrainConfig(task="MVStackLarge-v1", encoder="mv_dropout", demo_dir=Path("demos"))
    cfg.validate()                       # one-line UsageError naming the first bad setting
    same = TrainConfig.from_dict(cfg.to_dict())

The settings are grouped by who reads them: the Q-network's are a :class:`ModelConfig`
(:attr:`TrainConfig.model`), the optimiser's a :class:`LearnerConfig`, acting's a
:class:`CEMConfig` and :class:`ExplorationConfig`, where episodes start a :class:`CurriculumConfig`;
each checks its own settings, and :meth:`TrainConfig.validate` the settings that concern several
of them. ``config.json`` files written by older versions load with :meth:`TrainConfig.from_dict`
(:func:`upgrade_config_dict` moves settings that have since moved).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from mv_maniskill import interface
from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.collect import ExplorationConfig
from mv_maniskill.agents.curriculum import CurriculumConfig
from mv_maniskill.agents.encoders import ENCODERS, PRIVILEGED_ENCODERS, SINGLE_VIEW_ENCODERS, encoder_class
from mv_maniskill.agents.learner import LearnerConfig
from mv_maniskill.agents.model import ModelConfig, build_qnetwork
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir
from mv_maniskill.envs import BACKENDS
from mv_maniskill.synthetic import ENV_ID as SYNTHETIC_TASK
from mv_maniskill.tasks import DEFAULT_RESOLUTION, check_task, is_simulated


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
        return tuple(value)
    return value


def dataclass_from_dict(cls: type, d: dict[str, Any], legacy: dict[str, Any] | None = None):
    """An instance of the dataclass ``cls`` from ``d`` (the inverse of ``json.loads(json.dumps(asdict(obj),
    default=str))``). A field ``d`` lacks (added after it was written) takes its value in ``legacy``
    (the behaviour a run had before the field existed), else the default; keys of fields that no
    longer exist are ignored."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {k: _from_json(hints[k], v) for k, v in d.items() if k in names}
    kwargs.update({k: v for k, v in (legacy or {}).items() if k in names and k not in d})
    return cls(**kwargs)


def config_dict(cfg) -> dict[str, Any]:
    """A dataclass config as JSON-able dict (paths as strings, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


@dataclass
class TrainConfig:
    """Train a QT-Opt agent (Akinola et al.) from images and the gripper bit."""

    task: str = SYNTHETIC_TASK
    """Task id: MVSynthetic-v0 (built-in synthetic env) or a task of mv_maniskill.envs."""
    encoder: str = ModelConfig.encoder
    """Encoder name: sv_shoulder, sv_rgbd, mv_towers, mv_siamese, mv_dropout or mv_qagg; state_mlp reads
    privileged object positions instead of images (a diagnosis of the RL recipe, never a paper result)."""
    views: tuple[str, ...] | None = None
    """Camera names the agent sees; default shoulder for sv_* encoders, all cameras otherwise."""
    resolution: int | None = None
    """Image height and width; default 16 for MVSynthetic-v0, 64 otherwise."""
    num_envs: int = 4
    """Parallel environments for collection (with collectors=ray: of each collector, and of the
    learner's own envs, which then only evaluate)."""
    collectors: Literal["local", "ray"] = "local"
    """Who collects: local (one vector env in this process) or ray (num_collectors Ray actors, each
    with its own vector env and a copy of the Q-network; pip install -e '.[ray]')."""
    num_collectors: int = 2
    """Ray collector actors (collectors=ray)."""
    ray_address: str | None = None
    """host:port of a running Ray cluster to join (collectors=ray); unset: a local Ray with
    num_collectors CPUs."""
    weights_every: int = 10
    """Finished episodes between two pushes of the learner's weights to the Ray collectors."""
    backend: str = "cpu"
    """Simulation backend passed to mv_maniskill.envs.make_vec_env: cpu or gpu."""
    device: str = "cpu"
    """Torch device of the networks."""
    torch_threads: int = 1
    """Torch CPU threads (0: torch's default). One is fastest for these small networks on a shared CPU:
    on the 2-core test machine the default of 2 threads was 20 to 50 times slower under load."""
    embed_dim: int = ModelConfig.embed_dim
    """Width of the tower embeddings and of the Q-network's dense layers (the head's unless head_hidden)."""
    head_hidden: int | None = ModelConfig.head_hidden
    """Width of the Q-head's dense layers; None: embed_dim. The head scores every CEM sample of the
    learner's maximisers, so its width sets most of a state agent's update cost (a 256-wide layer
    costs four times a 128-wide one)."""
    channels: int = ModelConfig.channels
    """Channels of every conv layer of a tower."""
    tower: str = ModelConfig.tower
    """Per-view conv tower: strided (stride-2 convs to a 4x4 map, flattened) or spatial_softmax
    (stride-2 convs to a quarter of the resolution, keypoint maps, their expected image coordinates)."""
    layer_norm: bool = ModelConfig.layer_norm
    """LayerNorm in the Q-network's dense layers (RLPD)."""
    head_merge: str = ModelConfig.head_merge
    """How the Q-head joins state and action: add (the paper's f + g + h(a)) or concat ([f + g, a])."""
    action_features: str = ModelConfig.action_features
    """What the Q-head reads of an action: canonical (what it does: the gripper state it leaves, the
    displacement zeroed on terminate, so equivalent actions share one value) or raw (the six numbers)."""
    step_penalty: float = interface.DEFAULT_STEP_PENALTY
    """Reward paid every step, by the env and in the replay (demonstration rewards are recomputed with it)."""
    gamma: float = interface.DEFAULT_GAMMA
    """Discount factor of the returns the replay computes for every stored step (the n-step rewards,
    their bootstrap discounts and the Monte-Carlo bound the learner's targets read)."""
    demo_fraction: float | None = 0.5
    """Share of every batch drawn from the demonstrations once online episodes exist (RLPD); None: uniform."""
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
    pretrain_state_dir: Path | None = None
    """State-mode episode folder holding the same episodes as demo_dir (recorded with one seed): the
    labels of pretrain_updates. Privileged labels at training time only (a deviation from the paper,
    see mv_maniskill.agents.pretrain); the agent still acts on images and the gripper bit."""
    pretrain_updates: int = 0
    """Supervised steps (batch 64, Adam 1e-3) training the image encoder to regress the state of the
    demonstration frames from their images before the offline phase; 0: none (the paper)."""
    pretrain_report_interval: int = 2000
    """Pretraining steps between its held-out errors in metrics.csv and a checkpoint, from which a
    killed pretraining resumes (``--resume``) at that step, as an uninterrupted one would go on."""
    pretrained_from: Path | None = None
    """Run folder of an earlier run with pretrain_updates whose encoder (and state read-out) this run
    starts from instead of pretraining again (one pretraining, several Q-learning runs): its encoder,
    tower, views, resolution, embed_dim, channels and state_readout must be this run's. The weights
    are those of its checkpoint (the pretrained ones where that run froze its encoder)."""
    freeze_encoder: bool = False
    """Keep the pretrained encoder fixed during Q-learning (only the Q-head learns; with
    state_readout, the read-out's MLP and the Q-head)."""
    cache_estimates: bool = False
    """With freeze_encoder and state_readout: compute the frozen read-out's state estimate of every
    stored frame once (demonstrations after pretraining, online episodes as they arrive) and learn
    from those instead of running the towers twice per update. The Q-phase then sees unshifted
    images (random shifts still augment the pretraining); acting always reads the images."""
    pretrain_keypoints: float = 0.0
    """Weight of per-view 2-D keypoint labels in pretraining: each view's tower also learns where
    the state's positions lie in its own image (cameras recomputed from the episode seeds); 0: none."""
    state_readout: bool = ModelConfig.state_readout
    """The Q-network reads the images through the pretraining head's state estimate (the image
    encoder, a linear read-out to the D numbers of the state, then state_mlp's MLP), so Q-learning
    sees the positions the towers were trained to show. Needs pretrain_updates; images only at run time."""
    dropout_all_views: float | None = ModelConfig.dropout_all_views
    """mv_dropout only: the share of training samples (pretraining and unfrozen Q-learning) that keep
    all views, the smaller non-empty subsets sharing the rest uniformly; unset: the paper's uniform
    draw over all 2^V - 1 subsets (1/7 keep all three views)."""
    readout_head: str = ModelConfig.readout_head
    """The state read-out of state_readout: linear (a linear map of the views' mean embedding) or
    view_mlp (an MLP on every view's own embedding and the view mask, a non-linear triangulation),
    or per_view (mv_qagg's and only its: each view's own MLP estimates the state from that view alone,
    for that view's own Q-network)."""
    synthetic_demos: int = 300
    """Scripted demonstrations recorded for MVSynthetic-v0 when no demo_dir is given."""
    replay_episodes: int = 1_000
    """Most recent online episodes kept in the replay (demonstrations are kept in addition)."""
    eval_interval: int = 2_000
    """Environment transitions between evaluations."""
    eval_episodes: int = 20
    """Greedy episodes per evaluation."""
    checkpoint_interval: int = 2_000
    """Environment transitions between checkpoints."""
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
    solved 7 acting with 64 samples x 2 iterations and 0.05, 11 with 64 x 5 and 0.005."""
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

    def __post_init__(self) -> None:
        if self.views is None:
            self.views = ("shoulder",) if self.encoder in SINGLE_VIEW_ENCODERS else interface.CAMERAS
        self.views = tuple(self.views)
        if self.resolution is None:
            self.resolution = DEFAULT_RESOLUTION.get(self.task, 64)

    @property
    def obs_mode(self) -> str:
        if self.encoder in PRIVILEGED_ENCODERS:
            return "state"
        return "rgb+depth" if self.uses_depth else "rgb"

    @property
    def pretrains(self) -> bool:
        """Whether the encoder starts pretrained (here, or in the run ``pretrained_from`` names)."""
        return self.pretrain_updates > 0 or self.pretrained_from is not None

    @property
    def uses_depth(self) -> bool:
        return self.encoder in ENCODERS and ENCODERS[self.encoder].uses_depth

    @property
    def q_per_view(self) -> bool:
        """The encoder keeps one Q-network per view (``mv_qagg``)."""
        return self.encoder in ENCODERS and ENCODERS[self.encoder].q_per_view

    @property
    def model(self) -> ModelConfig:
        """The Q-network these settings describe (checked as it is made: ``UsageError``)."""
        return ModelConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(ModelConfig)})

    def validate(self) -> None:
        """Raise ``UsageError`` naming the first bad setting: those of the Q-network as
        :class:`ModelConfig` checks them, then the run's own and those that concern several parts."""
        cls = encoder_class(self.model.encoder)  # ModelConfig checks its settings as it is made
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
        if self.demo_dir is not None:
            self.check_episodes("demo_dir", self.demo_dir)
        if self.curriculum.reverse:
            if self.demo_dir is None:
                raise UsageError("curriculum.reverse starts episodes inside demonstrations: pass --demo-dir")
            if self.collectors != "local" or self.backend != "cpu":
                raise UsageError(
                    "curriculum.reverse replays demonstrations in this process's CPU envs: "
                    f"needs --collectors local and --backend cpu, got {self.collectors}, {self.backend}"
                )
        if self.pretrain_updates < 0:
            raise UsageError(f"pretrain_updates must be at least 0, got {self.pretrain_updates}")
        if self.pretrain_report_interval < 1:
            raise UsageError(
                f"pretrain_report_interval must be at least 1 step, got {self.pretrain_report_interval}"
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
        if self.pretrained_from is not None:
            if self.pretrain_updates > 0:
                raise UsageError(
                    "pretrain_updates and pretrained_from both give the encoder; pass one of them"
                )
            if not (Path(self.pretrained_from) / "checkpoint.pt").exists():
                raise UsageError(
                    f"pretrained_from: {self.pretrained_from} holds no checkpoint.pt; pass a run folder of mv-train"
                )
        if self.pretrain_keypoints < 0:
            raise UsageError(f"pretrain_keypoints must be at least 0, got {self.pretrain_keypoints}")
        if self.pretrain_keypoints > 0 and self.pretrain_updates == 0:
            raise UsageError("pretrain_keypoints weighs labels of pretraining; set pretrain_updates too")
        if self.state_readout and not self.pretrains:
            raise UsageError(
                "state_readout reads a pretrained estimate; set pretrain_updates (or pretrained_from) too"
            )
        if self.cache_estimates and not (self.freeze_encoder and self.state_readout):
            raise UsageError(
                "cache_estimates caches a frozen state read-out; set freeze_encoder and state_readout"
            )
        if self.freeze_encoder and not self.pretrains:
            raise UsageError(
                "freeze_encoder keeps a pretrained encoder fixed; set pretrain_updates (or pretrained_from) too"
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
        if self.collectors not in ("local", "ray"):
            raise UsageError(f"unknown collectors {self.collectors!r}; valid are local, ray")
        for name in (
            "num_collectors",
            "weights_every",
            "num_envs",
            "total_env_steps",
            "eval_interval",
            "eval_episodes",
            "checkpoint_interval",
            "replay_episodes",
        ):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.learning_starts < 1:
            raise UsageError(f"learning_starts must be at least 1, got {self.learning_starts}")
        for name in ("offline_updates", "offline_eval_interval", "seed", "torch_threads", "synthetic_demos"):
            if getattr(self, name) < 0:
                raise UsageError(f"{name} must be at least 0, got {getattr(self, name)}")
        # updates_per_step may be fractional (int(updates_per_step * env_steps) updates in all)
        if not (math.isfinite(self.updates_per_step) and self.updates_per_step > 0):
            raise UsageError(
                f"updates_per_step must be a finite number above 0 (fractions allowed), got {self.updates_per_step}"
            )
        if not 0 < self.gamma <= 1:  # written so that NaN fails
            raise UsageError(f"gamma must be in (0, 1], got {self.gamma}")
        if not (math.isfinite(self.step_penalty) and 0 <= self.step_penalty < 1):
            raise UsageError(
                f"step_penalty must be in [0, 1) (reward paid per step), got {self.step_penalty}"
            )
        if self.demo_fraction is not None and not 0.0 <= self.demo_fraction <= 1.0:
            raise UsageError(f"demo_fraction is a share of the batch in [0, 1], got {self.demo_fraction}")
        if not math.isfinite(self.pretrain_keypoints):
            raise UsageError(f"pretrain_keypoints must be a finite weight, got {self.pretrain_keypoints}")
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
        return build_qnetwork(self.model, len(self.views), self.resolution, state_dim).to(self.device)

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config ``to_dict`` wrote (``config.json``, a checkpoint's ``config``), field for field;
        settings a run predates take :data:`LEGACY_SETTINGS`, else their default, and settings that have
        moved since it was written are read where they were (:func:`upgrade_config_dict`)."""
        return dataclass_from_dict(cls, upgrade_config_dict(d), LEGACY_SETTINGS)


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
