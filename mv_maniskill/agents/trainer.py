"""Training in the library: the run folder, the configuration and the loop (collect, update,
evaluate, checkpoint) behind ``mv-train``.

    from mv_maniskill.agents.trainer import TrainConfig, Trainer
    trainer = Trainer(TrainConfig(task="MVStackLarge-v1", encoder="mv_dropout", demo_dir=Path("demos")))
    try:
        last = trainer.run()
    finally:
        trainer.close()

A run folder holds ``config.json``, ``checkpoint.pt`` (written atomically), ``metrics.csv`` (long
format: ``env_step,update,key,value`` with keys grouped ``losses/``, ``q/``, ``eval/``, ``collect/``,
``time/``), ``learning_curve.png`` and ``episodes/`` (every collected episode, in the
:mod:`mv_maniskill.data` format; the replay is rebuilt from them on resume). Resuming restores the
learner, replay, RNGs and counters; episodes in progress at the checkpoint are dropped (the envs are
reset). Bad settings raise :class:`mv_maniskill.cli.common.UsageError` (a ``ValueError``) with a
one-line message.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from mv_maniskill import interface
from mv_maniskill.agents import build_qnetwork
from mv_maniskill.agents.cem import CEMConfig, CEMSampler
from mv_maniskill.agents.collect import Collector, ExplorationConfig, QPolicy, evaluate
from mv_maniskill.agents.curriculum import CurriculumConfig, ReverseCurriculum
from mv_maniskill.agents.encoders import (
    ENCODERS,
    PRIVILEGED_ENCODERS,
    READOUT_HEADS,
    SINGLE_VIEW_ENCODERS,
    encoder_class,
)
from mv_maniskill.agents.learner import Learner, LearnerConfig, set_deterministic
from mv_maniskill.agents.networks import ACTION_FEATURES, CHANNELS, EMBED_DIM, MERGES, TOWERS
from mv_maniskill.agents.replay import EpisodeReplay
from mv_maniskill.agents.run import (
    RunFolder,
    config_dict,
    config_mismatch,
    dataclass_from_dict,
    load_run,
    read_config_json,
)
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import LOCK_FILE, EpisodeDir, FolderLock
from mv_maniskill.envs import BACKENDS
from mv_maniskill.synthetic import ENV_ID as SYNTHETIC_TASK
from mv_maniskill.tasks import DEFAULT_RESOLUTION, check_task, is_simulated


@dataclass
class TrainConfig:
    """Train a QT-Opt agent (Akinola et al.) from images and the gripper bit."""

    task: str = SYNTHETIC_TASK
    """Task id: MVSynthetic-v0 (built-in synthetic env) or a task of mv_maniskill.envs."""
    encoder: str = "mv_dropout"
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
    embed_dim: int = EMBED_DIM
    """Width of the tower embeddings and of the Q-network's dense layers (the head's unless head_hidden)."""
    head_hidden: int | None = None
    """Width of the Q-head's dense layers; None: embed_dim. The head scores every CEM sample of the
    learner's maximisers, so its width sets most of a state agent's update cost (a 256-wide layer
    costs four times a 128-wide one)."""
    channels: int = CHANNELS
    """Channels of every conv layer of a tower."""
    tower: str = "strided"
    """Per-view conv tower: strided (stride-2 convs to a 4x4 map, flattened) or spatial_softmax
    (stride-2 convs to a quarter of the resolution, keypoint maps, their expected image coordinates)."""
    layer_norm: bool = True
    """LayerNorm in the Q-network's dense layers (RLPD)."""
    head_merge: str = "add"
    """How the Q-head joins state and action: add (the paper's f + g + h(a)) or concat ([f + g, a])."""
    action_features: str = "canonical"
    """What the Q-head reads of an action: canonical (what it does: the gripper state it leaves, the
    displacement zeroed on terminate, so equivalent actions share one value) or raw (the six numbers)."""
    step_penalty: float = interface.DEFAULT_STEP_PENALTY
    """Reward paid every step, by the env and in the replay (demonstration rewards are recomputed with it)."""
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
    state_readout: bool = False
    """The Q-network reads the images through the pretraining head's state estimate (the image
    encoder, a linear read-out to the D numbers of the state, then state_mlp's MLP), so Q-learning
    sees the positions the towers were trained to show. Needs pretrain_updates; images only at run time."""
    dropout_all_views: float | None = None
    """mv_dropout only: the share of training samples (pretraining and unfrozen Q-learning) that keep
    all views, the smaller non-empty subsets sharing the rest uniformly; unset: the paper's uniform
    draw over all 2^V - 1 subsets (1/7 keep all three views)."""
    readout_head: str = "linear"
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

    def validate(self) -> None:
        """Raise ``UsageError`` naming the first bad setting."""
        try:
            cls = encoder_class(self.encoder)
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
        if self.readout_head not in READOUT_HEADS:
            raise UsageError(
                f"unknown readout head {self.readout_head!r}; valid heads are {', '.join(READOUT_HEADS)}"
            )
        if self.state_readout and self.q_per_view != (self.readout_head == "per_view"):
            raise UsageError(
                "mv_qagg keeps one Q-network per view: its state read-out is --readout-head per_view, "
                f"which is its alone (got --encoder {self.encoder} --readout-head {self.readout_head})"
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
        if self.dropout_all_views is not None:
            if self.encoder != "mv_dropout":
                raise UsageError(f"dropout_all_views is a setting of mv_dropout, not of {self.encoder}")
            if not 0.0 <= self.dropout_all_views <= 1.0:
                raise UsageError(
                    f"dropout_all_views is a probability in [0, 1], got {self.dropout_all_views}"
                )
        if self.tower not in TOWERS:
            raise UsageError(f"unknown tower {self.tower!r}; valid towers are {', '.join(TOWERS)}")
        if self.head_merge not in MERGES:
            raise UsageError(f"unknown head merge {self.head_merge!r}; valid merges are {', '.join(MERGES)}")
        if self.action_features not in ACTION_FEATURES:
            raise UsageError(
                f"unknown action features {self.action_features!r}; valid are {', '.join(ACTION_FEATURES)}"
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
        for name in ("learning_starts", "embed_dim", "channels"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.head_hidden is not None and self.head_hidden < 1:
            raise UsageError(f"head_hidden must be at least 1 (or unset: embed_dim), got {self.head_hidden}")
        for name in ("offline_updates", "offline_eval_interval", "seed", "torch_threads", "synthetic_demos"):
            if getattr(self, name) < 0:
                raise UsageError(f"{name} must be at least 0, got {getattr(self, name)}")
        # updates_per_step may be fractional (int(updates_per_step * env_steps) updates in all)
        if not (math.isfinite(self.updates_per_step) and self.updates_per_step > 0):
            raise UsageError(
                f"updates_per_step must be a finite number above 0 (fractions allowed), got {self.updates_per_step}"
            )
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
        return build_qnetwork(
            self.encoder,
            len(self.views),
            self.resolution,
            self.embed_dim,
            self.channels,
            self.layer_norm,
            state_dim,
            self.head_merge,
            self.action_features,
            self.tower,
            self.state_readout,
            self.readout_head,
            self.dropout_all_views,
            head_hidden=self.head_hidden,
        ).to(self.device)

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The config ``to_dict`` wrote (``config.json``, a checkpoint's ``config``), field for field;
        settings a run predates take :data:`LEGACY_SETTINGS`, else their default."""
        return dataclass_from_dict(cls, d, LEGACY_SETTINGS)


LEGACY_SETTINGS: dict[str, Any] = {
    "act_cem_samples": None,  # runs from before it act with their cem
    "layer_norm": False,  # runs from before LayerNorm existed have none
    "action_features": "raw",  # runs from before canonical features
}
"""What runs written before a setting existed did, where that is not the setting's default now."""


# -- environments ----------------------------------------------------------------------------------
def make_envs(cfg: TrainConfig, num_envs: int, **env_kwargs: Any):
    """The vector env of ``cfg.task`` rendering only the agent's views, at its resolution and obs mode
    (``env_kwargs``: further task settings, e.g. ``camera_noise`` and ``bin_noise`` for a drift test)."""
    from mv_maniskill.envs import make_vec_env

    try:
        return make_vec_env(
            cfg.task,
            num_envs,
            backend=cfg.backend,
            obs_mode=cfg.obs_mode,
            resolution=cfg.resolution,
            cameras=cfg.views,
            step_penalty=cfg.step_penalty,
            **env_kwargs,
        )
    except (ValueError, KeyError) as e:
        raise UsageError(f"cannot make task {cfg.task!r}: {e}") from None
    except Exception as e:
        if type(e).__module__.startswith("gymnasium"):
            raise UsageError(f"cannot make task {cfg.task!r}: {e}") from None
        raise


def max_episode_steps(envs) -> int:
    """The envs' time limit, for the replay's memory estimate (100 when unknown)."""
    for get in (lambda: envs.get_attr("max_episode_steps")[0], lambda: envs.spec.max_episode_steps):
        try:
            v = get()
            if isinstance(v, int | np.integer) and v > 0:
                return int(v)
        except Exception:
            pass
    return 100


# -- training --------------------------------------------------------------------------------------
class Trainer:
    """The training loop of one run folder: collect, update, evaluate, checkpoint."""

    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        if cfg.collectors == "ray":  # before any env or demonstration is made
            from mv_maniskill.agents.distributed import (
                RayUnavailable,
                check_address,
                import_ray,
                local_ray_kwargs,
            )

            try:
                import_ray()
                if cfg.ray_address is not None:
                    check_address(cfg.ray_address)
                else:
                    local_ray_kwargs(cfg.num_collectors)  # refuses a local Ray without authentication
            except RayUnavailable as e:
                raise UsageError(str(e)) from None
        self.created = False  # whether this start made the run folder (removed if it fails)
        if cfg.resume is not None:
            self.folder = RunFolder(cfg.resume)
            if not self.folder.has_checkpoint():
                raise UsageError(
                    f"no checkpoint at {self.folder.checkpoint_path}; pass a run folder written by mv-train"
                )
            self.lock = FolderLock(self.folder.root)  # before anything of the folder is read
            try:
                try:
                    ckpt = self.folder.load_checkpoint()
                except ValueError as e:
                    raise UsageError(f"resume: {e}") from None
                missing = [k for k in ("replay", "learner", "episodes_written", "env_steps") if k not in ckpt]
                if missing or not all(k in ckpt["learner"] for k in ("target1", "optimizer", "updates")):
                    raise UsageError(
                        f"resume: {self.folder.checkpoint_path} holds the weights only (an exported run); "
                        "it can be evaluated, or trained from with --pretrained-from, not resumed"
                    )
                defaults = TrainConfig(task=cfg.task, encoder=cfg.encoder).to_dict()
                self.folder.check_resumable(cfg.to_dict(), ckpt["config"], defaults)
            except BaseException:
                self.lock.release()
                raise
        else:
            name = cfg.run_name or f"{cfg.task}__{cfg.encoder}__{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
            self.folder = RunFolder(Path(cfg.output_dir) / name)
            self.check_new_folder()  # before the lock, which adds its file to the folder
            self.created = not self.folder.root.exists()
            self.lock = FolderLock(self.folder.root)
            ckpt = None
        try:
            if ckpt is None:
                self.check_new_folder()  # again, as its one writer
            self._start(ckpt)
        except BaseException:
            self.close(discard=True)
            raise

    def check_new_folder(self) -> None:
        """``UsageError`` unless the new run's folder is missing, empty, or this run's own start that
        was killed before its first checkpoint (its config.json that of this run): no other folder
        is written to."""
        root, cfg = self.folder.root, self.cfg
        if not root.exists() or not any(p.name != LOCK_FILE for p in root.iterdir()):
            return
        if self.folder.has_checkpoint():
            raise UsageError(f"{root} already holds a run; resume it with --resume {root}")
        try:
            saved = read_config_json(self.folder.config_path)
            defaults = TrainConfig(task=cfg.task, encoder=cfg.encoder).to_dict()
            diff = config_mismatch(saved, cfg.to_dict(), defaults)
            why = f"its config.json differs: {'; '.join(diff)}" if diff else ""
        except (FileNotFoundError, ValueError) as e:
            why = str(e)
        if why:
            raise UsageError(
                f"{root} exists and is not this run's folder ({why}); pass another --run-name or --output-dir"
            )

    def _start(self, ckpt: dict[str, Any] | None) -> None:
        """Everything of ``__init__`` after the run folder is locked (undone by it if this fails)."""
        cfg = self.cfg
        set_deterministic(cfg.seed, cfg.deterministic)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        if cfg.curriculum.reverse:  # the collector resets each env itself, in a fresh scene as mv-collect
            # records (a reused scene carries contact state over, and the replayed prefix would drift)
            from mv_maniskill.envs import FRESH_SCENE

            self.envs = make_envs(
                cfg, cfg.num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **FRESH_SCENE
            )
        else:
            self.envs = make_envs(cfg, cfg.num_envs)
        self.view_idx = list(range(len(cfg.views)))  # the envs render only cfg.views, in that order
        self.folder.create()
        self.folder.write_config(cfg)
        state_dim = self.state_dim()
        self._source: torch.nn.Module | None = None  # the Q-network of pretrained_from, loaded once
        self.qnet = cfg.build_qnetwork(self.readout_dim() if cfg.state_readout else state_dim)
        self.cem = CEMSampler(cfg.cem)
        self.act_cem = cfg.act_cem()
        self.learner = Learner(self.qnet, cfg.learner, self.cem, seed=cfg.seed)
        self.policy_generator = torch.Generator().manual_seed(cfg.seed + 1)
        meta = {
            "task": cfg.task,
            "cameras": list(cfg.views),
            "resolution": cfg.resolution,
            "obs_mode": cfg.obs_mode,
        }
        self.episodes = EpisodeDir(self.folder.episodes_path, meta)
        self.replay = EpisodeReplay(
            cfg.replay_episodes,
            (state_dim,) if state_dim else (len(cfg.views), cfg.resolution, cfg.resolution),
            max_episode_steps(self.envs),
            cfg.uses_depth,
            seed=cfg.seed,
            gamma=cfg.learner.gamma,
            n_step=cfg.learner.n_step,
            step_penalty=cfg.step_penalty,
            demo_fraction=cfg.demo_fraction,
            bootstrap_truncation=cfg.learner.bootstrap_truncation,
        )
        self.load_demos()
        if cfg.offline_updates > 0 and len(self.replay) < cfg.learning_starts:
            raise UsageError(
                f"offline_updates needs at least learning_starts={cfg.learning_starts} demonstration transitions, "
                f"the replay holds {len(self.replay)}; pass --demo-dir"
            )
        self.log = self.folder.metrics(cfg.tensorboard)
        self.env_steps = 0
        self.episodes_written = 0
        self.wall_before = 0.0
        self.started: float | None = None
        self.collector_state: dict[str, Any] | None = None
        self.pretrained = False
        self.pretrain_state: dict[str, Any] | None = None  # a pretraining under way, from its checkpoint
        self.curriculum: ReverseCurriculum | None = None
        if cfg.curriculum.reverse:
            try:
                self.curriculum = ReverseCurriculum.from_folder(cfg.demo_dir, cfg.curriculum, cfg.seed + 3)
            except ValueError as e:
                raise UsageError(f"curriculum.reverse: {e}") from None
        if ckpt is not None:
            self.restore(ckpt)
        else:
            self.discard_after(0, -1, -1)
        if cfg.collectors == "ray":
            from mv_maniskill.agents.distributed import RayCollectors, RayUnavailable

            try:
                self.collector = RayCollectors(
                    cfg,
                    self.qnet,
                    state_dim,
                    cfg.num_collectors,
                    seed=self.collect_seed(),
                    policy_seed=cfg.seed + 1,
                    weights_every=cfg.weights_every,
                    address=cfg.ray_address,
                    num_cpus=None if cfg.ray_address else cfg.num_collectors,
                )
            except RayUnavailable as e:
                raise UsageError(str(e)) from None
        else:
            self.collector = Collector(
                self.envs,
                QPolicy(self.qnet, self.act_cem, self.policy_generator),
                self.view_idx,
                cfg.uses_depth,
                cfg.exploration,
                seed=self.collect_seed(),
                starts=self.curriculum,
            )
        if self.collector_state is not None:
            try:
                self.collector.load_state_dict(self.collector_state)
            except ValueError as e:
                raise UsageError(f"resume: {e}") from None
        self.base_steps = self.env_steps
        self.recent_success: list[float] = []

    @property
    def run_dir(self) -> Path:
        """The run folder's path (``self.folder.root``)."""
        return self.folder.root

    def state_dim(self) -> int | None:
        """Size of the flat state observation for ``state_mlp``; None for image encoders."""
        if self.cfg.encoder not in PRIVILEGED_ENCODERS:
            return None
        return int(self.envs.single_observation_space.shape[0])

    def readout_dim(self) -> int:
        """Size of the state a state read-out estimates: that of the pretraining labels."""
        if self.cfg.pretrained_from is not None:
            return self.pretrained_source().encoder.readout.out_features
        try:
            labels = EpisodeDir(self.cfg.pretrain_state_dir)
            first = labels.indices()[0]
            return int(labels.read(first, ("state",))["state"].shape[1])
        except (FileNotFoundError, IndexError, KeyError, ValueError) as e:
            raise UsageError(f"pretrain_state_dir: no state episode to size the read-out ({e})") from None

    def pretrained_source(self):
        """The Q-network of the run ``pretrained_from`` names, checked against this run's encoder."""
        if self._source is None:
            cfg, path = self.cfg, Path(self.cfg.pretrained_from)
            try:
                src, qnet, raw, _ = load_run(path)
            except (FileNotFoundError, ValueError) as e:
                raise UsageError(f"pretrained_from: {e}") from None
            if not raw.get("pretrain_updates", 0) and not raw.get("pretrained_from"):
                raise UsageError(f"pretrained_from: {path} was not pretrained (its pretrain_updates is 0)")
            fields = (
                "encoder",
                "tower",
                "views",
                "resolution",
                "embed_dim",
                "channels",
                "state_readout",
                "readout_head",
            )
            diff = [
                f"{k} ({getattr(src, k)!r} there, {getattr(cfg, k)!r} here)"
                for k in fields
                if getattr(src, k) != getattr(cfg, k)
            ]
            if diff:
                raise UsageError(f"pretrained_from: {path} has another encoder: {'; '.join(diff)}")
            self._source = qnet
        return self._source

    def load_pretrained(self) -> None:
        """Start from the encoder (and read-out) of the run ``pretrained_from`` names."""
        t0 = time.time()
        src = self.pretrained_source().encoder
        parts = src.pretrained_parts() if hasattr(src, "pretrained_parts") else [src]
        for mine, theirs in zip(self.pretrained_parts(), parts, strict=True):
            mine.load_state_dict(theirs.state_dict())
        self.learner.sync_targets()
        if self.cfg.freeze_encoder:
            self.freeze()
        self.pretrained = True
        self.log.log(self.env_steps, self.learner.updates, {"time/pretrain_s": time.time() - t0})
        self.checkpoint()

    def freeze(self) -> None:
        """Fix the pretrained parts for Q-learning, and with cache_estimates replace the replay's
        images by the frozen read-out's estimates."""
        self.learner.freeze(self.pretrained_parts())
        if self.cfg.cache_estimates:
            t0 = time.time()
            self.replay.cache_estimates(self.learner.estimate_frames)
            self.log.log(self.env_steps, self.learner.updates, {"time/cache_estimates_s": time.time() - t0})

    def pretrained_parts(self) -> list[torch.nn.Module]:
        """What pretraining trains and ``freeze_encoder`` keeps fixed."""
        enc = self.qnet.encoder
        return enc.pretrained_parts() if hasattr(enc, "pretrained_parts") else [enc]

    def load_demos(self) -> None:
        cfg = self.cfg
        if cfg.demo_dir is not None:
            try:
                demos = EpisodeDir(cfg.demo_dir)
                self.replay.add_demos(demos, cfg.views)
            except (FileNotFoundError, ValueError) as e:
                raise UsageError(f"demo_dir: {e}") from None
        elif cfg.task == SYNTHETIC_TASK and cfg.synthetic_demos > 0:
            from mv_maniskill.synthetic import record_demos

            demos = record_demos(
                self.folder.demos_path, cfg.synthetic_demos, cfg.seed, cfg.resolution, cfg.obs_mode
            )
            self.replay.add_demos(demos, cfg.views)

    def discard_after(self, episodes_written: int, env_steps: int, updates: int | None = None) -> None:
        """Remove what a killed run wrote after its last checkpoint (or with no checkpoint at all)."""
        self.folder.discard_after(self.episodes, self.log, episodes_written, env_steps, updates)

    def restore(self, ckpt: dict[str, Any]) -> None:
        self.env_steps = int(ckpt["env_steps"])
        self.episodes_written = int(ckpt["episodes_written"])
        self.wall_before = float(ckpt.get("wall_s", 0.0))
        self.discard_after(self.episodes_written, self.env_steps, int(ckpt["learner"]["updates"]))
        self.replay.restore_online(self.episodes, self.episodes_written, self.cfg.views)
        self.replay.load_state_dict(ckpt["replay"])
        self.learner.load_state_dict(ckpt["learner"])
        self.pretrained = bool(ckpt.get("pretrained", False))
        self.pretrain_state = None if self.pretrained else ckpt.get("pretrain")
        if self.pretrained and self.cfg.freeze_encoder:
            self.freeze()
        if self.curriculum is not None and ckpt.get("curriculum") is not None:
            self.curriculum.load_state_dict(ckpt["curriculum"])
        if "collector" in ckpt:
            self.collector_state = ckpt["collector"]
        else:  # checkpoints from before Collector.state_dict
            self.collector_state = {"rng": ckpt["collect_rng"], "policy_generator": ckpt["policy_generator"]}

    def checkpoint(self) -> None:
        learner = self.learner.state_dict()
        if self.pretrain_state is not None:
            # mid-pretraining the target networks are unused (synced to the pretrained weights when it
            # ends): saved as the Q-network's own tensors, so the file holds one copy of the weights
            learner["target1"] = learner["target2"] = learner["q"]
        state = {
            "config": self.cfg.to_dict(),
            "env_steps": self.env_steps,
            "episodes_written": self.episodes_written,
            "wall_s": self.wall_before + (time.time() - self.started if self.started else 0.0),
            "learner": learner,
            "replay": self.replay.state_dict(),
            "collector": self.collector.state_dict(),
            "pretrained": self.pretrained,
            "pretrain": self.pretrain_state,
            "curriculum": None if self.curriculum is None else self.curriculum.state_dict(),
        }
        self.folder.save_checkpoint(state)
        # one readable line per checkpoint (above a progress bar, if one is drawn): where a run can resume
        tqdm.write(
            f"[mv-train] checkpoint: {self.env_steps} env steps, {self.learner.updates} updates "
            f"-> {self.folder.checkpoint_path}",
            file=sys.stderr,
        )

    def collect_seed(self) -> int:
        """Reset seed of the collection envs, new after every episode written (start, resume, and the
        restart after each evaluation)."""
        return self.cfg.seed + 7919 * (self.episodes_written + 1)

    def evaluate(self) -> dict[str, float]:
        """Greedy episodes on the collection envs, with no second set of workers held for the run
        (an image env worker holds about 0.55 GB; starting two took 30 s on the 2-core machine under
        load, every evaluation). The collection episodes in flight are dropped, and the collector
        starts fresh ones (``collect/dropped_transitions``; env steps count them)."""
        policy = QPolicy(self.qnet, self.act_cem, torch.Generator().manual_seed(self.cfg.seed + 2))
        t = time.time()
        out = evaluate(
            self.envs,
            policy,
            self.view_idx,
            self.cfg.eval_episodes,
            self.cfg.uses_depth,
            seed=interface.TRAIN_EVAL_SEED + self.cfg.seed,
        )
        out["collect/dropped_transitions"] = float(self.collector.restart(self.collect_seed()))
        out["time/eval_s"] = time.time() - t
        return out

    def close(self, discard: bool = False) -> None:
        """Close the envs, collectors and logs and release the run folder; with ``discard``, remove a
        folder this start made that holds no checkpoint yet (a start that failed or was stopped
        leaves nothing, and the same command starts it again). ``self.discarded`` says whether it did."""
        if hasattr(self, "log"):
            self.log.close()
        if hasattr(self, "collector") and hasattr(self.collector, "close"):
            self.collector.close()
        if hasattr(self, "envs"):
            self.envs.close()
        self.discarded = discard and self.created and not self.folder.has_checkpoint()
        if self.discarded:
            shutil.rmtree(self.folder.root, ignore_errors=True)
        self.lock.release()

    def pretrain(self) -> None:
        """State-supervised pretraining of the encoder on the demonstrations (see TrainConfig)."""
        from mv_maniskill.agents.pretrain import paired_keypoints, paired_states, pretrain_encoder

        cfg = self.cfg
        resume = self.pretrain_state
        # a resumed pretraining counts the seconds it had taken before its checkpoint
        t0 = time.time() - (resume["seconds"] if resume is not None else 0.0)
        try:
            images = EpisodeDir(cfg.demo_dir)
            states = paired_states(images, EpisodeDir(cfg.pretrain_state_dir))
            # the replay holds only the run's views, in the run's order: so do the labels
            keypoints = paired_keypoints(images, states, cfg.views) if cfg.pretrain_keypoints > 0 else None
        except (FileNotFoundError, ValueError) as e:
            raise UsageError(f"pretrain_state_dir: {e}") from None
        readout = cfg.state_readout

        def report(result, seconds: float | None = None) -> None:
            metrics = {
                "pretrain/steps": float(result.steps),
                "pretrain/heldout_rmse_m": result.heldout_rmse,
                "pretrain/train_rmse_m": result.train_rmse,
                "pretrain/heldout_median_m": result.heldout_median,
            }
            if result.heldout_keypoint_px is not None:
                metrics["pretrain/heldout_keypoint_px"] = result.heldout_keypoint_px
            if seconds is not None:
                metrics["time/pretrain_s"] = seconds
            self.log.log(self.env_steps, self.learner.updates, metrics)

        def checkpoint(result, state: dict[str, Any]) -> None:
            self.pretrain_state = {**state, "seconds": time.time() - t0}
            self.checkpoint()
            report(result)

        if resume is not None:
            tqdm.write(f"[mv-train] pretraining resumes at step {resume['steps']}", file=sys.stderr)
        try:
            result = pretrain_encoder(
                self.qnet.encoder.image_encoder if readout else self.qnet.encoder,
                [ep["rgb"] for ep in self.replay.demos],
                states,
                cfg.pretrain_updates,
                depth=[ep["depth"] for ep in self.replay.demos] if cfg.uses_depth else None,
                augment_pad=cfg.learner.augment_pad,
                precision=self.learner.precision,
                seed=cfg.seed,
                progress=cfg.progress,
                keypoints=keypoints,
                keypoint_weight=cfg.pretrain_keypoints,
                head=self.qnet.encoder.readout if readout else None,
                report_every=cfg.pretrain_report_interval,
                on_report=checkpoint,
                resume=resume,
            )
        except ValueError as e:  # demonstrations, or a saved pretraining, that do not fit this run
            raise UsageError(f"pretraining: {e}") from None
        self.pretrain_state = None
        self.learner.sync_targets()
        if cfg.freeze_encoder:
            self.freeze()
        self.pretrained = True
        report(result, time.time() - t0)
        self.checkpoint()

    def offline_phase(self) -> None:
        """Updates on the demonstrations alone (resumable: it runs up to ``offline_updates`` in total)."""
        from tqdm import tqdm

        cfg = self.cfg
        t0 = time.time()
        metrics: dict[str, float] = {}
        every = cfg.offline_eval_interval
        for _ in tqdm(
            range(cfg.offline_updates - self.learner.updates),
            desc="offline updates",
            disable=not cfg.progress,
        ):
            metrics = self.learner.update(self.replay.sample(cfg.learner.batch_size))
            if every and self.learner.updates % every == 0 and self.learner.updates < cfg.offline_updates:
                ev = self.evaluate()
                row = {**metrics, **{k.replace("eval/", "offline/"): v for k, v in ev.items()}}
                row["time/offline_s"] = time.time() - t0
                self.log.log(self.env_steps, self.learner.updates, row)
                self.folder.plot(self.log)
                self.checkpoint()
        metrics["time/offline_s"] = time.time() - t0
        # what the demonstrations alone taught: the curve's first point, at env step 0
        metrics.update(self.evaluate())
        metrics["time/total_s"] = self.wall_before + time.time() - self.started
        self.log.log(self.env_steps, self.learner.updates, metrics)
        self.checkpoint()

    def run(self) -> dict[str, float]:
        """Train until ``total_env_steps``; returns the last evaluation's metrics."""
        from tqdm import tqdm

        cfg = self.cfg
        start, t_up = time.time(), 0.0
        self.started = start
        next_eval = (self.env_steps // cfg.eval_interval + 1) * cfg.eval_interval
        next_ckpt = (self.env_steps // cfg.checkpoint_interval + 1) * cfg.checkpoint_interval
        last: dict[str, float] = {}
        bar = tqdm(
            total=cfg.total_env_steps, initial=self.env_steps, disable=not cfg.progress, dynamic_ncols=True
        )
        if cfg.pretrained_from is not None and not self.pretrained:
            self.load_pretrained()
        elif cfg.pretrain_updates > 0 and not self.pretrained:
            self.pretrain()
        if self.learner.updates < cfg.offline_updates:
            self.offline_phase()
        while self.env_steps < cfg.total_env_steps:
            for _, ep in self.collector.step():
                self.replay.add(ep)
                self.episodes.write(self.episodes_written, ep)
                self.episodes_written += 1
                self.recent_success = (self.recent_success + [float(ep["success"])])[-100:]
            new = self.base_steps + self.collector.transitions - self.env_steps
            self.env_steps += new
            bar.update(new)
            t0 = time.time()
            metrics: dict[str, float] = {}
            while len(
                self.replay
            ) >= cfg.learning_starts and self.learner.updates < cfg.offline_updates + int(
                cfg.updates_per_step * self.env_steps
            ):
                metrics = self.learner.update(self.replay.sample(cfg.learner.batch_size))
            t_up += time.time() - t0
            if self.env_steps >= next_eval or self.env_steps >= cfg.total_env_steps:
                next_eval += cfg.eval_interval
                elapsed = time.time() - start
                last = self.evaluate()
                row = dict(metrics)
                row.update(last)
                if self.recent_success:
                    row["collect/success"] = float(np.mean(self.recent_success))
                row["q/collect_mean"] = float(np.mean(self.collector.last_q))
                if self.curriculum is not None:
                    row.update(self.curriculum.stats())
                    row["collect/replayed_steps"] = float(self.collector.replayed)
                row["time/env_steps_per_s"] = (self.env_steps - self.base_steps) / max(elapsed, 1e-9)
                row["time/update_s"] = t_up
                row["time/elapsed_s"] = elapsed
                row["time/total_s"] = self.wall_before + elapsed
                self.log.log(self.env_steps, self.learner.updates, row)
                self.folder.plot(self.log)
                bar.set_postfix(success=f"{last['eval/success']:.2f}", updates=self.learner.updates)
            if self.env_steps >= next_ckpt or self.env_steps >= cfg.total_env_steps:
                next_ckpt += cfg.checkpoint_interval
                self.checkpoint()
        bar.close()
        return last
