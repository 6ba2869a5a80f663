"""The phases of a training run, in the order :meth:`mv_maniskill.agents.trainer.Trainer.run` runs them:

1. the encoder's start: :func:`pretrain` (state-supervised pretraining on the demonstrations) or
   :func:`load_pretrained` (the encoder of the run ``pretrained_from`` names), or neither;
2. :func:`offline` (QT-Opt's offline phase): ``offline_updates`` updates on the demonstrations alone;
3. :func:`online`: collect, update, evaluate and checkpoint until ``total_env_steps``.

Each phase reads and advances the state the :class:`~mv_maniskill.agents.trainer.Trainer` holds
(its learner, replay, collector, counters and run folder) and checkpoints through it, so a run
killed in any phase resumes in that phase where its last checkpoint left it. The Trainer builds
and restores that state; the phases are what it does with it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from mv_maniskill.agents.config import TrainConfig
from mv_maniskill.agents.networks import QNetwork
from mv_maniskill.agents.pretrain import PretrainResult, paired_keypoints, paired_states, pretrain_encoder
from mv_maniskill.agents.run import load_run
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir

if TYPE_CHECKING:  # for annotations only: the trainer imports this module
    from mv_maniskill.agents.trainer import Trainer

PRETRAINED_FIELDS = (
    "encoder",
    "tower",
    "views",
    "resolution",
    "embed_dim",
    "channels",
    "state_readout",
    "readout_head",
)
"""The settings a run started from ``pretrained_from`` must share with that run: its encoder's."""


# -- 1. the encoder's start ------------------------------------------------------------------------
def pretrained_source(cfg: TrainConfig) -> QNetwork:
    """The Q-network of the run ``cfg.pretrained_from`` names, checked against ``cfg``'s encoder:
    ``UsageError`` when that run cannot be read, was not pretrained, or has another encoder."""
    path = Path(cfg.pretraining.pretrained_from)
    try:
        src, qnet, raw, _ = load_run(path)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(f"pretrained_from: {e}") from None
    if not raw.get("pretrain_updates", 0) and not raw.get("pretrained_from"):
        raise UsageError(f"pretrained_from: {path} was not pretrained (its pretrain_updates is 0)")
    diff = [
        f"{k} ({getattr(src, k)!r} there, {getattr(cfg, k)!r} here)"
        for k in PRETRAINED_FIELDS
        if getattr(src, k) != getattr(cfg, k)
    ]
    if diff:
        raise UsageError(f"pretrained_from: {path} has another encoder: {'; '.join(diff)}")
    return qnet


def load_pretrained(t: Trainer) -> None:
    """Start from the encoder (and read-out) of the run ``pretrained_from`` names."""
    t0 = time.time()
    src = t.pretrained_source().encoder
    parts = src.pretrained_parts() if hasattr(src, "pretrained_parts") else [src]
    for mine, theirs in zip(t.pretrained_parts(), parts, strict=True):
        mine.load_state_dict(theirs.state_dict())
    t.learner.sync_targets()
    if t.cfg.pretraining.freeze_encoder:
        t.freeze()
    t.pretrained = True
    t.log.log(t.env_steps, t.learner.updates, {"time/pretrain_s": time.time() - t0})
    t.checkpoint()


def pretrain(t: Trainer) -> None:
    """State-supervised pretraining of the encoder on the demonstrations (see ``TrainConfig``),
    checkpointed every ``pretrain_report_interval`` steps and every ``pretrain_checkpoint_seconds``
    between them, and resumed from ``t.pretrain_state``."""
    cfg, pre = t.cfg, t.cfg.pretraining
    resume = t.pretrain_state
    # a resumed pretraining counts the seconds it had taken before its checkpoint
    t0 = time.time() - (resume["seconds"] if resume is not None else 0.0)
    try:
        images = EpisodeDir(cfg.demo_dir)
        states = paired_states(images, EpisodeDir(pre.pretrain_state_dir))
        # the replay holds only the run's views, in the run's order: so do the labels
        keypoints = paired_keypoints(images, states, cfg.views) if pre.pretrain_keypoints > 0 else None
    except (FileNotFoundError, ValueError) as e:
        raise UsageError(f"pretrain_state_dir: {e}") from None
    readout = cfg.state_readout

    def report(result: PretrainResult, seconds: float | None = None) -> None:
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
        t.log.log(t.env_steps, t.learner.updates, metrics)

    def save(state: dict[str, Any]) -> None:
        t.pretrain_state = {**state, "seconds": time.time() - t0}
        t.checkpoint()

    def checkpoint(result: PretrainResult, state: dict[str, Any]) -> None:
        save(state)
        report(result)

    if resume is not None:
        tqdm.write(f"[mv-train] pretraining resumes at step {resume['steps']}", file=sys.stderr)
    try:
        result = pretrain_encoder(
            t.qnet.encoder.image_encoder if readout else t.qnet.encoder,
            [ep["rgb"] for ep in t.replay.demos],
            states,
            pre.pretrain_updates,
            depth=[ep["depth"] for ep in t.replay.demos] if cfg.uses_depth else None,
            augment_pad=cfg.learner.augment_pad,
            precision=t.learner.precision,
            seed=cfg.seed,
            progress=cfg.progress,
            keypoints=keypoints,
            keypoint_weight=pre.pretrain_keypoints,
            head=t.qnet.encoder.readout if readout else None,
            report_every=pre.pretrain_report_interval,
            on_report=checkpoint,
            resume=resume,
            checkpoint_seconds=pre.pretrain_checkpoint_seconds,
            on_checkpoint=save,
        )
    except ValueError as e:  # demonstrations, or a saved pretraining, that do not fit this run
        raise UsageError(f"pretraining: {e}") from None
    t.pretrain_state = None
    t.learner.sync_targets()
    if pre.freeze_encoder:
        t.freeze()
    t.pretrained = True
    report(result, time.time() - t0)
    t.checkpoint()


# -- 2. offline ------------------------------------------------------------------------------------
def offline(t: Trainer) -> None:
    """Updates on the demonstrations alone (resumable: it runs up to ``offline_updates`` in total),
    evaluated and checkpointed every ``offline_eval_interval`` updates and at its end."""
    cfg, sched = t.cfg, t.cfg.schedule
    t0 = time.time()
    metrics: dict[str, float] = {}
    every = sched.offline_eval_interval
    for _ in tqdm(
        range(sched.offline_updates - t.learner.updates),
        desc="offline updates",
        disable=not cfg.progress,
    ):
        metrics = t.learner.update(t.replay.sample(cfg.learner.batch_size))
        if every and t.learner.updates % every == 0 and t.learner.updates < sched.offline_updates:
            ev = t.evaluate()
            row = {**metrics, **{k.replace("eval/", "offline/"): v for k, v in ev.items()}}
            row["time/offline_s"] = time.time() - t0
            t.log.log(t.env_steps, t.learner.updates, row)
            t.folder.plot(t.log)
            t.checkpoint()
    metrics["time/offline_s"] = time.time() - t0
    # what the demonstrations alone taught: the curve's first point, at env step 0
    metrics.update(t.evaluate())
    metrics["time/total_s"] = t.wall_before + time.time() - t.started
    t.log.log(t.env_steps, t.learner.updates, metrics)
    t.checkpoint()


# -- 3. online -------------------------------------------------------------------------------------
def online(t: Trainer) -> dict[str, float]:
    """Collect, update (``updates_per_step`` per transition on top of the offline updates, once the
    replay holds ``learning_starts`` transitions), evaluate every ``eval_interval`` and checkpoint
    every ``checkpoint_interval`` env steps, until ``total_env_steps``; returns the last evaluation's
    metrics (empty when the run had reached its total already)."""
    cfg, sched = t.cfg, t.cfg.schedule
    t_up = 0.0
    next_eval = (t.env_steps // sched.eval_interval + 1) * sched.eval_interval
    next_ckpt = (t.env_steps // sched.checkpoint_interval + 1) * sched.checkpoint_interval
    last: dict[str, float] = {}
    bar = tqdm(total=sched.total_env_steps, initial=t.env_steps, disable=not cfg.progress, dynamic_ncols=True)
    while t.env_steps < sched.total_env_steps:
        for _, ep in t.collector.step():
            t.replay.add(ep)
            t.episodes.write(t.episodes_written, ep)
            t.episodes_written += 1
            t.recent_success = (t.recent_success + [float(ep["success"])])[-100:]
        new = t.base_steps + t.collector.transitions - t.env_steps
        t.env_steps += new
        bar.update(new)
        t0 = time.time()
        metrics: dict[str, float] = {}
        while len(t.replay) >= sched.learning_starts and t.learner.updates < sched.offline_updates + int(
            sched.updates_per_step * t.env_steps
        ):
            metrics = t.learner.update(t.replay.sample(cfg.learner.batch_size))
        t_up += time.time() - t0
        if t.env_steps >= next_eval or t.env_steps >= sched.total_env_steps:
            next_eval += sched.eval_interval
            elapsed = time.time() - t.started
            last = t.evaluate()
            row = dict(metrics)
            row.update(last)
            if t.recent_success:
                row["collect/success"] = float(np.mean(t.recent_success))
            row["q/collect_mean"] = float(np.mean(t.collector.last_q))
            if t.curriculum is not None:
                row.update(t.curriculum.stats())
                row["collect/replayed_steps"] = float(t.collector.replayed)
            row["time/env_steps_per_s"] = (t.env_steps - t.base_steps) / max(elapsed, 1e-9)
            row["time/update_s"] = t_up
            row["time/elapsed_s"] = elapsed
            row["time/total_s"] = t.wall_before + elapsed
            t.log.log(t.env_steps, t.learner.updates, row)
            t.folder.plot(t.log)
            bar.set_postfix(success=f"{last['eval/success']:.2f}", updates=t.learner.updates)
        if t.env_steps >= next_ckpt or t.env_steps >= sched.total_env_steps:
            next_ckpt += sched.checkpoint_interval
            t.checkpoint()
    bar.close()
    return last
