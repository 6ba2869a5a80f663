"""Episode replay: a fixed demonstration seed plus a ring of the most recent online episodes.

Images stay uint8 (depth uint16) in memory. Transitions are sampled within one episode; a sampled
transition at step ``t`` carries the n-step reward, the bootstrap discount and the observation
``n`` steps on (see :mod:`mv_maniskill.agents.targets`) and the episode's discounted return-to-go
from ``t`` (the Monte-Carlo bound), all computed once when the episode enters the replay.

Rewards are recomputed from each episode's outcome with the replay's ``step_penalty`` (``-p`` every
step, plus 1 on the last step if the episode succeeded: the env's reward), so demonstrations
collected under another penalty can never be mixed silently with new episodes.

``demo_fraction`` fixes the share of every batch drawn from the demonstrations (RLPD's symmetric
sampling, Ball et al. 2023) once online episodes exist, so they do not dilute the demonstrations away;
``None`` samples uniformly over all stored transitions.

With a frozen state read-out, :meth:`EpisodeReplay.cache_estimates` replaces every stored
episode's images by the read-out's estimates, computed once (and for each later episode once, when
it enters), so Q-learning no longer runs the towers at every update.

The contents are not pickled: online episodes are written as :mod:`mv_maniskill.data` episode files
by the training loop, and :meth:`EpisodeReplay.restore_online` rebuilds the ring from them on resume.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mv_maniskill import interface
from mv_maniskill.agents.targets import nstep_returns, returns_to_go
from mv_maniskill.cli.common import UsageError
from mv_maniskill.data import EpisodeDir, validate_episode


@dataclass
class ReplayConfig:
    """What the replay keeps and how it samples and discounts (``mv-train --replay-episodes`` ...)."""

    replay_episodes: int = 1_000
    """Most recent online episodes kept in the replay (demonstrations are kept in addition)."""
    demo_fraction: float | None = 0.5
    """Share of every batch drawn from the demonstrations once online episodes exist (RLPD); None: uniform."""
    gamma: float = interface.DEFAULT_GAMMA
    """Discount factor of the returns the replay computes for every stored step (the n-step rewards,
    their bootstrap discounts and the Monte-Carlo bound the learner's targets read)."""
    demo_bootstrap: bool = False
    """Load a bootstrap sample of each demonstration folder instead of the folder: as many episodes,
    drawn with replacement by the run's seed (bagging: training seeds then see different data as
    well as different initial weights and batches)."""

    def validate(self) -> None:
        """``UsageError`` naming the first bad setting and what is valid."""
        if self.replay_episodes < 1:
            raise UsageError(f"replay_episodes must be at least 1, got {self.replay_episodes}")
        if self.demo_fraction is not None and not 0.0 <= self.demo_fraction <= 1.0:
            raise UsageError(f"demo_fraction is a share of the batch in [0, 1], got {self.demo_fraction}")
        if not 0 < self.gamma <= 1:  # written so that NaN fails
            raise UsageError(f"gamma must be in (0, 1], got {self.gamma}")


MEMORY_FRACTION = 0.8
"""Share of the available memory the replay may plan to use."""


def available_memory_bytes() -> int | None:
    """``MemAvailable`` from /proc/meminfo (or psutil), ``None`` where neither is available."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        return None


def check_memory(nbytes: int, what: str) -> None:
    """Raise ``MemoryError`` with a clear message if ``nbytes`` would not fit in available memory."""
    avail = available_memory_bytes()
    if avail is not None and nbytes > MEMORY_FRACTION * avail:
        raise MemoryError(
            f"{what} needs {nbytes / 2**30:.2f} GiB but only {avail / 2**30:.2f} GiB of memory is available "
            f"(limit {MEMORY_FRACTION:.0%}); store fewer episodes or use a lower resolution"
        )


def select_episode_views(
    ep: dict[str, np.ndarray], cameras: Sequence[str], views: Sequence[str]
) -> dict[str, np.ndarray]:
    """``ep`` with its images reduced to ``views`` (names looked up in the episode's ``cameras``)."""
    idx = interface.camera_indices(list(views), tuple(cameras))
    out = dict(ep)
    if "rgb" not in ep:  # a state episode (state_mlp diagnosis) has no views to select
        return out
    out["rgb"] = np.ascontiguousarray(ep["rgb"][:, idx])
    if "depth" in ep:
        out["depth"] = np.ascontiguousarray(ep["depth"][:, idx])
    return out


class EpisodeReplay:
    """Demonstration episodes plus the ``capacity`` most recent online episodes.

    ``frame_shape`` is (V, H, W) of the stored images, or ``(D,)`` of a state observation (episodes
    then hold ``state`` instead of ``rgb``); ``max_episode_steps`` sizes the memory check.
    ``step_penalty=None`` keeps the stored rewards as they are.
    """

    KEYS = ("rgb", "depth", "state", "gripper", "action", "reward", "terminated", "truncated")

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, ...],
        max_episode_steps: int,
        use_depth: bool = False,
        seed: int = 0,
        gamma: float = interface.DEFAULT_GAMMA,
        n_step: int = 1,
        step_penalty: float | None = interface.DEFAULT_STEP_PENALTY,
        demo_fraction: float | None = None,
        bootstrap_truncation: bool = False,
    ):
        if n_step < 1:
            raise ValueError(f"n_step must be at least 1, got {n_step}")
        if demo_fraction is not None and not 0.0 <= demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1] (or None for uniform), got {demo_fraction}")
        self.capacity = capacity
        self.frame_shape = tuple(frame_shape)
        self.state_obs = len(self.frame_shape) == 1
        self.max_episode_steps = max_episode_steps
        self.use_depth = use_depth and not self.state_obs
        self.gamma, self.n_step, self.step_penalty = gamma, n_step, step_penalty
        self.demo_fraction = demo_fraction
        self.bootstrap_truncation = bootstrap_truncation
        self.demos: list[dict[str, np.ndarray]] = []
        self.online: deque[dict[str, np.ndarray]] = deque(maxlen=capacity)
        self.online_added = 0
        self.rng = np.random.default_rng(seed)
        self._cum: dict[str, np.ndarray] | None = None
        self.estimator: Callable[[np.ndarray], np.ndarray] | None = None
        check_memory(capacity * self.episode_bytes(), f"a replay of {capacity} online episodes")

    def cache_estimates(self, estimator: Callable[[np.ndarray, np.ndarray | None], np.ndarray]) -> None:
        """Replace the images of every stored episode, and of every episode added later, by
        ``estimator(rgb, depth)``: (T+1, V, H, W, 3) uint8 and (T+1, V, H, W, 1) uint16 or None ->
        (T+1, D) float32, a fixed function of the images (a frozen state read-out). Batches then
        carry ``estimate`` instead of ``rgb`` (and ``depth``)."""
        if self.state_obs:
            raise ValueError("cached estimates replace images; this replay stores state observations")
        self.estimator = estimator
        for ep in self.episodes:
            self._estimate(ep)

    def _estimate(self, ep: dict[str, np.ndarray]) -> None:
        if self.estimator is None or "estimate" in ep:
            return
        est = np.asarray(self.estimator(ep["rgb"], ep.get("depth")), np.float32)
        if est.ndim != 2 or len(est) != len(ep["rgb"]):
            raise ValueError(
                f"the estimator gave shape {est.shape} for {len(ep['rgb'])} frames; want (frames, D)"
            )
        ep["estimate"] = est
        del ep["rgb"]
        ep.pop("depth", None)

    def episode_bytes(self, steps: int | None = None) -> int:
        """Upper bound of the memory one stored episode of ``steps`` steps takes."""
        frames = (steps if steps is not None else self.max_episode_steps) + 1
        if self.state_obs:
            per_frame = 4 * self.frame_shape[0] + 4
        else:
            v, h, w = self.frame_shape
            per_frame = v * h * w * (3 + (2 if self.use_depth else 0)) + 4
        return frames * per_frame + (frames - 1) * (6 * 4 + 4 * 4 + 8 + 2)

    # -- filling -----------------------------------------------------------------------------------
    def _prepare(self, ep: dict[str, Any]) -> dict[str, np.ndarray]:
        validate_episode(ep)
        key = "state" if self.state_obs else "rgb"
        if key not in ep:
            raise ValueError(
                f"the replay stores {key} observations but the episode has {'rgb' if key == 'state' else 'state'}"
            )
        shape = tuple(ep[key].shape[1:]) if self.state_obs else tuple(ep["rgb"].shape[1:4])
        if shape != self.frame_shape:
            raise ValueError(f"episode {key} is {shape}, the replay stores {self.frame_shape}")
        if self.use_depth and "depth" not in ep:
            raise ValueError("the replay stores depth but the episode has none")
        keep = set(self.KEYS) - ({"rgb", "depth"} if self.state_obs else {"state"})
        if not self.use_depth:
            keep.discard("depth")
        out = {k: np.asarray(ep[k]) for k in self.KEYS if k in ep and k in keep}
        if self.state_obs:
            out["state"] = out["state"].astype(np.float32, copy=False)
        else:
            out["rgb"] = out["rgb"].astype(np.uint8, copy=False)
        if self.use_depth:
            out["depth"] = out["depth"].astype(np.uint16, copy=False)
        if self.step_penalty is not None:
            r = np.full(len(out["action"]), -self.step_penalty, np.float32)
            r[-1] += float(bool(ep["success"]))
            out["reward"] = r
        out["reward"] = out["reward"].astype(np.float32)
        out["return_to_go"] = returns_to_go(out["reward"], self.gamma)
        # the tasks judge success at the time limit and pay for it there, so the limit is part of the
        # task: a truncated episode ends like a terminated one unless bootstrap_truncation is set
        ends = out["terminated"] if self.bootstrap_truncation else out["terminated"] | out["truncated"]
        out["nstep_reward"], out["nstep_discount"], out["nstep_next"] = nstep_returns(
            out["reward"], ends, self.gamma, self.n_step
        )
        self._estimate(out)
        return out

    def add_demos(
        self, folder: EpisodeDir, views: Sequence[str], bootstrap: np.random.Generator | None = None
    ) -> int:
        """Load every episode of ``folder`` (reduced to ``views``) into the demonstration seed; with
        ``bootstrap``, as many episodes drawn from it with replacement (an episode drawn twice is
        stored once and sampled twice as often). Returns the number of episodes added."""
        cameras = folder.meta.get("cameras", list(interface.CAMERAS))
        idx = folder.indices()
        if bootstrap is not None and idx:
            idx = sorted(int(i) for i in bootstrap.choice(idx, size=len(idx), replace=True))
        check_memory(
            (len(set(idx)) + self.capacity) * self.episode_bytes(),
            f"{len(idx)} demonstrations plus {self.capacity} online episodes",
        )
        prepared: dict[int, dict[str, np.ndarray]] = {}
        for i in idx:
            if i not in prepared:
                prepared[i] = self._prepare(select_episode_views(folder.read(i), cameras, views))
            self.demos.append(prepared[i])
        self._cum = None
        return len(idx)

    def add(self, ep: dict[str, Any]) -> None:
        """Add a finished online episode (already reduced to the replay's views); drops the oldest when full."""
        self.online.append(self._prepare(ep))
        self.online_added += 1
        self._cum = None

    def restore_online(self, folder: EpisodeDir, count: int, views: Sequence[str]) -> None:
        """Rebuild the ring from the first ``count`` episode files of ``folder`` (its last ``capacity``)."""
        cameras = folder.meta.get("cameras", list(interface.CAMERAS))
        idx = [i for i in folder.indices() if i < count]
        if len(idx) != count:
            raise ValueError(f"{folder.root} holds {len(idx)} of the {count} episodes the checkpoint counted")
        self.online.clear()
        for i in idx[-self.capacity :]:
            self.online.append(self._prepare(select_episode_views(folder.read(i), cameras, views)))
        self.online_added = count
        self._cum = None

    # -- sampling ----------------------------------------------------------------------------------
    @property
    def episodes(self) -> list[dict[str, np.ndarray]]:
        return self.demos + list(self.online)

    def __len__(self) -> int:
        """Number of stored transitions."""
        return int(sum(len(e["action"]) for e in self.episodes))

    def _cumulative(self) -> dict[str, np.ndarray]:
        if self._cum is None:
            self._cum = {
                "demos": np.cumsum([len(e["action"]) for e in self.demos], dtype=np.int64),
                "online": np.cumsum([len(e["action"]) for e in self.online], dtype=np.int64),
            }
        return self._cum

    def _draw(self, part: str, count: int) -> list[tuple[dict[str, np.ndarray], int]]:
        eps = self.demos if part == "demos" else self.online
        cum = self._cumulative()[part]
        flat = self.rng.integers(0, cum[-1], size=count)
        which = np.searchsorted(cum, flat, side="right")
        t = flat - np.concatenate([[0], cum[:-1]])[which]
        return [(eps[e], int(s)) for e, s in zip(which, t)]

    def split(self, batch_size: int) -> tuple[int, int]:
        """How many of ``batch_size`` samples come from the demonstrations and how many from online episodes."""
        cum = self._cumulative()
        n_demo = int(cum["demos"][-1]) if len(cum["demos"]) else 0
        n_online = int(cum["online"][-1]) if len(cum["online"]) else 0
        if n_demo + n_online == 0:
            raise ValueError("the replay is empty")
        if n_online == 0:
            return batch_size, 0
        if n_demo == 0:
            return 0, batch_size
        if self.demo_fraction is None:
            k = int(self.rng.binomial(batch_size, n_demo / (n_demo + n_online)))
        else:
            k = int(round(self.demo_fraction * batch_size))
        return k, batch_size - k

    def sample(self, batch_size: int) -> dict[str, Any]:
        """A batch: ``obs``, ``action``, ``reward`` (n-step), ``discount`` (bootstrap factor),
        ``next_obs`` (n steps on), ``next_action`` (the episode's action there; zeros where the next
        observation is its last, which no action follows), ``terminated``, ``mc_return``
        (return-to-go) and ``is_demo``."""
        k, m = self.split(batch_size)
        picks = (self._draw("demos", k) if k else []) + (self._draw("online", m) if m else [])
        if self.state_obs:
            obs_keys: tuple[str, ...] = ("state", "gripper")
        elif self.estimator is not None:
            obs_keys = ("estimate", "gripper")
        else:
            obs_keys = ("rgb", "depth", "gripper") if self.use_depth else ("rgb", "gripper")
        nxt_t = [int(e["nstep_next"][s]) for e, s in picks]
        return {
            "obs": {key: np.stack([e[key][s] for e, s in picks]) for key in obs_keys},
            "next_obs": {key: np.stack([e[key][n] for (e, _), n in zip(picks, nxt_t)]) for key in obs_keys},
            "action": np.stack([e["action"][s] for e, s in picks]).astype(np.float32),
            "next_action": np.stack(
                [
                    e["action"][n] if n < len(e["action"]) else np.zeros(interface.ACTION_DIM)
                    for (e, _), n in zip(picks, nxt_t)
                ]
            ).astype(np.float32),
            "reward": np.array([e["nstep_reward"][s] for e, s in picks], np.float32),
            "discount": np.array([e["nstep_discount"][s] for e, s in picks], np.float32),
            "terminated": np.array([e["terminated"][s] for e, s in picks], bool),
            "mc_return": np.array([e["return_to_go"][s] for e, s in picks], np.float32),
            "is_demo": np.arange(batch_size) < k,
        }

    def state_dict(self) -> dict[str, Any]:
        """The sampling RNG and counters (the contents live in episode files)."""
        return {"rng": self.rng.bit_generator.state, "online_added": self.online_added}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        if state["online_added"] != self.online_added:
            raise ValueError(
                f"replay holds {self.online_added} online episodes, the checkpoint {state['online_added']}"
            )
