"""``mv-collect``: record scripted demonstration episodes of a task (or a trained agent's greedy
episodes) into an episode folder.

Every episode is one ``episode_XXXXXX.npz`` in the :mod:`mv_maniskill.data` format (camera images,
gripper state, actions, rewards, done flags, success), written atomically. Episode ``i`` resets the
task with seed ``seed + i`` and seeds the demonstrator's errors with it too, so a collection that is
stopped and started again, or extended with a larger ``--episodes``, holds exactly what one
uninterrupted run would. A folder written with other settings is refused. The episodes are rolled
out by the agent's :class:`~mv_maniskill.agents.collect.Collector` on a vector env whose envs each
hold the scripted policy (:mod:`mv_maniskill.scripted.vector`); ``--workers N`` makes that N worker
processes (Gymnasium's ``AsyncVectorEnv``), the same episodes as one process would write.

``--policy agent --agent RUN`` records a trained agent's greedy episodes instead (a run of mv-train
or an ensemble folder, acting as mv-eval does with the run's acting CEM; its CEM draws are seeded
per episode and step, :class:`~mv_maniskill.agents.collect.EpisodeSeededQPolicy`, so the same
promises hold). Such a folder can join the demonstrations of a training run
(``mv-train --more-demo-dirs``): the agent's own successes and near misses as data.

Example::

    mv-collect --task MVInsertion-v1 --episodes 200 --out demos/insertion --workers 2
    mv-collect --task MVInsertion-v1 --state --policy agent --agent results/insertion__state_mlp_rel_sorted__recipe_ensemble5 --seed 10000 --episodes 400 --out demos/ins_agent
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from mv_maniskill import interface as itf
from mv_maniskill.scripted import DemoConfig

FORMAT = "mv_maniskill.data/1"


@dataclass
class CollectConfig:
    """Record scripted demonstrations (camera images and everything a replay buffer needs)."""

    task: str = "MVInsertion-v1"
    """Task id, one of mv_maniskill.TASKS."""
    out: Path = Path("demos")
    """Episode folder; created if missing, resumed (missing episodes written) if it exists."""
    episodes: int = 100
    """Number of episodes the folder holds when the command is done; those already there are kept."""
    policy: Literal["oracle", "demo", "agent"] = "demo"
    """Scripted policy: the privileged oracle, or the oracle with the demonstrator's errors; or
    agent: the greedy episodes of the trained agent --agent."""
    agent: Path | None = None
    """For --policy agent: a run folder of mv-train, or an ensemble folder (ensemble.json); the
    folder records what it reads (--state for a state agent, its cameras and resolution)."""
    noise: DemoConfig = field(default_factory=DemoConfig)
    """The demonstrator's errors (used by --policy demo)."""
    seed: int = 0
    """Base seed: episode i resets with seed + i."""
    resolution: int = 64
    """Camera image width = height, in pixels."""
    cameras: tuple[str, ...] = itf.CAMERAS
    """Cameras to record, in this order."""
    depth: bool = True
    """Record depth images too (obs_mode rgb+depth); with --no-depth only rgb."""
    state: bool = False
    """Record the privileged state observation instead of images (for the state_mlp diagnosis only)."""
    progress: bool = True
    """Show a progress bar."""
    workers: int = 1
    """Processes recording episodes side by side (one env each); every episode is the same as with
    one process (each depends only on its seed). About one per CPU core."""

    def __post_init__(self) -> None:
        self.obs_mode = "state" if self.state else ("rgb+depth" if self.depth else "rgb")


def validate(cfg: CollectConfig) -> None:
    """Raise ``ValueError`` with a one-line message for settings that cannot work."""
    from mv_maniskill.tasks import check_task

    check_task(cfg.task)
    if cfg.episodes < 0:
        raise ValueError(f"--episodes must be >= 0, got {cfg.episodes}")
    if cfg.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {cfg.seed}")
    itf.camera_indices(list(cfg.cameras))
    cfg.noise.check()
    if not 8 <= cfg.resolution <= 1024:
        raise ValueError(f"--resolution must be from 8 to 1024 pixels, got {cfg.resolution}")
    if cfg.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {cfg.workers}")
    if (cfg.policy == "agent") != (cfg.agent is not None):
        raise ValueError("--policy agent and --agent RUN go together (RUN: a run or ensemble folder)")
    if cfg.agent is not None:
        agent_config(cfg)


def agent_config(cfg: CollectConfig):
    """The training config of ``cfg.agent``'s (first) run; ``ValueError`` in one line when it cannot
    act in this collection (another task, observations, cameras or resolution than it reads)."""
    from mv_maniskill.agents.config import TrainConfig
    from mv_maniskill.agents.run import ensemble_members, run_folder
    from mv_maniskill.data import read_json

    members = ensemble_members(cfg.agent)
    folder = run_folder(members[0] if members else cfg.agent)
    if not folder.config_path.is_file() or not folder.has_checkpoint():
        raise ValueError(
            f"--agent {cfg.agent} is not a run folder of mv-train (config.json and checkpoint.pt) "
            "or an ensemble folder (ensemble.json)"
        )
    tcfg = TrainConfig.from_dict(read_json(folder.config_path, "run's config.json"))
    wrong = []
    if tcfg.task != cfg.task:
        wrong.append(f"task {tcfg.task} (--task {tcfg.task})")
    if tcfg.obs_mode == "state" and not cfg.state:
        wrong.append("state observations (--state)")
    elif tcfg.obs_mode != "state":
        if cfg.state or (tcfg.uses_depth and not cfg.depth):
            wrong.append(f"{tcfg.obs_mode} images (" + ("--no-state" if cfg.state else "--depth") + ")")
        if tuple(cfg.cameras) != tuple(tcfg.views):
            wrong.append(f"cameras {' '.join(tcfg.views)} in this order (--cameras {' '.join(tcfg.views)})")
        if cfg.resolution != tcfg.resolution:
            wrong.append(f"{tcfg.resolution} px images (--resolution {tcfg.resolution})")
    if wrong:
        raise ValueError(f"--agent {cfg.agent} reads " + "; ".join(wrong))
    return tcfg


def folder_meta(cfg: CollectConfig, policy, max_episode_steps: int | None) -> dict:
    """What an episode folder records about how its episodes were made (JSON-normalised): a scripted
    policy's settings, or the agent's (:func:`agent_policy`)."""
    from mv_maniskill.scripted import policy_settings

    meta = {
        "format": FORMAT,
        "task": cfg.task,
        "cameras": list(cfg.cameras),
        "resolution": cfg.resolution,
        "obs_mode": cfg.obs_mode,
        "seed": cfg.seed,
        "max_episode_steps": max_episode_steps,
        "step_penalty": itf.DEFAULT_STEP_PENALTY,
        "policy": policy if isinstance(policy, dict) else policy_settings(policy),
        # folders written before the scene was rebuilt per episode cannot be extended reproducibly
        "fresh_scene_per_episode": True,
    }
    return json.loads(json.dumps(meta))


def collect(cfg: CollectConfig, on_episode: Callable[[int, dict], None] | None = None) -> dict:
    """Fill ``cfg.out`` up to ``cfg.episodes`` episodes; returns a summary. ``on_episode(i, arrays)`` is
    called with each episode as it was written (e.g. to feed a replay buffer while collecting). The
    folder has one writer (a second gets a ``ValueError`` naming the first's PID); the episodes it
    holds are read whole first, and a damaged one is written again."""
    import mv_maniskill  # noqa: F401  (registers the tasks)
    from mv_maniskill.data import FolderLock

    validate(cfg)
    created = not Path(cfg.out).exists()
    lock = FolderLock(cfg.out)  # one writer; taking it removes what a killed writer left half-written
    try:
        return _collect(cfg, on_episode)
    except BaseException:
        if created and not any(Path(cfg.out).glob("episode_*.npz")):
            shutil.rmtree(cfg.out, ignore_errors=True)  # a collection that wrote nothing leaves nothing
        raise
    finally:
        lock.release()


def _collect(cfg: CollectConfig, on_episode: Callable[[int, dict], None] | None) -> dict:
    """:func:`collect` as the folder's one writer."""
    import gymnasium as gym
    from tqdm import tqdm

    from mv_maniskill.agents.collect import seeded_episodes
    from mv_maniskill.data import EpisodeDir
    from mv_maniskill.scripted import make_policy
    from mv_maniskill.scripted.vector import scripted_episodes

    if cfg.agent is not None:
        policy, settings = agent_policy(cfg)
    else:
        policy = settings = make_policy(cfg.task, cfg.policy, 1, noise=cfg.noise, seed=cfg.seed)
    spec_steps = gym.spec(cfg.task).max_episode_steps
    meta = folder_meta(cfg, settings, spec_steps)
    if (Path(cfg.out) / "meta.json").exists() and "fresh_scene_per_episode" not in EpisodeDir(cfg.out).meta:
        # written before scenes were rebuilt per episode: complete, it is read as it is; extended, it
        # would mix episodes that depend on their predecessors with ones that do not
        if not set(range(cfg.episodes)) <= set(EpisodeDir(cfg.out).indices()):
            raise ValueError(
                f"{cfg.out} was collected before episodes were made independent of each other "
                "(no fresh_scene_per_episode in its meta.json); collect into a new folder"
            )
        del meta["fresh_scene_per_episode"]
    folder = EpisodeDir(cfg.out, meta)
    have = set()
    for i in folder.indices():  # every episode resumed over is read whole; a damaged one is rewritten
        try:
            folder.check(i)
            have.add(i)
        except ValueError as e:
            print(f"mv-collect: {e}; writing it again", file=sys.stderr)
            folder.path(i).unlink()
    todo = [i for i in range(cfg.episodes) if i not in have]
    summary = dict(written=0, successes=0, held=len(have), out=str(cfg.out))
    if not todo:
        return summary
    bar = tqdm(total=cfg.episodes, initial=cfg.episodes - len(todo), disable=not cfg.progress, unit="ep")

    def done(i: int, success: bool, arrays: dict) -> None:
        if on_episode is not None:
            on_episode(i, arrays)
        summary["written"] += 1
        summary["successes"] += int(success)
        summary["held"] += 1
        bar.update(1)
        bar.set_postfix(success=f"{summary['successes']}/{summary['written']}")

    # episode i is reset with seed + i, each worker taking the next missing one as it finishes; the
    # scripted policy is copied into each env worker, an agent acts in this process
    seeds = [cfg.seed + i for i in todo]
    rollout = dict(
        workers=cfg.workers, view_idx=range(len(cfg.cameras)), use_depth=cfg.depth, **env_kwargs(cfg)
    )
    if cfg.agent is None:
        episodes = scripted_episodes(cfg.task, policy, seeds, **rollout)
    else:
        episodes = seeded_episodes(cfg.task, lambda envs: policy, seeds, **rollout)
    try:
        with closing(episodes):  # on an interrupt the unfinished episodes are dropped, the envs closed
            for arrays in episodes:
                i = int(arrays["seed"]) - cfg.seed
                folder.write(i, arrays)
                done(i, bool(arrays["success"]), arrays)
    finally:
        bar.close()
    return summary


def agent_policy(cfg: CollectConfig):
    """``cfg.agent`` as an :class:`~mv_maniskill.agents.collect.EpisodeSeededQPolicy` (CEM draws seeded
    with ``cfg.seed``, the episode's reset seed and the step), and what the folder's meta records of
    it: its folder, every member's checkpoint digest, its env steps and the acting CEM."""
    from mv_maniskill.agents.collect import EpisodeSeededQPolicy
    from mv_maniskill.agents.run import load_agent, run_folder

    from .evaluate import acting_cem

    tcfg, qnet, _, env_steps, members = load_agent(cfg.agent)
    cem = acting_cem(tcfg)
    c = cem.config
    settings = {
        "kind": "agent",
        "agent": str(cfg.agent),
        "checkpoints": [run_folder(m).checkpoint_digest() for m in members],
        "env_steps": int(env_steps),
        "cem": {"samples": c.num_samples, "iterations": c.iterations, "min_std": c.min_std},
    }
    return EpisodeSeededQPolicy(qnet, cem, cfg.seed), settings


def env_kwargs(cfg: CollectConfig) -> dict:
    """The env settings of a collection: a fresh PhysX scene every episode (:data:`~mv_maniskill.envs.FRESH_SCENE`;
    impulses differed at the first grasp sub-step with all readable state equal, so without it an
    extended folder differed from an uninterrupted one in 665 of 2,000 episodes). It costs 0.08 -> 0.22 s
    per state episode, 0.7 -> 1.4 s with 64 px RGB-D (measured under load)."""
    from mv_maniskill.envs import FRESH_SCENE

    return dict(obs_mode=cfg.obs_mode, cameras=cfg.cameras, resolution=cfg.resolution, **FRESH_SCENE)


def main(argv: list[str] | None = None) -> int:
    from .common import run_cli

    cfg = tyro.cli(CollectConfig, args=argv, description=__doc__.split("\n\n")[0])

    def go() -> None:
        validate(cfg)
        s = collect(cfg)
        print(
            f"wrote {s['written']} episodes ({s['successes']} successes) to {s['out']}; it holds {s['held']} episodes"
        )

    return run_cli("mv-collect", go, interrupted=f"interrupted; every finished episode is in {cfg.out}")


if __name__ == "__main__":
    raise SystemExit(main())
