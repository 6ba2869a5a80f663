"""QT-Opt's distributed data collection on Ray: collector actors behind the :class:`Collector` interface.

The paper collects with many jobs that act with the latest Q-network they pulled and ship finished
episodes to the replay. Here each collector is a Ray actor owning its own vector env (a CPU vector
env, or a GPU-batched one where the node has a GPU), a copy of the Q-network and a
:class:`mv_maniskill.agents.collect.Collector`: the same rollout code as local collection, so an
actor's episodes are the episode format, validated the same way. :class:`RayCollectors` keeps one
call of one vector step in flight per actor, so a finished episode reaches the learner as soon as it
ends and a collector that dies loses only the episodes it was in. Ray restarts a dead actor (its
``max_restarts``); the pool then gives it the latest weights and a fresh reset seed.

The learner, its replay and its checkpoints stay where they are (the Trainer's process): the pool
is what ``mv-train --collectors ray`` drives in place of the local :class:`Collector`, through the
same ``step`` / ``restart`` / ``state_dict`` / ``transitions`` / ``last_q`` interface.

Ray is an optional extra (``pip install -e .[ray]``); nothing here imports it at module level.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from mv_maniskill.agents.collect import Collector, QPolicy
from mv_maniskill.cli.common import UsageError
from mv_maniskill.envs import make_envs


@dataclass
class CollectionConfig:
    """Who collects a run's episodes, and in how many envs: this process's vector env, or a pool of
    Ray collector actors (:class:`RayCollectors`)."""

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

    def validate(self) -> None:
        """``UsageError`` naming the first bad setting and what is valid."""
        if self.collectors not in ("local", "ray"):
            raise UsageError(f"unknown collectors {self.collectors!r}; valid are local, ray")
        for name in ("num_collectors", "weights_every", "num_envs"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be at least 1, got {getattr(self, name)}")


RESTART_SEED_STRIDE = 104_729
"""Reset seeds of a restarted collector: its seed plus this times its restart count (a prime, so no
restart repeats another collector's episodes)."""


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster address does not answer."""


def import_ray():
    """The ``ray`` module, or :class:`RayUnavailable` naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable(
            "--collectors ray needs Ray, which is not installed; pip install -e '.[ray]' (or pip install ray)"
        ) from None
    return ray


def check_address(address: str, timeout: float = 3.0) -> None:
    """Raise :class:`RayUnavailable` unless something listens at ``host:port`` (``ray.init`` itself
    retries a dead address for minutes)."""
    if address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise RayUnavailable(f"--ray-address must be host:port (or auto), got {address!r}")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise RayUnavailable(
            f"no Ray cluster answers at {address} ({e.strerror or e}); start one with `ray start --head` "
            "or leave out --ray-address for a local Ray"
        ) from None


def local_ray_kwargs(num_cpus: int | None, environ: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``ray.init`` arguments of the local Ray a run starts for itself, and its environment:
    token authentication on (``RAY_AUTH_MODE=token`` in ``environ``, default ``os.environ``; Ray
    2.61's own default too), so a process that reaches its ports cannot run code on it without the
    token in ``~/.ray/auth_token``; no dashboard (no HTTP server); no log streaming. Ray's servers
    listen on every interface all the same: ``ray.init`` turns a loopback ``_node_ip_address``
    into the host's address (measured with ray 2.61), so a machine on an untrusted network needs
    its firewall (docs/scaling.md). ``RayUnavailable`` when ``RAY_AUTH_MODE=disabled`` asks for a cluster
    without authentication."""
    environ = os.environ if environ is None else environ
    if environ.get("RAY_AUTH_MODE", "token").lower() != "token":
        raise RayUnavailable(
            f"RAY_AUTH_MODE={environ['RAY_AUTH_MODE']} would start a local Ray without authentication, "
            "which anyone who reaches its ports can run code on; unset it (token authentication)"
        )
    environ["RAY_AUTH_MODE"] = "token"
    return dict(num_cpus=num_cpus, log_to_driver=False, include_dashboard=False)


def check_ray(address: str | None, num_collectors: int) -> None:
    """:class:`RayUnavailable` unless a run can collect on Ray: Ray is installed, and something
    answers at ``address``, or (without one) a local Ray of ``num_collectors`` CPUs would start with
    authentication (:func:`local_ray_kwargs`). What ``mv-train`` checks before it makes anything."""
    import_ray()
    if address is not None:
        check_address(address)
    else:
        local_ray_kwargs(num_collectors)


def init_ray(address: str | None, num_cpus: int | None = None) -> Any:
    """Join the cluster at ``address``, or start a local Ray (``num_cpus`` CPUs, with
    :func:`local_ray_kwargs`) where it is None."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    if address is not None:
        check_address(address)
        ray.init(address=address, log_to_driver=False, include_dashboard=False)
    else:
        ray.init(**local_ray_kwargs(num_cpus))
    return ray


class CollectorWorker:
    """What one collector actor runs: env, Q-network copy and :class:`Collector` (a plain class, so
    it can be tested without Ray; :func:`collector_actor` wraps it as an actor)."""

    def __init__(self, cfg, state_dim: int | None, seed: int, policy_seed: int, torch_threads: int = 1):
        if torch_threads > 0:
            torch.set_num_threads(torch_threads)
        self.cfg, self.seed = cfg, seed
        self.envs = make_envs(cfg, cfg.num_envs)
        self.qnet = cfg.build_qnetwork(state_dim).eval()
        self.qnet.tower_precision = cfg.learner.precision
        policy = QPolicy(self.qnet, cfg.act_cem(), torch.Generator().manual_seed(policy_seed))
        self.collector = Collector(
            self.envs, policy, list(range(len(cfg.views))), cfg.uses_depth, cfg.exploration, seed=seed
        )

    def set_weights(self, weights: dict[str, torch.Tensor]) -> None:
        self.qnet.load_state_dict(weights)

    def step(self) -> tuple[list[dict[str, np.ndarray]], int, np.ndarray]:
        """One vector step: the episodes it finished, the collector's transition count, its Q-values."""
        eps = [ep for _, ep in self.collector.step()]
        return eps, self.collector.transitions, self.collector.last_q

    def restart(self, seed: int) -> int:
        return self.collector.restart(seed)

    def state_dict(self) -> dict[str, Any]:
        return self.collector.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.collector.load_state_dict(state)

    def pid(self) -> int:
        import os

        return os.getpid()

    def close(self) -> None:
        self.envs.close()


def collector_actor(ray: Any, num_cpus: float = 1.0, num_gpus: float = 0.0):
    """:class:`CollectorWorker` as a Ray actor class that Ray restarts when its process dies
    (``num_gpus``: what a GPU-batched env needs; Ray hides the GPUs from actors that ask for none)."""
    return ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=-1, max_task_retries=0)(
        CollectorWorker
    )


class RayCollectors:
    """``num`` collector actors behind the :class:`Collector` interface the Trainer drives.

    ``qnet`` is the learner's online network: its weights go to the actors (through Ray's object
    store, one copy for all) at the start and again every ``weights_every`` finished episodes.
    Collector ``k`` resets with seed ``seed + 7919 k`` and acts with CEM generator ``policy_seed +
    k``, so collector 0 of a pool collects what a local :class:`Collector` with ``seed`` and
    ``policy_seed`` collects with the same weights.
    """

    def __init__(
        self,
        cfg,
        qnet: torch.nn.Module,
        state_dim: int | None,
        num: int,
        seed: int,
        policy_seed: int,
        weights_every: int = 10,
        address: str | None = None,
        num_cpus: int | None = None,
    ):
        if num < 1:
            raise ValueError(f"num_collectors must be at least 1, got {num}")
        if weights_every < 1:
            raise ValueError(f"weights_every must be at least 1, got {weights_every}")
        self.ray = init_ray(address, num_cpus)
        self.qnet, self.weights_every = qnet, weights_every
        self.seeds = self._seeds(seed, num)
        gpu = cfg.backend == "gpu" or str(cfg.device).startswith("cuda")
        actor = collector_actor(
            self.ray,
            num_cpus=1.0 if num_cpus is None else min(1.0, num_cpus / num),
            num_gpus=1.0 / num if gpu else 0.0,  # the collectors of one pool share a GPU node's GPU
        )
        self.actors = [
            actor.remote(cfg, state_dim, s, policy_seed + k, cfg.torch_threads)
            for k, s in enumerate(self.seeds)
        ]
        self.restarts = [0] * num
        self.counted = [0] * num  # transitions of each actor's current incarnation already counted
        self.transitions = 0
        self.last_q = np.zeros(num * cfg.num_envs, np.float32)
        self.episodes_since_push = 0
        self.push_weights(wait=True)
        self.pending: dict[Any, int] = {a.step.remote(): k for k, a in enumerate(self.actors)}

    @property
    def num(self) -> int:
        return len(self.actors)

    @staticmethod
    def _seeds(seed: int, num: int) -> list[int]:
        return [seed + 7919 * k for k in range(num)]

    def _weights_ref(self) -> Any:
        """The learner's current weights in the object store (one copy for every actor)."""
        return self.ray.put({k: v.detach().cpu() for k, v in self.qnet.state_dict().items()})

    def push_weights(self, wait: bool = False) -> None:
        """Send the learner's current weights to every actor."""
        ref = self._weights_ref()
        calls = [a.set_weights.remote(ref) for a in self.actors]
        if wait:
            self.ray.get(calls)
        self.episodes_since_push = 0

    def _recover(self, k: int) -> None:
        """Actor ``k`` died: Ray restarts its process; give it the weights and a fresh reset seed."""
        self.restarts[k] += 1
        self.counted[k] = 0
        a = self.actors[k]
        ref = self._weights_ref()
        for attempt in range(60):
            try:
                self.ray.get(a.set_weights.remote(ref))
                self.ray.get(a.restart.remote(self.seeds[k] + RESTART_SEED_STRIDE * self.restarts[k]))
                return
            except self.ray.exceptions.RayActorError:
                if attempt == 59:
                    raise

    def step(self) -> list[tuple[int, dict[str, np.ndarray]]]:
        """The finished episodes of the next actor whose step is done, as ``(collector, episode)``."""
        (ref,), _ = self.ray.wait(list(self.pending), num_returns=1)
        k = self.pending.pop(ref)
        finished: list[tuple[int, dict[str, np.ndarray]]] = []
        try:
            eps, transitions, q = self.ray.get(ref)
        except self.ray.exceptions.RayActorError:
            self._recover(k)
        else:
            self.transitions += transitions - self.counted[k]
            self.counted[k] = transitions
            n = len(q)
            self.last_q[k * n : (k + 1) * n] = q
            finished = [(k, ep) for ep in eps]
            self.episodes_since_push += len(eps)
        if self.episodes_since_push >= self.weights_every:
            self.push_weights()
        self.pending[self.actors[k].step.remote()] = k
        return finished

    # calls to one actor run in order, so these queue behind its step in flight, whose finished
    # episodes the next :meth:`step` still returns (as a local collector's are, before a restart)
    def restart(self, seed: int) -> int:
        """Reset every collector (collector ``k`` with ``seed + 7919 k``) and start fresh episodes;
        returns how many transitions of the unfinished episodes were dropped."""
        self.seeds = self._seeds(seed, self.num)
        return int(sum(self._each("restart", self.seeds)))

    def state_dict(self) -> dict[str, Any]:
        """Every collector's RNG state (a resumed run restores them from its next reset on)."""
        return {"collectors": self._each("state_dict")}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        states = state.get("collectors")
        if states is None or len(states) != self.num:
            have = "a local collector" if states is None else f"{len(states)} collectors"
            raise ValueError(
                f"the checkpoint holds the state of {have}, this run has {self.num} Ray collectors"
            )
        self._each("load_state_dict", states)

    def _each(self, method: str, args: list[Any] | None = None) -> list[Any]:
        """``method`` on every actor (with ``args[k]`` for actor ``k``), recovering dead ones."""
        out = []
        for k, a in enumerate(self.actors):
            call_args = [] if args is None else [args[k]]
            try:
                out.append(self.ray.get(getattr(a, method).remote(*call_args)))
            except self.ray.exceptions.RayActorError:
                self._recover(k)
                out.append(self.ray.get(getattr(a, method).remote(*call_args)))
        return out

    def close(self) -> None:
        for a in self.actors:
            try:
                self.ray.kill(a)
            except Exception:
                pass
        self.pending.clear()
