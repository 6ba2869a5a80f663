"""Making the tasks: one CPU env (numpy, unbatched, Gymnasium API) or a vector of them.

- ``make_env(task, ...)``: one CPU-simulated env with the paper's observation dict
  (:class:`mv_maniskill.interface.PaperObservationWrapper`) wrapped in ManiSkill's ``CPUGymWrapper``,
  so it speaks plain Gymnasium (numpy arrays, no env dimension). Gymnasium's ``check_env`` passes on it.
  ``gym.make(task, ...)`` gives the task itself, in ManiSkill's observation layout, for ManiSkill's
  own wrappers and tools.
- Both take the plain Gymnasium check task ``MVSynthetic-v0`` too (already numpy and in the paper's
  layout; its vector env is a ``SyncVectorEnv``, the env costs microseconds a step).
- ``make_vec_env(task, num_envs, backend="cpu")``: ``gymnasium.vector.AsyncVectorEnv`` over CPU worker
  processes (ManiSkill's CPU backend holds one env per process); ``backend="gpu"`` instead builds
  ``num_envs`` envs in one process on PhysX GPU simulation with batched rendering, wrapped in
  ``ManiSkillVectorEnv`` (torch tensors on the GPU).
- ``make_envs(cfg, num_envs)``: the vector env a training run (or ``mv-eval`` of one) acts in, made
  from the run's settings; a task that cannot be made is a one-line ``UsageError``.
"""

from __future__ import annotations

import numbers
import os
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import gymnasium as gym

from .cli.common import UsageError
from .interface import PaperObservationWrapper
from .tasks import check_task, is_simulated

BACKENDS = ("cpu", "gpu")

FRESH_SCENE: dict[str, int] = {"reconfiguration_freq": 1}
"""Env settings for episodes that depend on their seed alone: a fresh PhysX scene at every reset. A
reset restores every pose, velocity and drive target, yet the solver keeps history from earlier
contacts, so in a reused scene an episode depends on the episodes before it in the process (what
mv-collect records, and what a reverse curriculum replays from a recording, need this)."""


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def sync_time_limit(env: gym.Env) -> gym.Env:
    """Tell the task the time limit its ManiSkill TimeLimitWrapper enforces (it pays the success reward
    on the last step, so it must know which step is last, also when ``max_episode_steps`` is overridden)."""
    from mani_skill.utils.registration import TimeLimitWrapper

    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, TimeLimitWrapper):
            env.unwrapped.time_limit = e._max_episode_steps
            break
        e = e.env
    return env


def make_env(task: str, *, single_thread: bool = False, **env_kwargs: Any) -> gym.Env:
    """One CPU env with numpy observations and no env dimension (see :mod:`mv_maniskill.interface`)."""
    import torch
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    import mv_maniskill  # noqa: F401  (registers the tasks in worker processes)

    check_task(task, simulated=False)
    if not is_simulated(task):
        return gym.make(task, **env_kwargs)
    if single_thread:
        torch.set_num_threads(1)
    env_kwargs.setdefault("render_backend", "gpu" if _cuda_available() else "cpu")
    env = gym.make(task, num_envs=1, sim_backend="physx_cpu", **env_kwargs)
    return CPUGymWrapper(PaperObservationWrapper(sync_time_limit(env)))


def _make_wrapped(task: str, wrappers: Sequence[Callable[[gym.Env], gym.Env]], **env_kwargs: Any) -> gym.Env:
    env = make_env(task, single_thread=True, **env_kwargs)
    for wrap in wrappers:
        env = wrap(env)
    return env


def make_vec_env(
    task: str,
    num_envs: int,
    backend: str = "cpu",
    *,
    wrappers: Sequence[Callable[[gym.Env], gym.Env]] = (),
    autoreset_mode: gym.vector.AutoresetMode = gym.vector.AutoresetMode.NEXT_STEP,
    **env_kwargs: Any,
):
    """``num_envs`` copies of ``task``: worker processes on CPU, or one batched GPU simulation.
    ``wrappers`` wrap each CPU worker's env, or the GPU-batched env inside ``ManiSkillVectorEnv``,
    innermost first (as ``gymnasium.make_vec``'s); ``autoreset_mode`` is the CPU vector env's
    (``DISABLED``: the caller resets finished envs itself, with ``options={"reset_mask": ...}``)."""
    check_task(task, simulated=False)
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid backends are {', '.join(BACKENDS)}")
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if not is_simulated(task):
        if backend != "cpu":
            raise ValueError(f"{task} is not simulated; it has only the cpu backend")
        fns = [partial(_make_wrapped, task, tuple(wrappers), **env_kwargs) for _ in range(num_envs)]
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset_mode)
    if backend == "gpu":
        if autoreset_mode != gym.vector.AutoresetMode.NEXT_STEP:
            raise ValueError(
                "autoreset_mode is the cpu backend's; ManiSkillVectorEnv autoresets finished envs itself"
            )
        if not _cuda_available():
            raise RuntimeError("backend 'gpu' needs a CUDA device and none was found; use backend 'cpu'")
        from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

        import mv_maniskill  # noqa: F401

        env = sync_time_limit(gym.make(task, num_envs=num_envs, sim_backend="physx_cuda", **env_kwargs))
        env = PaperObservationWrapper(env)
        for wrap in wrappers:
            env = wrap(env)
        return ManiSkillVectorEnv(env, num_envs, auto_reset=True, ignore_terminations=False)
    # lavapipe renders each camera on one thread; more threads per worker only contend for 2 cores
    os.environ.setdefault("LP_NUM_THREADS", "1")
    fns = [partial(_make_wrapped, task, tuple(wrappers), **env_kwargs) for _ in range(num_envs)]
    if num_envs == 1:
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset_mode)
    return gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=autoreset_mode)


def make_envs(cfg: Any, num_envs: int, **env_kwargs: Any):
    """The vector env of ``cfg.task`` rendering only the agent's views, at its resolution and obs mode.

    ``cfg`` is a run's settings (a :class:`mv_maniskill.agents.config.TrainConfig`; read here:
    ``task``, ``backend``, ``obs_mode``, ``resolution``, ``views`` and ``step_penalty``);
    ``env_kwargs``: further task settings, e.g. ``camera_noise`` and ``bin_noise`` for a drift test.
    ``UsageError`` naming the task when it cannot be made."""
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
    """The vector env's time limit (100 when it does not say): what the replay's memory estimate
    assumes of an episode."""
    for get in (lambda: envs.get_attr("max_episode_steps")[0], lambda: envs.spec.max_episode_steps):
        try:
            v = get()
            if isinstance(v, numbers.Integral) and v > 0:
                return int(v)
        except Exception:
            pass
    return 100


def random_actions(rng, num: int | None = None):
    """Random paper actions (``(6,)``, or ``(num, 6)`` for a vector env): uniform displacements, open /
    close on 10 % of steps each, terminate on 2 % (so episodes mostly run to the time limit)."""
    import numpy as np

    shape = (6,) if num is None else (num, 6)
    a = rng.uniform(-1, 1, shape).astype(np.float32)
    a[..., 3:] = rng.random((*shape[:-1], 3)) < [0.1, 0.1, 0.02]
    return a


def steps_per_second(
    env,
    steps: int,
    actions=None,
    warmup: int = 0,
    seed: int = 0,
    desc: str | None = None,
    reset_on_end: bool = True,
) -> float:
    """Env transitions per second over ``steps`` timed steps after ``warmup`` untimed ones. A single
    env is reset when an episode ends (timed) unless ``reset_on_end=False`` (it steps on past the time
    limit); a vector env resets itself. ``actions``: ``(rng) -> action`` (default
    :func:`random_actions`); ``desc``: show a progress bar. The one timing loop of ``mv-demo`` and
    ``scripts/bench/bench_env.py``."""
    import time

    import numpy as np
    from tqdm import tqdm

    vector = isinstance(env, gym.vector.VectorEnv)
    n = env.num_envs if vector else 1
    rng = np.random.default_rng(seed)
    if actions is None:
        actions = (lambda r: random_actions(r, n)) if vector else random_actions
    env.reset(seed=seed)
    t0 = 0.0
    for k in tqdm(range(warmup + steps), desc=desc, disable=desc is None, leave=False):
        if k == warmup:
            t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(actions(rng))
        if reset_on_end and not vector and (term or trunc):
            env.reset()
    dt = time.perf_counter() - t0
    return steps * n / dt if dt > 0 else float("nan")
