"""A reverse curriculum from demonstrations: online episodes that start late in a successful
demonstration and move back toward the task's real initial state as the agent succeeds from there.

This is the start-state curriculum of RFCL (Tao et al., "Reverse Forward Curriculum Learning for
Extreme Sample and Demonstration Efficiency in RL"): a sparse-reward task whose first success is
out of reach of exploration is learned backwards, first the last steps of a demonstration, then
more of it. A demonstration's states are not stored; they are replayed: the env is reset with the
demonstration's seed and its recorded actions are sent again (the simulation and every reset are
deterministic per seed, ``tests/test_curriculum.py`` checks the replayed observations against the
recorded ones). The :class:`~mv_maniskill.agents.collect.Collector` sends a start's ``prefix`` for
the agent and records the episode from the state it reaches.

One curriculum for all demonstrations (not RFCL's one per demonstration, which suits its 1-10
demonstrations but would need many episodes for each of hundreds): the agent takes over
``back`` steps before a demonstration's end; ``back`` grows by ``step_back`` once the last
``window`` curriculum episodes succeeded at ``threshold`` or better, until every demonstration starts
at its beginning. A share ``initial_fraction`` of episodes always starts at the real initial state (a
new seed), so the replay holds the states the agent is evaluated on from the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mv_maniskill import interface
from mv_maniskill.data import EpisodeDir


@dataclass
class CurriculumConfig:
    """The reverse curriculum of online episodes (``--curriculum.reverse``); see
    :mod:`mv_maniskill.agents.curriculum`."""

    reverse: bool = False
    """Start online episodes late in the successful demonstrations of ``demo_dir`` and move the start
    back as the agent succeeds; off: every episode starts at the task's real initial state."""
    step_back: int = 2
    """Steps the start moves back toward the beginning of the demonstrations at each advance."""
    window: int = 20
    """Curriculum episodes (started inside a demonstration) judged for an advance."""
    threshold: float = 0.6
    """Success rate over the last ``window`` curriculum episodes that moves the start back."""
    initial_fraction: float = 0.2
    """Share of online episodes that start at the real initial state (a fresh seed) all along."""

    def __post_init__(self) -> None:
        ranges = {  # written so that NaN fails every one
            "step_back": (self.step_back >= 1, "at least 1"),
            "window": (self.window >= 1, "at least 1"),
            "threshold": (0 <= self.threshold <= 1, "a success rate in [0, 1]"),
            "initial_fraction": (0 <= self.initial_fraction <= 1, "a probability in [0, 1]"),
        }
        for name, (ok, valid) in ranges.items():
            if not ok:
                raise ValueError(f"curriculum.{name} must be {valid}, got {getattr(self, name)}")


@dataclass
class Start:
    """Where one episode starts: reset with ``seed``, then send ``prefix`` (k, ACTION_DIM) (no prefix: the
    real initial state). ``demo`` is the demonstration's index (-1: none)."""

    seed: int
    prefix: np.ndarray
    demo: int = -1


class ReverseCurriculum:
    """Episode starts drawn from successful demonstrations (``seeds[i]``, ``actions[i]`` (T_i, 6)),
    ``back`` steps before their end; ``fresh_seeds``: the seeds of real initial-state starts, one
    new per start, from ``fresh_seed`` on (seeds the demonstrations do not use)."""

    def __init__(
        self,
        seeds: list[int],
        actions: list[np.ndarray],
        config: CurriculumConfig,
        rng_seed: int = 0,
        fresh_seed: int = 20_000_000,
    ):
        if not seeds:
            raise ValueError("a reverse curriculum needs at least one successful demonstration")
        self.seeds, self.actions, self.config = list(seeds), list(actions), config
        self.back = 1  # the agent takes over before the last action (the demonstration's terminate)
        self.rng = np.random.default_rng(rng_seed)
        self.fresh = fresh_seed
        self.results: list[float] = []  # the curriculum episodes since the last advance
        self.advances = 0

    @classmethod
    def from_folder(cls, path, config: CurriculumConfig, rng_seed: int = 0) -> ReverseCurriculum:
        """From the successful episodes of the episode folder ``path`` (their seeds and actions)."""
        folder = EpisodeDir(path)
        seeds, actions = [], []
        for i in folder.indices():
            ep = folder.read(i, ("success", "seed", "action"))
            if bool(ep["success"]) and int(ep["seed"]) >= 0:
                seeds.append(int(ep["seed"]))
                actions.append(np.asarray(ep["action"], np.float32))
        if not seeds:
            raise ValueError(f"{path} holds no successful episode with a seed to start a curriculum from")
        fresh = max(seeds) + 1_000_003  # far from every demonstration's seed
        return cls(seeds, actions, config, rng_seed, fresh)

    @property
    def longest(self) -> int:
        return max(len(a) for a in self.actions)

    @property
    def done(self) -> bool:
        """Every demonstration starts at its beginning: the real task."""
        return self.back >= self.longest

    def next_start(self) -> Start:
        if self.done or self.rng.random() < self.config.initial_fraction:
            self.fresh += 1
            return Start(self.fresh, np.zeros((0, interface.ACTION_DIM), np.float32))
        d = int(self.rng.integers(len(self.seeds)))
        acts = self.actions[d]
        return Start(self.seeds[d], acts[: max(0, len(acts) - self.back)], d)

    def report(self, start: Start, success: bool) -> None:
        """The outcome of an episode begun at ``start``; advances the curriculum when due."""
        if start.demo < 0 or self.done:
            return
        self.results.append(float(success))
        cfg = self.config
        if len(self.results) >= cfg.window and np.mean(self.results[-cfg.window :]) >= cfg.threshold:
            self.back += cfg.step_back
            self.advances += 1
            self.results = []

    def stats(self) -> dict[str, float]:
        """What the metrics log: how far back the starts are, as steps and as a share of the longest."""
        recent = self.results[-self.config.window :]
        return {
            "curriculum/back": float(self.back),
            "curriculum/back_share": min(1.0, self.back / self.longest),
            "curriculum/advances": float(self.advances),
            "curriculum/success": float(np.mean(recent)) if recent else math.nan,
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "back": self.back,
            "rng": self.rng.bit_generator.state,
            "fresh": self.fresh,
            "results": list(self.results),
            "advances": self.advances,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.back = int(state["back"])
        self.rng.bit_generator.state = state["rng"]
        self.fresh = int(state["fresh"])
        self.results = [float(x) for x in state["results"]]
        self.advances = int(state["advances"])
