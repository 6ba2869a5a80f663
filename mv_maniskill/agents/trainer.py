"""Training in the library: the loop (collect, update, evaluate, checkpoint) behind ``mv-train``,
on the settings of :class:`mv_maniskill.agents.config.TrainConfig` in the run folder of
:class:`mv_maniskill.agents.run.RunFolder`.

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

import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from mv_maniskill import interface
from mv_maniskill.agents import phases
from mv_maniskill.agents.cem import CEMSampler
from mv_maniskill.agents.collect import Collector, QPolicy, evaluate
from mv_maniskill.agents.config import TrainConfig
from mv_maniskill.agents.curriculum import ReverseCurriculum
from mv_maniskill.agents.distributed import RayCollectors, RayUnavailable, check_ray
from mv_maniskill.agents.encoders import PRIVILEGED_ENCODERS
from mv_maniskill.agents.learner import Learner, set_deterministic
from mv_maniskill.agents.replay import EpisodeReplay
from mv_maniskill.agents.run import RunFolder
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir, FolderLock
from mv_maniskill.envs import FRESH_SCENE, make_envs, max_episode_steps
from mv_maniskill.synthetic import ENV_ID as SYNTHETIC_TASK
from mv_maniskill.synthetic import record_demos

__all__ = ["TrainConfig", "Trainer"]

BOOTSTRAP_STREAM = 11
"""The stream, beside the run's seed, of ``demo_bootstrap``'s draw of the demonstrations."""


# -- training --------------------------------------------------------------------------------------
class Trainer:
    """One run folder's training: builds (or restores from its checkpoint) the envs, Q-network,
    learner, replay and collector, and runs the phases of :mod:`mv_maniskill.agents.phases` on them."""

    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        if cfg.collection.collectors == "ray":  # before any env or demonstration is made
            try:
                check_ray(cfg.collection.ray_address, cfg.collection.num_collectors)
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
                ckpt = self.folder.resume_checkpoint(cfg)
            except BaseException:
                self.lock.release()
                raise
        else:
            name = cfg.run_name or f"{cfg.task}__{cfg.encoder}__{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
            self.folder = RunFolder(Path(cfg.output_dir) / name)
            self.folder.check_new(cfg)  # before the lock, which adds its file to the folder
            self.created = not self.folder.root.exists()
            self.lock = FolderLock(self.folder.root)
            ckpt = None
        try:
            if ckpt is None:
                self.folder.check_new(cfg)  # again, as its one writer
            self._start(ckpt)
        except BaseException:
            self.close(discard=True)
            raise

    def _start(self, ckpt: dict[str, Any] | None) -> None:
        """Everything of ``__init__`` after the run folder is locked (undone by it if this fails)."""
        cfg = self.cfg
        set_deterministic(cfg.seed, cfg.deterministic)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        if cfg.curriculum.reverse:  # the collector resets each env itself, in a fresh scene as mv-collect
            # records (a reused scene carries contact state over, and the replayed prefix would drift)
            self.envs = make_envs(
                cfg, cfg.collection.num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED, **FRESH_SCENE
            )
        else:
            self.envs = make_envs(cfg, cfg.collection.num_envs)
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
            cfg.replay.replay_episodes,
            (state_dim,) if state_dim else (len(cfg.views), cfg.resolution, cfg.resolution),
            max_episode_steps(self.envs),
            cfg.uses_depth,
            seed=cfg.seed,
            gamma=cfg.replay.gamma,
            n_step=cfg.learner.n_step,
            step_penalty=cfg.step_penalty,
            demo_fraction=cfg.replay.demo_fraction,
            bootstrap_truncation=cfg.learner.bootstrap_truncation,
        )
        self.load_demos()
        sched = cfg.schedule
        if sched.offline_updates > 0 and len(self.replay) < sched.learning_starts:
            raise UsageError(
                f"offline_updates needs at least learning_starts={sched.learning_starts} demonstration transitions, "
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
        col = cfg.collection
        if col.collectors == "ray":
            try:
                self.collector = RayCollectors(
                    cfg,
                    self.qnet,
                    state_dim,
                    col.num_collectors,
                    seed=self.collect_seed(),
                    policy_seed=cfg.seed + 1,
                    weights_every=col.weights_every,
                    address=col.ray_address,
                    num_cpus=None if col.ray_address else col.num_collectors,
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
        if self.cfg.pretraining.pretrained_from is not None:
            return self.pretrained_source().encoder.readout.out_features
        try:
            labels = EpisodeDir(self.cfg.pretraining.pretrain_state_dir)
            first = labels.indices()[0]
            return int(labels.read(first, ("state",))["state"].shape[1])
        except (FileNotFoundError, IndexError, KeyError, ValueError) as e:
            raise UsageError(f"pretrain_state_dir: no state episode to size the read-out ({e})") from None

    def freeze(self) -> None:
        """Fix the pretrained parts for Q-learning, and with cache_estimates replace the replay's
        images by the frozen read-out's estimates."""
        self.learner.freeze(self.pretrained_parts())
        if self.cfg.pretraining.cache_estimates:
            t0 = time.time()
            self.replay.cache_estimates(self.learner.estimate_frames)
            self.log.log(self.env_steps, self.learner.updates, {"time/cache_estimates_s": time.time() - t0})

    def pretrained_parts(self) -> list[torch.nn.Module]:
        """What pretraining trains and ``freeze_encoder`` keeps fixed."""
        enc = self.qnet.encoder
        return enc.pretrained_parts() if hasattr(enc, "pretrained_parts") else [enc]

    def load_demos(self) -> None:
        cfg = self.cfg
        # the bootstrap draw is the run's seed's alone, on a stream of its own (and the same on resume)
        bootstrap = np.random.default_rng([cfg.seed, BOOTSTRAP_STREAM]) if cfg.replay.demo_bootstrap else None
        if cfg.demo_dir is not None:
            for name, path in [("demo_dir", cfg.demo_dir)] + [
                ("more_demo_dirs", p) for p in cfg.more_demo_dirs
            ]:
                try:
                    self.replay.add_demos(EpisodeDir(path), cfg.views, bootstrap)
                except (FileNotFoundError, ValueError) as e:
                    raise UsageError(f"{name}: {e}") from None
        elif cfg.task == SYNTHETIC_TASK and cfg.synthetic_demos > 0:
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
        if self.pretrained and self.cfg.pretraining.freeze_encoder:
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
            self.cfg.schedule.eval_episodes,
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

    def pretrained_source(self) -> torch.nn.Module:
        """The Q-network of the run ``pretrained_from`` names (:func:`phases.pretrained_source`),
        read once: it sizes this run's read-out and then gives it its encoder."""
        if self._source is None:
            self._source = phases.pretrained_source(self.cfg)
        return self._source

    def run(self) -> dict[str, float]:
        """Train until ``total_env_steps`` (:mod:`mv_maniskill.agents.phases`: the encoder's start,
        the offline phase, the online phase, each skipped where the checkpoint has it done);
        returns the last evaluation's metrics."""
        pre = self.cfg.pretraining
        self.started = time.time()
        if pre.pretrained_from is not None and not self.pretrained:
            phases.load_pretrained(self)
        elif pre.pretrain_updates > 0 and not self.pretrained:
            phases.pretrain(self)
        if self.learner.updates < self.cfg.schedule.offline_updates:
            phases.offline(self)
        return phases.online(self)
