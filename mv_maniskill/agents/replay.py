"""Episode replay: a fixed demonstration seed plus a ring of the most recent online episodes.

Images stay uint8 (depth uint16) in memory. Transitions ``(s, a, r, s', terminated)`` are sampled
uniformly over all stored transitions, always within one episode. The contents are not pickled:
online episodes are written as :mod:`mv_maniskill.data` episode files by the training loop, and
:meth:`EpisodeReplay.restore_online` rebuilds the ring from them on resume.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mv_maniskill import interface
from mv_maniskill.data import EpisodeDir, validate_episode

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
    out["rgb"] = np.ascontiguousarray(ep["rgb"][:, idx])
    if "depth" in ep:
        out["depth"] = np.ascontiguousarray(ep["depth"][:, idx])
    return out


class EpisodeReplay:
    """Demonstration episodes plus the ``capacity`` most recent online episodes.

    ``frame_shape`` is (V, H, W) of the stored images; ``max_episode_steps`` sizes the memory check.
    """

    KEYS = ("rgb", "depth", "gripper", "action", "reward", "terminated", "truncated")

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, int, int],
        max_episode_steps: int,
        use_depth: bool = False,
        seed: int = 0,
    ):
        self.capacity = capacity
        self.frame_shape = tuple(frame_shape)
        self.max_episode_steps = max_episode_steps
        self.use_depth = use_depth
        self.demos: list[dict[str, np.ndarray]] = []
        self.online: deque[dict[str, np.ndarray]] = deque(maxlen=capacity)
        self.online_added = 0
        self.rng = np.random.default_rng(seed)
        self._cum: np.ndarray | None = None
        check_memory(capacity * self.episode_bytes(), f"a replay of {capacity} online episodes")

    def episode_bytes(self, steps: int | None = None) -> int:
        """Upper bound of the memory one stored episode of ``steps`` steps takes."""
        frames = (steps if steps is not None else self.max_episode_steps) + 1
        v, h, w = self.frame_shape
        per_frame = v * h * w * (3 + (2 if self.use_depth else 0)) + 4
        return frames * per_frame + (frames - 1) * (6 * 4 + 4 + 2)

    # -- filling -----------------------------------------------------------------------------------
    def _prepare(self, ep: dict[str, Any]) -> dict[str, np.ndarray]:
        validate_episode(ep)
        if tuple(ep["rgb"].shape[1:4]) != self.frame_shape:
            raise ValueError(
                f"episode images are {ep['rgb'].shape[1:4]}, the replay stores {self.frame_shape}"
            )
        if self.use_depth and "depth" not in ep:
            raise ValueError("the replay stores depth but the episode has none")
        out = {k: np.asarray(ep[k]) for k in self.KEYS if k in ep and (k != "depth" or self.use_depth)}
        out["rgb"] = out["rgb"].astype(np.uint8, copy=False)
        if self.use_depth:
            out["depth"] = out["depth"].astype(np.uint16, copy=False)
        return out

    def add_demos(self, folder: EpisodeDir, views: Sequence[str]) -> int:
        """Load every episode of ``folder`` (reduced to ``views``) into the demonstration seed."""
        cameras = folder.meta.get("cameras", list(interface.CAMERAS))
        idx = folder.indices()
        check_memory(
            (len(idx) + self.capacity) * self.episode_bytes(),
            f"{len(idx)} demonstrations plus {self.capacity} online episodes",
        )
        for i in idx:
            self.demos.append(self._prepare(select_episode_views(folder.read(i), cameras, views)))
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

    def sample(self, batch_size: int) -> dict[str, Any]:
        """A batch of transitions: ``obs``, ``action``, ``reward``, ``terminated``, ``next_obs``."""
        eps = self.episodes
        if self._cum is None:
            self._cum = np.cumsum([len(e["action"]) for e in eps])
        if not len(eps) or self._cum[-1] == 0:
            raise ValueError("the replay is empty")
        flat = self.rng.integers(0, self._cum[-1], size=batch_size)
        which = np.searchsorted(self._cum, flat, side="right")
        t = flat - np.concatenate([[0], self._cum[:-1]])[which]
        image_keys = ("rgb", "depth", "gripper") if self.use_depth else ("rgb", "gripper")
        obs = {k: np.stack([eps[e][k][s] for e, s in zip(which, t)]) for k in image_keys}
        nxt = {k: np.stack([eps[e][k][s + 1] for e, s in zip(which, t)]) for k in image_keys}
        return {
            "obs": obs,
            "next_obs": nxt,
            "action": np.stack([eps[e]["action"][s] for e, s in zip(which, t)]).astype(np.float32),
            "reward": np.array([eps[e]["reward"][s] for e, s in zip(which, t)], np.float32),
            "terminated": np.array([eps[e]["terminated"][s] for e, s in zip(which, t)], bool),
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
