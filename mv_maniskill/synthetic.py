"""MVSynthetic-v0: a tiny multi-view reaching task where no single view determines the answer.

Task card
---------
A point (the "gripper", green) must be moved onto a hidden 3-D target (red) in the cube
``[-1, 1]^3`` and the episode ended with the terminate command. Each camera is an orthographic
projection that shows only two of the three coordinates:

- ``shoulder``: ``(x, y)`` (looking down the z axis),
- ``left``: ``(y, z)``,
- ``right``: ``(x, z)``.

So one view leaves one coordinate unobserved, and any two views determine the state. With
``obs_mode="rgb+depth"`` each view also has a depth image whose value at the dots is the missing
coordinate (``2500 - 1500 * coordinate`` millimetres; 0 where there is no dot), so shoulder RGB-D
alone is enough, as depth should be.

Randomised: the target, on a ``grid``-level lattice per axis in ``[-0.5, 0.5]`` (27 places by
default; ``grid=0``: uniform in ``[-0.8, 0.8]^3``). The point starts at the origin (``random_start``:
uniform in ``[-0.8, 0.8]^3``). The default is deliberately coarse so that a small CPU run learns it in
minutes: a single view can at best guess its missing coordinate (1 in 3 with the default grid),
two or more views can solve every episode; the continuous, random-start variant is much harder.
Success: every coordinate of point minus target within ``tolerance`` when the episode ends (terminate
command or time limit). Observation, action and reward follow :mod:`mv_maniskill.interface`; the blue
channel carries a constant per-view tint so a shared (siamese) tower can tell views apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from mv_maniskill import interface
from mv_maniskill.data import EpisodeDir, episode_arrays
from mv_maniskill.tasks.registry import register_task

ENV_ID = "MVSynthetic-v0"
VIEW_AXES: tuple[tuple[int, int], ...] = ((0, 1), (1, 2), (0, 2))
"""Coordinates each camera shows, in the order of :data:`interface.CAMERAS`."""
MISSING_AXIS: tuple[int, ...] = (2, 0, 1)
VIEW_TINT: tuple[int, ...] = (0, 80, 160)


@register_task(ENV_ID, simulated=False, resolution=16)
class MVSyntheticEnv(gym.Env):
    """The synthetic multi-view reaching task described in the module docstring."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        resolution: int = 16,
        obs_mode: str = "rgb",
        cameras: tuple[str, ...] = interface.CAMERAS,
        max_episode_steps: int = 4,
        step_size: float = 0.5,
        tolerance: float = 0.25,
        step_penalty: float = interface.DEFAULT_STEP_PENALTY,
        grid: int = 3,
        random_start: bool = False,
    ):
        if obs_mode not in ("rgb", "rgb+depth"):
            raise ValueError(f"unknown obs_mode {obs_mode!r}; valid modes are rgb, rgb+depth")
        self.view_idx = interface.camera_indices(list(cameras))
        self.cameras = tuple(cameras)
        self.resolution = resolution
        self.obs_mode = obs_mode
        self.max_episode_steps = max_episode_steps
        self.step_size = step_size
        self.tolerance = tolerance
        self.step_penalty = step_penalty
        self.grid = grid
        self.random_start = random_start
        v, r = len(self.view_idx), resolution
        spaces = {
            "rgb": gym.spaces.Box(0, 255, (v, r, r, 3), np.uint8),
            "gripper": gym.spaces.Box(0.0, 1.0, (1,), np.float32),
        }
        if obs_mode == "rgb+depth":
            spaces["depth"] = gym.spaces.Box(0, 65535, (v, r, r, 1), np.uint16)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(
            np.array(interface.ACTION_LOW, np.float32), np.array(interface.ACTION_HIGH, np.float32)
        )
        self._grid = np.arange(r, dtype=np.float32)
        self.target = np.zeros(3, np.float32)
        self.point = np.zeros(3, np.float32)
        self.gripper = 0.0
        self.t = 0

    # -- state -----------------------------------------------------------------------------------
    def solved(self) -> bool:
        return bool(np.all(np.abs(self.point - self.target) < self.tolerance))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self.grid > 0:
            levels = np.linspace(-0.5, 0.5, self.grid) if self.grid > 1 else np.zeros(1)
            self.target = levels[self.np_random.integers(0, self.grid, 3)].astype(np.float32)
        else:
            self.target = self.np_random.uniform(-0.8, 0.8, 3).astype(np.float32)
        if self.random_start:
            self.point = self.np_random.uniform(-0.8, 0.8, 3).astype(np.float32)
        else:
            self.point = np.zeros(3, np.float32)
        self.gripper = 0.0
        self.t = 0
        return self._obs(), {"success": False}

    def step(self, action):
        a = np.asarray(action, np.float32)
        terminated = bool(a[interface.TERMINATE] > 0.5)
        if not terminated:  # a terminating step does not move, as in the simulated tasks
            self.point = np.clip(self.point + np.clip(a[:3], -1, 1) * self.step_size, -1, 1).astype(
                np.float32
            )
        opn, cls = a[interface.OPEN] > 0.5, a[interface.CLOSE] > 0.5
        if cls and not opn:
            self.gripper = 1.0
        elif opn and not cls:
            self.gripper = 0.0
        self.t += 1
        truncated = not terminated and self.t >= self.max_episode_steps
        success = (terminated or truncated) and self.solved()
        reward = -self.step_penalty + (1.0 if success else 0.0)
        return self._obs(), float(reward), terminated, truncated, {"success": success}

    # -- rendering -------------------------------------------------------------------------------
    def _blob(self, u: float, v: float) -> np.ndarray:
        r = self.resolution
        pu, pv = (u + 1) / 2 * (r - 1), (v + 1) / 2 * (r - 1)
        return np.exp(-((self._grid[:, None] - pv) ** 2 + (self._grid[None, :] - pu) ** 2) / (2 * 0.8**2))

    def _obs(self) -> dict[str, np.ndarray]:
        r = self.resolution
        rgb = np.zeros((len(self.view_idx), r, r, 3), np.uint8)
        depth = np.zeros((len(self.view_idx), r, r, 1), np.uint16)  # 0: no return (background)
        for k, i in enumerate(self.view_idx):
            (au, av), miss = VIEW_AXES[i], MISSING_AXIS[i]
            bt = self._blob(self.target[au], self.target[av])
            bp = self._blob(self.point[au], self.point[av])
            rgb[k, :, :, 0] = np.round(255 * bt)
            rgb[k, :, :, 1] = np.round(255 * bp)
            rgb[k, :, :, 2] = VIEW_TINT[i]
            for blob, pos in ((bt, self.target), (bp, self.point)):
                d = np.uint16(2500 - 1500 * pos[miss])
                nearer = (depth[k, :, :, 0] == 0) | (d < depth[k, :, :, 0])
                depth[k, :, :, 0] = np.where((blob > 0.5) & nearer, d, depth[k, :, :, 0])
        obs = {"rgb": rgb, "gripper": np.array([self.gripper], np.float32)}
        if self.obs_mode == "rgb+depth":
            obs["depth"] = depth
        return obs


def scripted_action(env: MVSyntheticEnv, rng: np.random.Generator, noise: float = 0.4) -> np.ndarray:
    """An imperfect demonstrator: noisy steps toward the target; terminates (a step that does not
    move) when it believes it is there (sometimes too early), so demonstrations hold successes and
    near misses."""
    a = np.zeros(interface.ACTION_DIM, np.float32)
    delta = (env.target - env.point) / env.step_size
    a[:3] = np.clip(delta + rng.normal(0, noise, 3), -1, 1)
    a[interface.CLOSE] = float(rng.random() < 0.5)
    a[interface.OPEN] = 1.0 - a[interface.CLOSE]
    there = np.all(np.abs(env.target - env.point) < env.tolerance * 1.5)
    a[interface.TERMINATE] = float(there or rng.random() < 0.2)
    return a


def record_demos(
    root: str | Path,
    num_episodes: int,
    seed: int = 0,
    resolution: int = 16,
    obs_mode: str = "rgb",
    noise: float = 0.4,
) -> EpisodeDir:
    """Write ``num_episodes`` scripted demonstrations to ``root`` in the :mod:`mv_maniskill.data` format."""
    env = MVSyntheticEnv(resolution=resolution, obs_mode=obs_mode)
    meta = {
        "task": ENV_ID,
        "cameras": list(env.cameras),
        "resolution": resolution,
        "obs_mode": obs_mode,
        "policy": {"name": "scripted_action", "noise": noise},
    }
    out = EpisodeDir(root, meta)
    for i in range(len(out), num_episodes):
        rng = np.random.default_rng([seed, i])  # per episode, so a resumed recording matches
        ep_seed = seed * 100_000 + i
        obs, _ = env.reset(seed=ep_seed)
        frames, acts, rews, terms, truncs = [obs], [], [], [], []
        done, info = False, {}
        while not done:
            a = scripted_action(env, rng, noise)
            obs, r, term, trunc, info = env.step(a)
            frames.append(obs)
            acts.append(a)
            rews.append(r)
            terms.append(term)
            truncs.append(trunc)
            done = term or trunc
        out.write(i, episode_arrays(frames, acts, rews, terms, truncs, bool(info["success"]), ep_seed))
    return out
